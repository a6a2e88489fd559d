//! Graceful shutdown: a tiny handle, passed down explicitly, that resolves when SIGINT or SIGTERM
//! arrives, so a mission in flight can be given up properly (docs/daemon.md#safety-and-failure-behaviour) instead of the process dying.

use std::sync::{Arc, OnceLock};

use tokio_util::sync::CancellationToken;

/// Resolves once a stop was requested; clones share the request.
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    stop: Stop,
}

/// The one request every clone of a [`Shutdown`] and its [`Trigger`] share: the token cancelled
/// once, and the name of what asked for it, set just before.
#[derive(Debug, Clone, Default)]
struct Stop {
    token: CancellationToken,
    by: Arc<OnceLock<&'static str>>,
}

impl Stop {
    fn request(&self, name: &'static str) {
        // The first request names the stop; later ones change nothing.
        let _ = self.by.set(name);
        self.token.cancel();
    }
}

impl Shutdown {
    /// Listens for SIGINT and SIGTERM from now on. Needs a tokio runtime.
    pub fn on_signals() -> Shutdown {
        let (shutdown, trigger) = Shutdown::manual();
        tokio::spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            let name = tokio::select! {
                _ = tokio::signal::ctrl_c() => "SIGINT",
                Some(()) = async { match term.as_mut() { Some(t) => t.recv().await, None => std::future::pending().await } } => "SIGTERM",
            };
            trigger.request(name);
        });
        shutdown
    }

    /// Never resolves: for runs nothing can interrupt (the simulator).
    pub fn never() -> Shutdown {
        Shutdown::default()
    }

    /// A stop the program requests itself (a test, an application embedding the daemon), through
    /// the [`Trigger`].
    pub fn manual() -> (Shutdown, Trigger) {
        let stop = Stop::default();
        (Shutdown { stop: stop.clone() }, Trigger(stop))
    }

    /// The signal, if one arrived.
    pub fn requested(&self) -> Option<&'static str> {
        self.stop.token.is_cancelled().then(|| self.name())
    }

    /// Waits for a stop request and says which signal it was.
    pub async fn wait(&mut self) -> &'static str {
        self.stop.token.cancelled().await;
        self.name()
    }

    fn name(&self) -> &'static str {
        self.stop.by.get().copied().unwrap_or("a stop request")
    }
}

/// Requests the stop of a [`Shutdown::manual`].
#[derive(Debug, Clone)]
pub struct Trigger(Stop);

impl Trigger {
    /// Stops as the signal `name` would (`"SIGTERM"`: what is said and logged names it).
    pub fn request(&self, name: &'static str) {
        self.0.request(name);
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
        trigger.request("SIGINT");
        assert_eq!(shutdown.requested(), Some("SIGTERM"), "the first request names the stop");
    }

    #[tokio::test(start_paused = true)]
    async fn never_stays_pending_without_a_sender_of_its_own() {
        let mut shutdown = Shutdown::never();
        let waited = tokio::time::timeout(std::time::Duration::from_secs(3600), shutdown.wait()).await;
        assert!(waited.is_err());
    }
}
