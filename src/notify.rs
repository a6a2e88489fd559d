//! systemd's service notifications (`sd_notify`): `READY=1` once the daemon has connected to the
//! autopilot (before it sees to a vehicle left in the air, which may take the vehicle's whole way
//! home), and `WATCHDOG=1` while it runs, so that systemd restarts an
//! agent that hangs (`Type=notify`, `WatchdogSec=`), which is safe because every start first
//! sees to a vehicle left in the air (docs/daemon.md#never-abandoning-the-vehicle). Outside
//! systemd (no `NOTIFY_SOCKET`) nothing is sent.

use std::io;
use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// Sends `state` (e.g. `READY=1`) to systemd; `Ok(false)` when not run by systemd.
pub fn notify(state: &str) -> io::Result<bool> {
    let Some(socket) = std::env::var_os("NOTIFY_SOCKET").filter(|s| !s.is_empty()) else {
        return Ok(false);
    };
    let sender = UnixDatagram::unbound()?;
    // Never wait for systemd: a full queue drops this notification instead of stalling the
    // runtime that flies the mission.
    sender.set_nonblocking(true)?;
    let path = socket.as_encoded_bytes();
    match path.strip_prefix(b"@") {
        // An abstract socket: the name after the '@'.
        Some(name) => {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
            sender.send_to_addr(state.as_bytes(), &addr)?;
        }
        None => {
            sender.send_to(state.as_bytes(), &socket)?;
        }
    }
    Ok(true)
}

/// How often to send `WATCHDOG=1`: half of systemd's `WATCHDOG_USEC`, if it is meant for this
/// process (`WATCHDOG_PID`, when given, is ours).
pub fn watchdog_every() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok().filter(|&u| u > 0)?;
    if let Ok(pid) = std::env::var("WATCHDOG_PID")
        && pid.parse::<u32>().ok() != Some(std::process::id())
    {
        return None;
    }
    Some(Duration::from_micros(usec / 2))
}

/// Says `state` to systemd, logging (not failing) if it cannot be said.
pub fn say(state: &str) {
    if let Err(e) = notify(state) {
        tracing::warn!(error = %e, "systemd notification {state:?} not sent");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One test for the environment it changes (tests run on threads of one process).
    #[test]
    fn notifications_reach_the_socket_systemd_names() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let systemd = UnixDatagram::bind(&path).unwrap();
        systemd.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        // SAFETY: no other test reads or writes these variables.
        unsafe {
            std::env::set_var("NOTIFY_SOCKET", &path);
            std::env::set_var("WATCHDOG_USEC", "30000000");
            std::env::remove_var("WATCHDOG_PID");
        }
        assert!(notify("READY=1").unwrap());
        let mut buf = [0u8; 64];
        let n = systemd.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"READY=1");
        assert_eq!(watchdog_every(), Some(Duration::from_secs(15)), "half the watchdog's period");
        unsafe { std::env::set_var("WATCHDOG_PID", "1") };
        assert_eq!(watchdog_every(), None, "another process's watchdog");
        unsafe {
            std::env::remove_var("NOTIFY_SOCKET");
            std::env::remove_var("WATCHDOG_USEC");
            std::env::remove_var("WATCHDOG_PID");
        }
        assert!(!notify("READY=1").unwrap(), "outside systemd nothing is sent");
    }
}
