//! Graceful shutdown: a tiny handle, passed down explicitly, that resolves when SIGINT or SIGTERM
//! arrives, so a mission in flight can be given up properly (docs/daemon.md#safety-and-failure-behaviour) instead of the process dying.

use std::sync::Arc;

use tokio::sync::watch;

/// Resolves once a stop was requested; clones share the request.
#[derive(Debug, Clone)]
pub struct Shutdown {
    rx: watch::Receiver<Option<&'static str>>,
    /// Keeps a sender alive for [`Shutdown::never`], so waiting never sees a closed channel.
    _never: Option<Arc<watch::Sender<Option<&'static str>>>>,
}

impl Shutdown {
    /// Listens for SIGINT and SIGTERM from now on. Needs a tokio runtime.
    pub fn on_signals() -> Shutdown {
        let (tx, rx) = watch::channel(None);
        tokio::spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            let name = tokio::select! {
                _ = tokio::signal::ctrl_c() => "SIGINT",
                Some(()) = async { match term.as_mut() { Some(t) => t.recv().await, None => std::future::pending().await } } => "SIGTERM",
            };
            let _ = tx.send(Some(name));
        });
        Shutdown { rx, _never: None }
    }

    /// Never resolves: for runs nothing can interrupt (the simulator).
    pub fn never() -> Shutdown {
        let (tx, rx) = watch::channel(None);
        Shutdown { rx, _never: Some(Arc::new(tx)) }
    }

    /// A stop the program requests itself (a test, an application embedding the daemon), through
    /// the [`Trigger`].
    pub fn manual() -> (Shutdown, Trigger) {
        let (tx, rx) = watch::channel(None);
        let tx = Arc::new(tx);
        (Shutdown { rx, _never: Some(tx.clone()) }, Trigger(tx))
    }

    /// The signal, if one arrived.
    pub fn requested(&self) -> Option<&'static str> {
        *self.rx.borrow()
    }

    /// Waits for a stop request and says which signal it was.
    pub async fn wait(&mut self) -> &'static str {
        loop {
            if let Some(name) = *self.rx.borrow_and_update() {
                return name;
            }
            if self.rx.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }
}

/// Requests the stop of a [`Shutdown::manual`].
#[derive(Debug, Clone)]
pub struct Trigger(Arc<watch::Sender<Option<&'static str>>>);

impl Trigger {
    /// Stops as the signal `name` would (`"SIGTERM"`: what is said and logged names it).
    pub fn request(&self, name: &'static str) {
        let _ = self.0.send(Some(name));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn a_manual_stop_is_seen_by_every_clone_and_only_once_requested() {
        let (mut shutdown, trigger) = Shutdown::manual();
        let mut other = shutdown.clone();
        let waited = tokio::time::timeout(std::time::Duration::from_secs(60), shutdown.wait()).await;
        assert!(waited.is_err(), "no stop before the request");
        assert_eq!(shutdown.requested(), None);
        drop(trigger.clone());
        trigger.request("SIGTERM");
        assert_eq!(shutdown.wait().await, "SIGTERM");
        assert_eq!(other.wait().await, "SIGTERM");
        assert_eq!(other.requested(), Some("SIGTERM"));
    }

    #[tokio::test(start_paused = true)]
    async fn never_stays_pending_without_a_sender_of_its_own() {
        let mut shutdown = Shutdown::never();
        let waited = tokio::time::timeout(std::time::Duration::from_secs(3600), shutdown.wait()).await;
        assert!(waited.is_err());
    }
}
