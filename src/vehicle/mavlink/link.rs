//! A MAVLink link: the transport chosen by a connection string, one reader task that fans every
//! incoming message out to whoever listens, and sending with our own header.
//!
//! Connection strings are those MAVProxy and QGroundControl users know: `udpin:HOST:PORT` (listen;
//! cannot send until the peer has sent), `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `tcpin:HOST:PORT`
//! and `serial:DEVICE:BAUD`. A TCP link is rebuilt after EOF. Used by the agent's vehicle and by the
//! mock autopilot alike.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{AsyncConnectable, AsyncMavConnection, MavHeader};
use tokio::sync::broadcast;
use tokio::task::JoinHandle;

type Connection = mavlink::AsyncConnection<MavMessage>;

/// How many incoming messages a slow listener may fall behind before it misses some.
const FAN_OUT_CAPACITY: usize = 4096;

/// A parsed connection string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    UdpIn(String),
    UdpOut(String),
    TcpOut(String),
    TcpIn(String),
    Serial { device: String, baud: u32 },
}

impl Endpoint {
    /// Parses `udpin:`, `udpout:`, `tcpout:`, `tcpin:` and `serial:` strings.
    pub fn parse(s: &str) -> Result<Self, String> {
        let usage =
            "expected udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD";
        let (scheme, rest) = s.split_once(':').ok_or_else(|| format!("{s:?}: {usage}"))?;
        let host_port = |rest: &str| -> Result<String, String> {
            let (host, port) = rest.rsplit_once(':').ok_or_else(|| format!("{s:?}: missing :PORT"))?;
            if host.is_empty() {
                return Err(format!("{s:?}: missing HOST"));
            }
            port.parse::<u16>().map_err(|_| format!("{s:?}: {port:?} is not a port"))?;
            Ok(rest.to_string())
        };
        match scheme {
            "udpin" => Ok(Endpoint::UdpIn(host_port(rest)?)),
            "udpout" | "udp" => Ok(Endpoint::UdpOut(host_port(rest)?)),
            "tcpout" | "tcp" => Ok(Endpoint::TcpOut(host_port(rest)?)),
            "tcpin" => Ok(Endpoint::TcpIn(host_port(rest)?)),
            "serial" => {
                let (device, baud) = rest.rsplit_once(':').ok_or_else(|| format!("{s:?}: missing :BAUD"))?;
                let baud = baud.parse().map_err(|_| format!("{s:?}: {baud:?} is not a baud rate"))?;
                Ok(Endpoint::Serial { device: device.to_string(), baud })
            }
            _ => Err(format!("{s:?}: unknown scheme {scheme:?}; {usage}")),
        }
    }

    fn reconnects(&self) -> bool {
        matches!(self, Endpoint::TcpOut(_))
    }

    fn mavlink_address(&self) -> String {
        match self {
            Endpoint::UdpIn(a) => format!("udpin:{a}"),
            Endpoint::UdpOut(a) => format!("udpout:{a}"),
            Endpoint::TcpOut(a) => format!("tcpout:{a}"),
            Endpoint::TcpIn(a) => format!("tcpin:{a}"),
            Endpoint::Serial { device, baud } => format!("serial:{device}:{baud}"),
        }
    }
}

/// Opens the transport. For `udpin` the socket is bound here, so port 0 picks a free port and
/// [`Link::local_addr`] tells which.
async fn open(endpoint: &Endpoint) -> std::io::Result<(Connection, Option<SocketAddr>)> {
    if let Endpoint::UdpIn(addr) = endpoint {
        let socket = std::net::UdpSocket::bind(addr)?;
        let local = socket.local_addr()?;
        let config = mavlink::UdpConfig::from_socket(socket, mavlink::UdpMode::Udpin)?;
        return Ok((config.connect_async::<MavMessage>().await?, Some(local)));
    }
    let address = endpoint.mavlink_address();
    let conn = mavlink::ConnectionAddress::parse_address(&address)?.connect_async::<MavMessage>().await?;
    Ok((conn, None))
}

/// An open MAVLink link.
pub struct Link {
    connection: Arc<RwLock<Arc<Connection>>>,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    system_id: Arc<AtomicU8>,
    component_id: u8,
    local_addr: Option<SocketAddr>,
    reader: JoinHandle<()>,
}

impl Link {
    /// Opens the link and starts its reader task. Messages go out as `system_id`/`component_id`;
    /// with a signing key they are signed, and only signed messages are accepted.
    pub async fn open(
        endpoint: &Endpoint,
        system_id: u8,
        component_id: u8,
        signing_key: Option<[u8; 32]>,
    ) -> std::io::Result<Link> {
        let (mut conn, local_addr) = open(endpoint).await?;
        configure(&mut conn, signing_key);
        let connection = Arc::new(RwLock::new(Arc::new(conn)));
        let (fan_out, _) = broadcast::channel(FAN_OUT_CAPACITY);
        let reader = tokio::spawn(read_loop(endpoint.clone(), connection.clone(), fan_out.clone(), signing_key));
        Ok(Link {
            connection,
            fan_out,
            system_id: Arc::new(AtomicU8::new(system_id)),
            component_id,
            local_addr,
            reader,
        })
    }

