//! Graceful shutdown: a tiny handle, passed down explicitly, that resolves when SIGINT or SIGTERM
//! arrives, so a mission in flight can be given up properly (SPEC §9) instead of the process dying.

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
