//! A MAVLink link: the transport chosen by a connection string, one reader task that fans every
//! incoming message out to whoever listens, and sending with our own header.
//!
//! Connection strings are those MAVProxy and QGroundControl users know: `udpin:HOST:PORT` (listen;
//! cannot send until the peer has sent), `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `tcpin:HOST:PORT`
//! and `serial:DEVICE:BAUD`. A TCP link is rebuilt after EOF. Used by the agent's vehicle and by the
//! mock autopilot alike.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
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

/// What the reader saw of signing, so that a mismatch can be named instead of looking like
/// silence: frames the key rejected, and signed frames heard without a key.
#[derive(Debug, Default)]
pub struct SigningStats {
    /// Frames accepted and fanned out.
    pub accepted: AtomicU64,
    /// With a key: MAVLink 2 frames signed with another key (or replayed).
    pub bad_signature: AtomicU64,
    /// With a key: unsigned frames (MAVLink 1 or unsigned 2), dropped.
    pub unsigned: AtomicU64,
    /// Without a key: frames that were signed (the peer signs, and will ignore our unsigned ones).
    pub signed_without_key: AtomicU64,
}

impl SigningStats {
    /// Why nothing may be understood on this link, if signing is the likely cause.
    pub fn hint(&self, keyed: bool) -> Option<String> {
        let (bad, unsigned, signed) = (
            self.bad_signature.load(Ordering::Relaxed),
            self.unsigned.load(Ordering::Relaxed),
            self.signed_without_key.load(Ordering::Relaxed),
        );
        if keyed && bad > 0 {
            Some(format!(
                "{bad} frames arrived signed with another key: check that mavlink.signing_key holds the autopilot's secret"
            ))
        } else if keyed && unsigned > 0 && self.accepted.load(Ordering::Relaxed) == 0 {
            Some(format!(
                "{unsigned} unsigned frames arrived and were dropped: the autopilot does not sign; give it the key, or unset mavlink.signing_key"
            ))
        } else if !keyed && signed > 0 {
            Some(
                "the autopilot signs its messages (MAVLink 2 signing) and mavlink.signing_key is not set: it ignores unsigned commands"
                    .to_string(),
            )
        } else {
            None
        }
    }
}

/// An open MAVLink link.
pub struct Link {
    connection: Arc<RwLock<Arc<Connection>>>,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    system_id: Arc<AtomicU8>,
    component_id: u8,
    local_addr: Option<SocketAddr>,
    /// Signs what is sent and checks what arrives, when keyed.
    signing: Option<Arc<mavlink::SigningData>>,
    stats: Arc<SigningStats>,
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
        configure(&mut conn);
        let connection = Arc::new(RwLock::new(Arc::new(conn)));
        let (fan_out, _) = broadcast::channel(FAN_OUT_CAPACITY);
        let signing = signing_key.map(|key| Arc::new(mavlink::SigningData::from_config(super::signing::config(key))));
        let stats = Arc::new(SigningStats::default());
        let reader = tokio::spawn(read_loop(
            endpoint.clone(),
            connection.clone(),
            fan_out.clone(),
            signing.clone(),
            stats.clone(),
        ));
        Ok(Link {
            connection,
            fan_out,
            system_id: Arc::new(AtomicU8::new(system_id)),
            component_id,
            local_addr,
            signing,
            stats,
            reader,
        })
    }

    /// What the reader saw of signing.
    pub fn signing_stats(&self) -> &SigningStats {
        &self.stats
    }

    /// Whether this link signs (and checks signatures).
    pub fn keyed(&self) -> bool {
        self.signing.is_some()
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
        match &self.signing {
            Some(signing) => {
                let mut frame = mavlink::MAVLinkV2MessageRaw::new();
                frame.serialize_message_for_signing(header, msg);
                signing.sign_message(&mut frame);
                conn.send_raw(&mavlink::MAVLinkMessageRaw::V2(frame)).await.map(|_| ()).map_err(|e| e.to_string())
            }
            None => conn.send(&header, msg).await.map(|_| ()).map_err(|e| e.to_string()),
        }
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

/// MAVLink 2 out, either version in. Signing is the link's own work ([`Link::send_as`] and
/// [`accept`]), so that a frame signed with another key can be counted, not silently dropped.
fn configure(conn: &mut Connection) {
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    conn.set_allow_recv_any_version(true);
    conn.setup_signing(None);
}

/// Checks a frame against the link's signing (counting what it refuses) and decodes it.
fn accept(
    raw: &mavlink::MAVLinkMessageRaw,
    signing: Option<&mavlink::SigningData>,
    stats: &SigningStats,
) -> Option<(MavHeader, MavMessage)> {
    use mavlink::MAVLinkMessageRaw::{V1, V2};
    let signed = matches!(raw, V2(f) if f.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED != 0);
    match (signing, raw) {
        (Some(_), V1(_)) => {
            stats.unsigned.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        (Some(_), V2(_)) if !signed => {
            stats.unsigned.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        (Some(data), V2(frame)) if !data.verify_signature(frame) => {
            stats.bad_signature.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        (None, _) if signed => {
            stats.signed_without_key.fetch_add(1, Ordering::Relaxed);
        }
        _ => {}
    }
    let message = match <MavMessage as mavlink::Message>::parse(raw.version(), raw.message_id(), raw.payload()) {
        Ok(m) => m,
        Err(e) => {
            tracing::debug!(error = %e, "malformed MAVLink frame ignored");
            return None;
        }
    };
    stats.accepted.fetch_add(1, Ordering::Relaxed);
    let header = MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
    Some((header, message))
}

/// Reads forever, fanning messages out; rebuilds a TCP client link after EOF or an I/O error.
async fn read_loop(
    endpoint: Endpoint,
    connection: Arc<RwLock<Arc<Connection>>>,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    signing: Option<Arc<mavlink::SigningData>>,
    stats: Arc<SigningStats>,
) {
    let mut backoff = Duration::from_millis(200);
    loop {
        let Ok(conn) = connection.read().map(|c| c.clone()) else { return };
        match conn.recv_raw().await {
            Ok(raw) => {
                backoff = Duration::from_millis(200);
                if let Some(message) = accept(&raw, signing.as_deref(), &stats) {
                    // No listener is not an error: nobody is waiting for anything right now.
                    let _ = fan_out.send(message);
                }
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
                            configure(&mut new);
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