    /// The bound local address of a `udpin` link.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local_addr
    }

    /// Every message received from now on, with its sender.
    pub fn subscribe(&self) -> broadcast::Receiver<(MavHeader, MavMessage)> {
        self.fan_out.subscribe()
    }

    /// Sends as this link's system and component. A `udpin` link that has not heard from its peer
    /// yet drops the message (there is nobody to send to).
    pub async fn send(&self, msg: &MavMessage) -> Result<(), String> {
        self.send_as(self.system_id.load(Ordering::Relaxed), self.component_id, msg).await
    }

    /// Sends as another system and component (the mock autopilot playing a ground station).
    pub async fn send_as(&self, system_id: u8, component_id: u8, msg: &MavMessage) -> Result<(), String> {
        let header = MavHeader { system_id: u32::from(system_id), component_id, sequence: 0 };
        let conn = self.connection.read().map(|c| c.clone()).map_err(|_| "link lock poisoned".to_string())?;
        conn.send(&header, msg).await.map(|_| ()).map_err(|e| e.to_string())
    }

    /// Sends a frame as it is (the mock's hostile traffic).
    pub async fn send_raw(&self, raw: &mavlink::MAVLinkMessageRaw) -> Result<(), String> {
        let conn = self.connection.read().map(|c| c.clone()).map_err(|_| "link lock poisoned".to_string())?;
        conn.send_raw(raw).await.map(|_| ()).map_err(|e| e.to_string())
    }

    /// Our system id (the vehicle's, once known).
    pub fn system_id(&self) -> u8 {
        self.system_id.load(Ordering::Relaxed)
    }

    pub fn set_system_id(&self, id: u8) {
        self.system_id.store(id, Ordering::Relaxed);
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// MAVLink 2 out, either version in (unless signing, which needs version 2), signing if keyed.
fn configure(conn: &mut Connection, signing_key: Option<[u8; 32]>) {
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    conn.set_allow_recv_any_version(signing_key.is_none());
    conn.setup_signing(signing_key.map(super::signing::config));
}

/// Reads forever, fanning messages out; rebuilds a TCP client link after EOF or an I/O error.
async fn read_loop(
    endpoint: Endpoint,
    connection: Arc<RwLock<Arc<Connection>>>,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    signing_key: Option<[u8; 32]>,
) {
    let mut backoff = Duration::from_millis(200);
    loop {
        let Ok(conn) = connection.read().map(|c| c.clone()) else { return };
        match conn.recv().await {
            Ok(message) => {
                backoff = Duration::from_millis(200);
                // No listener is not an error: nobody is waiting for anything right now.
                let _ = fan_out.send(message);
            }
            Err(mavlink::error::MessageReadError::Parse(e)) => {
                tracing::debug!(error = %e, "malformed MAVLink frame ignored")
            }
            Err(e) if endpoint.reconnects() => {
                tracing::warn!(error = %e, endpoint = ?endpoint, "link broken; reconnecting");
                loop {
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    match open(&endpoint).await {
                        Ok((mut new, _)) => {
                            configure(&mut new, signing_key);
                            if let Ok(mut slot) = connection.write() {
                                *slot = Arc::new(new);
                            }
                            tracing::info!(endpoint = ?endpoint, "link rebuilt");
                            break;
                        }
                        Err(e) => tracing::debug!(error = %e, "reconnect failed"),
                    }
                }
            }
            Err(e) => {
                tracing::debug!(error = %e, "read error");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connection_strings_as_mavproxy_users_know_them() {
        assert_eq!(Endpoint::parse("udpin:0.0.0.0:14540"), Ok(Endpoint::UdpIn("0.0.0.0:14540".into())));
        assert_eq!(Endpoint::parse("udpout:127.0.0.1:14550"), Ok(Endpoint::UdpOut("127.0.0.1:14550".into())));
        assert_eq!(Endpoint::parse("tcpout:127.0.0.1:5760"), Ok(Endpoint::TcpOut("127.0.0.1:5760".into())));
        assert_eq!(
            Endpoint::parse("serial:/dev/ttyAMA0:921600"),
            Ok(Endpoint::Serial { device: "/dev/ttyAMA0".into(), baud: 921_600 })
        );
        assert!(Endpoint::parse("udpin:0.0.0.0").unwrap_err().contains("missing :PORT"));
        assert!(Endpoint::parse("udpin:0.0.0.0:x").unwrap_err().contains("is not a port"));
        assert!(Endpoint::parse("http://x").unwrap_err().contains("unknown scheme"));
        assert!(Endpoint::parse("serial:/dev/ttyS0:fast").unwrap_err().contains("is not a baud rate"));
    }
}
