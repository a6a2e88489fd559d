//! The in-process transport, `memory:NAME`: a fake driver beside the real ones, so that the daemon
//! and the mock autopilot can talk in one process — in tests, under tokio's paused clock, a whole
//! mission takes milliseconds and every timing is exact. It carries real MAVLink 2 frames (signed
//! when keyed), so everything but the socket is what flies.
//!
//! The first link opened on a name is the listener (the mock autopilot), as `udpin` is: it answers
//! the last peer that sent to it. Every later link on the name is a peer (the agent); a peer
//! opened again (a restarted agent) simply becomes the one answered.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, LazyLock, Mutex, PoisonError, Weak};

use tokio::sync::mpsc;

/// A name's meeting point.
struct Hub {
    to_listener: mpsc::UnboundedSender<(u64, Vec<u8>)>,
    peers: Mutex<HashMap<u64, mpsc::UnboundedSender<Vec<u8>>>>,
    /// The peer the listener answers: the last one it heard (0: none yet).
    last_peer: AtomicU64,
    next_peer: AtomicU64,
    listening: AtomicBool,
}

static HUBS: LazyLock<Mutex<HashMap<String, Weak<Hub>>>> = LazyLock::new(|| Mutex::new(HashMap::new()));

/// One end of a `memory:` link.
pub struct Side(Role);

enum Role {
    Listener { hub: Arc<Hub>, inbox: mpsc::UnboundedReceiver<(u64, Vec<u8>)> },
    Peer { hub: Arc<Hub>, id: u64, inbox: mpsc::UnboundedReceiver<Vec<u8>> },
}

/// Opens `name`: the listener if nobody listens on it, a peer of the listener otherwise.
pub fn open(name: &str) -> Side {
    let mut hubs = HUBS.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(hub) = hubs.get(name).and_then(Weak::upgrade).filter(|h| h.listening.load(Ordering::SeqCst)) {
        let id = hub.next_peer.fetch_add(1, Ordering::SeqCst);
        let (tx, inbox) = mpsc::unbounded_channel();
        hub.peers.lock().unwrap_or_else(PoisonError::into_inner).insert(id, tx);
        return Side(Role::Peer { hub, id, inbox });
    }
    let (to_listener, inbox) = mpsc::unbounded_channel();
    let hub = Arc::new(Hub {
        to_listener,
        peers: Mutex::new(HashMap::new()),
        last_peer: AtomicU64::new(0),
        next_peer: AtomicU64::new(1),
        listening: AtomicBool::new(true),
    });
    hubs.insert(name.to_string(), Arc::downgrade(&hub));
    Side(Role::Listener { hub, inbox })
}

impl Side {
    /// The next frame received; `None` once the other side is gone for good.
    pub async fn recv(&mut self) -> Option<Vec<u8>> {
        match &mut self.0 {
            Role::Peer { inbox, .. } => inbox.recv().await,
            Role::Listener { hub, inbox } => {
                let (peer, frame) = inbox.recv().await?;
                hub.last_peer.store(peer, Ordering::SeqCst);
                Some(frame)
            }
        }
    }

    /// The sending half: a peer sends to the listener, the listener to the peer it heard last
    /// (nobody yet: dropped, as `udpin` drops).
    pub fn sender(&self) -> Sender {
        match &self.0 {
            Role::Peer { hub, id, .. } => Sender { hub: hub.clone(), peer: Some(*id) },
            Role::Listener { hub, .. } => Sender { hub: hub.clone(), peer: None },
        }
    }

    /// Whether this side listens (it was the first on its name).
    #[cfg(test)]
    pub fn is_listener(&self) -> bool {
        matches!(self.0, Role::Listener { .. })
    }
}

/// What [`Side::sender`] returns.
#[derive(Clone)]
pub struct Sender {
    hub: Arc<Hub>,
    /// A peer's own id; `None` for the listener.
    peer: Option<u64>,
}

impl Sender {
    pub fn send(&self, frame: Vec<u8>) {
        let hub = &self.hub;
        match self.peer {
            Some(id) => {
                let _ = hub.to_listener.send((id, frame));
            }
            None => {
                let peer = hub.last_peer.load(Ordering::SeqCst);
                if let Some(tx) = hub.peers.lock().unwrap_or_else(PoisonError::into_inner).get(&peer) {
                    let _ = tx.send(frame);
                }
            }
        }
    }
}

impl Drop for Side {
    fn drop(&mut self) {
        match &self.0 {
            Role::Listener { hub, .. } => hub.listening.store(false, Ordering::SeqCst),
            Role::Peer { hub, id, .. } => {
                hub.peers.lock().unwrap_or_else(PoisonError::into_inner).remove(id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_listener_answers_the_last_peer_and_a_reopened_peer_takes_over() {
        let mut listener = open("memory-test-hub");
        let mut first = open("memory-test-hub");
        assert!(listener.is_listener() && !first.is_listener());
        listener.sender().send(b"nobody yet".to_vec());
        first.sender().send(b"hello".to_vec());
        assert_eq!(listener.recv().await.unwrap(), b"hello");
        listener.sender().send(b"to first".to_vec());
        assert_eq!(first.recv().await.unwrap(), b"to first");
        drop(first);
        let mut second = open("memory-test-hub");
        second.sender().send(b"again".to_vec());
        assert_eq!(listener.recv().await.unwrap(), b"again");
        listener.sender().send(b"to second".to_vec());
        assert_eq!(second.recv().await.unwrap(), b"to second");
        drop(listener);
        assert!(open("memory-test-hub").is_listener(), "a new listener once the old is gone");
    }
}
