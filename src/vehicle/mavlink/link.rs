//! A MAVLink link: the transport chosen by a connection string, one reader task that fans every
//! incoming message out to whoever listens, and sending with our own header.
//!
//! Connection strings are those MAVProxy, pymavlink and MAVSDK users know ([`Endpoint::parse`]):
//! `udpin:HOST:PORT` or `udp:` (listen; cannot send until the peer has sent), `udpout:HOST:PORT`,
//! `tcp:HOST:PORT`, `tcpin:HOST:PORT`, `serial:DEVICE:BAUD` or `DEVICE,BAUD`, and MAVSDK's URLs
//! (`udpin://:14540`, `tcp://HOST:PORT`, `serial:///dev/ttyACM0:57600`); `memory:NAME` is the
//! in-process transport of the tests ([`super::memory`]). A TCP link is rebuilt after EOF. Used by the agent's vehicle and by the
//! mock autopilot alike.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, PoisonError, RwLock};
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{AsyncConnectable, AsyncMavConnection, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader};
use tokio::sync::broadcast;
use tokio::task::JoinHandle;

use super::memory;
use super::tlog::Tlog;

type Connection = mavlink::AsyncConnection<MavMessage>;

/// How many incoming messages a slow listener may fall behind before it misses some.
const FAN_OUT_CAPACITY: usize = 4096;

/// The forms a user is told about (the tests' `memory:` is not one of them).
const USAGE: &str = "expected udpin:HOST:PORT (listen), udpout:HOST:PORT (send), tcp:HOST:PORT, tcpin:HOST:PORT, \
                     serial:DEVICE:BAUD, DEVICE,BAUD, or a MAVSDK URL (udpin://:14540, tcp://HOST:PORT, serial:///dev/ttyACM0:57600)";

/// What can go wrong with a link.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// A connection string that is none of the known forms.
    #[error("{input:?}: {problem}")]
    Address { input: String, problem: String },
    /// The transport could not be opened (bind, connect, open the serial device).
    #[error("{endpoint}: {source}")]
    Open { endpoint: String, source: std::io::Error },
    /// A message could not be written.
    #[error("send: {0}")]
    Send(#[from] mavlink::error::MessageWriteError),
}

/// A parsed connection string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    UdpIn(String),
    UdpOut(String),
    TcpOut(String),
    TcpIn(String),
    Serial {
        device: String,
        baud: u32,
    },
    /// In-process, by name (tests).
    Memory(String),
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::UdpIn(a) => write!(f, "udpin:{a}"),
            Endpoint::UdpOut(a) => write!(f, "udpout:{a}"),
            Endpoint::TcpOut(a) => write!(f, "tcpout:{a}"),
            Endpoint::TcpIn(a) => write!(f, "tcpin:{a}"),
            Endpoint::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
            Endpoint::Memory(name) => write!(f, "memory:{name}"),
        }
    }
}

impl std::str::FromStr for Endpoint {
    type Err = LinkError;

    fn from_str(s: &str) -> Result<Self, LinkError> {
        Endpoint::parse(s)
    }
}

impl Endpoint {
    /// Parses a connection string in any of the forms MAVProxy, pymavlink and MAVSDK users type:
    ///
    /// - MAVProxy and pymavlink: `udpin:HOST:PORT` and `udp:HOST:PORT` listen, `udpout:HOST:PORT`
    ///   sends, `tcp:HOST:PORT` connects, `tcpin:HOST:PORT` listens, `DEVICE,BAUD` is a serial port;
    /// - MAVSDK: `udpin://[HOST]:PORT` and `udp://[HOST]:PORT` listen (no host: every interface),
    ///   `udpout://HOST:PORT` sends, `tcp://` and `tcpout://HOST:PORT` connect,
    ///   `tcpin://[HOST]:PORT` listens, `serial://DEVICE:BAUD` (`serial:///dev/ttyACM0:57600`);
    /// - ours: `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`, and `memory:NAME` for the tests.
    pub fn parse(s: &str) -> Result<Self, LinkError> {
        let bad = |problem: String| LinkError::Address { input: s.to_string(), problem };
        // MAVProxy's serial form: a device path, a comma, the baud rate.
        if let Some((device, baud)) = s.split_once(',').filter(|(device, _)| !device.contains(':')) {
            return Ok(Endpoint::Serial { device: device.to_string(), baud: baud_rate(baud).map_err(bad)? });
        }
        if s.starts_with('/') || s.starts_with("COM") {
            return Err(bad(format!("missing ,BAUD: a serial port is given as {s},57600 or serial:{s}:57600")));
        }
        let (scheme, rest, url) = match s.split_once("://") {
            Some((scheme, rest)) => (scheme, rest, true),
            None => {
                let (scheme, rest) = s.split_once(':').ok_or_else(|| bad(USAGE.to_string()))?;
                (scheme, rest, false)
            }
        };
        // A MAVSDK URL that listens may leave the host out: every interface, as MAVSDK binds it.
        let host_port = |rest: &str, listens: bool| -> Result<String, LinkError> {
            let (host, port) = rest.rsplit_once(':').ok_or_else(|| bad("missing :PORT".into()))?;
            port.parse::<u16>().map_err(|_| bad(format!("{port:?} is not a port")))?;
            match host {
                "" if url && listens => Ok(format!("0.0.0.0:{port}")),
                "" => Err(bad("missing HOST".into())),
                _ => Ok(rest.to_string()),
            }
        };
        match scheme {
            "udpin" | "udp" => Ok(Endpoint::UdpIn(host_port(rest, true)?)),
            "udpout" => Ok(Endpoint::UdpOut(host_port(rest, false)?)),
            "tcpout" | "tcp" => Ok(Endpoint::TcpOut(host_port(rest, false)?)),
            "tcpin" => Ok(Endpoint::TcpIn(host_port(rest, true)?)),
            "serial" => {
                let (device, baud) = rest.rsplit_once(':').ok_or_else(|| bad("missing :BAUD".into()))?;
                if device.is_empty() {
                    return Err(bad("missing DEVICE".into()));
                }
                Ok(Endpoint::Serial { device: device.to_string(), baud: baud_rate(baud).map_err(bad)? })
            }
            "memory" if !url && !rest.is_empty() => Ok(Endpoint::Memory(rest.to_string())),
            "memory" if !url => Err(bad("missing NAME".into())),
            _ => Err(bad(format!("unknown scheme {scheme:?}; {USAGE}"))),
        }
    }

    fn reconnects(&self) -> bool {
        matches!(self, Endpoint::TcpOut(_))
    }
}

fn baud_rate(baud: &str) -> Result<u32, String> {
    match baud.parse() {
        Ok(0) | Err(_) => Err(format!("{baud:?} is not a baud rate")),
        Ok(b) => Ok(b),
    }
}

/// Opens a network or serial transport, with the mavlink crate's own configurations. For `udpin`
/// and `tcpin` the socket is bound here, so port 0 picks a free port and [`Link::local_addr`]
/// tells which.
async fn connect(endpoint: &Endpoint) -> std::io::Result<(Connection, Option<SocketAddr>)> {
    let conn = match endpoint {
        Endpoint::UdpIn(addr) => {
            let socket = std::net::UdpSocket::bind(addr)?;
            let local = socket.local_addr()?;
            let config = mavlink::UdpConfig::from_socket(socket, mavlink::UdpMode::Udpin)?;
            return Ok((config.connect_async::<MavMessage>().await?, Some(local)));
        }
        Endpoint::UdpOut(addr) => {
            mavlink::UdpConfig::new(addr.clone(), mavlink::UdpMode::Udpout).connect_async::<MavMessage>().await?
        }
        Endpoint::TcpOut(addr) => {
            mavlink::TcpConfig::new(addr.clone(), mavlink::TcpMode::TcpOut).connect_async::<MavMessage>().await?
        }
        Endpoint::TcpIn(addr) => {
            // Bound here, so that the port a `tcpin:HOST:0` picked can be said before the wait.
            let listener = std::net::TcpListener::bind(addr)?;
            let local = listener.local_addr()?;
            tracing::info!(listening = %local, "waiting for the autopilot to connect on tcp {local}");
            return Ok((
                mavlink::TcpConfig::from_listener(listener)?.connect_async::<MavMessage>().await?,
                Some(local),
            ));
        }
        Endpoint::Serial { device, baud } => {
            mavlink::SerialConfig::new(device.clone(), *baud).connect_async::<MavMessage>().await?
        }
        Endpoint::Memory(_) => unreachable!("memory links are opened by Link::open"),
    };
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

/// Where frames go out.
enum Transport {
    /// A network or serial connection; a TCP client's is replaced when rebuilt.
    Net(Arc<RwLock<Arc<Connection>>>),
    Memory(memory::Sender),
}

/// Where frames come in from: what the reader task owns.
enum Source {
    Net { endpoint: Endpoint, connection: Arc<RwLock<Arc<Connection>>> },
    Memory(memory::Side),
}

/// An open MAVLink link.
pub struct Link {
    transport: Transport,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    system_id: AtomicU8,
    component_id: u8,
    /// The sequence number of the frames this link builds itself (signed ones, memory ones).
    sequence: AtomicU8,
    local_addr: Option<SocketAddr>,
    /// Signs what is sent and checks what arrives, when keyed.
    signing: Option<Arc<mavlink::SigningData>>,
    stats: Arc<SigningStats>,
    /// Every frame sent and heard goes here too.
    tlog: Arc<Tlog>,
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
    ) -> Result<Link, LinkError> {
        Link::open_recorded(endpoint, system_id, component_id, signing_key, Tlog::off()).await
    }

    /// [`Link::open`], writing every frame sent and heard (signed by another key, or not
    /// understood, too) to `tlog`.
    pub async fn open_recorded(
        endpoint: &Endpoint,
        system_id: u8,
        component_id: u8,
        signing_key: Option<[u8; 32]>,
        tlog: Arc<Tlog>,
    ) -> Result<Link, LinkError> {
        let (transport, source, local_addr) = match endpoint {
            Endpoint::Memory(name) => {
                let side = memory::open(name);
                (Transport::Memory(side.sender()), Source::Memory(side), None)
            }
            _ => {
                let (mut conn, local_addr) = connect(endpoint)
                    .await
                    .map_err(|source| LinkError::Open { endpoint: endpoint.to_string(), source })?;
                configure(&mut conn);
                let connection = Arc::new(RwLock::new(Arc::new(conn)));
                let source = Source::Net { endpoint: endpoint.clone(), connection: connection.clone() };
                (Transport::Net(connection), source, local_addr)
            }
        };
        let (fan_out, _) = broadcast::channel(FAN_OUT_CAPACITY);
        let signing = signing_key.map(|key| Arc::new(mavlink::SigningData::from_config(super::signing::config(key))));
        let stats = Arc::new(SigningStats::default());
        let reader = tokio::spawn(read_loop(source, fan_out.clone(), signing.clone(), stats.clone(), tlog.clone()));
        Ok(Link {
            transport,
            fan_out,
            system_id: AtomicU8::new(system_id),
            component_id,
            sequence: AtomicU8::new(0),
            local_addr,
            signing,
            stats,
            tlog,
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

    /// The bound local address of a `udpin` or `tcpin` link.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local_addr
    }

    /// Every message received from now on, with its sender.
    pub fn subscribe(&self) -> broadcast::Receiver<(MavHeader, MavMessage)> {
        self.fan_out.subscribe()
    }

    /// Sends as this link's system and component. A `udpin` link that has not heard from its peer
    /// yet drops the message (there is nobody to send to).
    pub async fn send(&self, msg: &MavMessage) -> Result<(), LinkError> {
        self.send_as(self.system_id.load(Ordering::Relaxed), self.component_id, msg).await
    }

    /// Sends as another system and component (the mock autopilot playing a ground station).
    pub async fn send_as(&self, system_id: u8, component_id: u8, msg: &MavMessage) -> Result<(), LinkError> {
        let sequence = self.sequence.fetch_add(1, Ordering::Relaxed);
        let header = MavHeader { system_id: u32::from(system_id), component_id, sequence };
        // Framed here, not by the connection, so that what is signed and what is recorded are
        // the bytes that go out.
        let mut frame = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(signing) => {
                frame.serialize_message_for_signing(header, msg);
                signing.sign_message(&mut frame);
            }
            None => frame.serialize_message(header, msg),
        }
        self.send_raw(&MAVLinkMessageRaw::V2(frame)).await
    }

    /// Sends a frame as it is (the mock's hostile traffic).
    pub async fn send_raw(&self, raw: &MAVLinkMessageRaw) -> Result<(), LinkError> {
        self.tlog.frame(raw_bytes(raw));
        match &self.transport {
            Transport::Net(connection) => {
                let conn = connection.read().unwrap_or_else(PoisonError::into_inner).clone();
                conn.send_raw(raw).await.map(|_| ()).map_err(LinkError::from)
            }
            Transport::Memory(tx) => {
                tx.send(raw_bytes(raw).to_vec());
                Ok(())
            }
        }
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

/// A frame's bytes as they go over the wire.
fn raw_bytes(raw: &MAVLinkMessageRaw) -> &[u8] {
    match raw {
        MAVLinkMessageRaw::V1(frame) => frame.raw_bytes(),
        MAVLinkMessageRaw::V2(frame) => frame.raw_bytes(),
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
    raw: &MAVLinkMessageRaw,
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

/// Reads until the link is dropped, fanning messages out.
async fn read_loop(
    source: Source,
    fan_out: broadcast::Sender<(MavHeader, MavMessage)>,
    signing: Option<Arc<mavlink::SigningData>>,
    stats: Arc<SigningStats>,
    tlog: Arc<Tlog>,
) {
    let deliver = |raw: &MAVLinkMessageRaw| {
        tlog.frame(raw_bytes(raw));
        if let Some(message) = accept(raw, signing.as_deref(), &stats) {
            // No listener is not an error: nobody is waiting for anything right now.
            let _ = fan_out.send(message);
        }
    };
    match source {
        Source::Memory(mut side) => {
            while let Some(bytes) = side.recv().await {
                // One frame per delivery; a frame with a broken checksum reads as nothing.
                match mavlink::MavlinkReader::new(&bytes[..]).read_any_raw_message::<MavMessage>() {
                    Ok(raw) => deliver(&raw),
                    Err(e) => tracing::debug!(error = %e, "malformed MAVLink frame ignored"),
                }
            }
        }
        Source::Net { endpoint, connection } => read_net(endpoint, connection, deliver).await,
    }
}

/// Reads a network or serial link forever; rebuilds a TCP client link after EOF or an I/O error.
async fn read_net(endpoint: Endpoint, connection: Arc<RwLock<Arc<Connection>>>, deliver: impl Fn(&MAVLinkMessageRaw)) {
    let mut backoff = Duration::from_millis(200);
    loop {
        let conn = connection.read().unwrap_or_else(PoisonError::into_inner).clone();
        match conn.recv_raw().await {
            Ok(raw) => {
                backoff = Duration::from_millis(200);
                deliver(&raw);
            }
            Err(mavlink::error::MessageReadError::Parse(e)) => {
                tracing::debug!(error = %e, "malformed MAVLink frame ignored")
            }
            Err(e) if endpoint.reconnects() => {
                tracing::warn!(error = %e, %endpoint, "link broken; reconnecting");
                loop {
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    match connect(&endpoint).await {
                        Ok((mut new, _)) => {
                            configure(&mut new);
                            *connection.write().unwrap_or_else(PoisonError::into_inner) = Arc::new(new);
                            tracing::info!(%endpoint, "link rebuilt");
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
    use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, STATUSTEXT_DATA};

    fn problem(s: &str) -> String {
        match Endpoint::parse(s) {
            Err(LinkError::Address { problem, .. }) => problem,
            other => panic!("{s}: {other:?}"),
        }
    }

    #[test]
    fn connection_strings_as_mavproxy_users_know_them() {
        let ok = |s: &str| Endpoint::parse(s).unwrap();
        assert_eq!(ok("udpin:0.0.0.0:14540"), Endpoint::UdpIn("0.0.0.0:14540".into()));
        assert_eq!(
            ok("udp:127.0.0.1:14540"),
            Endpoint::UdpIn("127.0.0.1:14540".into()),
            "udp: listens, as in MAVProxy"
        );
        assert_eq!(ok("udpout:127.0.0.1:14550"), Endpoint::UdpOut("127.0.0.1:14550".into()));
        assert_eq!(ok("tcp:127.0.0.1:5760"), Endpoint::TcpOut("127.0.0.1:5760".into()));
        assert_eq!(ok("tcpout:127.0.0.1:5760"), Endpoint::TcpOut("127.0.0.1:5760".into()));
        assert_eq!(ok("tcpin:0.0.0.0:5760"), Endpoint::TcpIn("0.0.0.0:5760".into()));
        assert_eq!(ok("serial:/dev/ttyAMA0:921600"), Endpoint::Serial { device: "/dev/ttyAMA0".into(), baud: 921_600 });
        assert_eq!(ok("/dev/ttyACM0,57600"), Endpoint::Serial { device: "/dev/ttyACM0".into(), baud: 57_600 });
        assert_eq!(ok("memory:test"), Endpoint::Memory("test".into()));
        for s in ["udpin:0.0.0.0:14540", "tcpin:127.0.0.1:5760", "serial:/dev/ttyS0:57600", "memory:x"] {
            assert_eq!(ok(s).to_string(), s, "printed as parsed");
        }
        assert_eq!(problem("udpin:0.0.0.0"), "missing :PORT");
        assert_eq!(problem("udpin::14540"), "missing HOST");
        assert!(problem("udpin:0.0.0.0:x").contains("is not a port"));
        assert!(problem("http://x").contains("unknown scheme"));
        assert!(problem("serial:/dev/ttyS0:fast").contains("is not a baud rate"));
        assert!(problem("/dev/ttyS0,0").contains("is not a baud rate"));
        assert!(problem("/dev/ttyACM0").contains("/dev/ttyACM0,57600"), "{}", problem("/dev/ttyACM0"));
        assert_eq!(problem("memory:"), "missing NAME");
        assert_eq!(Endpoint::parse("udpin:0.0.0.0").unwrap_err().to_string(), "\"udpin:0.0.0.0\": missing :PORT");
    }

    #[test]
    fn connection_urls_as_mavsdk_users_know_them() {
        let ok = |s: &str| Endpoint::parse(s).unwrap();
        assert_eq!(ok("udp://:14540"), Endpoint::UdpIn("0.0.0.0:14540".into()), "no host: every interface");
        assert_eq!(ok("udpin://0.0.0.0:14540"), Endpoint::UdpIn("0.0.0.0:14540".into()));
        assert_eq!(ok("udpin://127.0.0.1:14540"), Endpoint::UdpIn("127.0.0.1:14540".into()));
        assert_eq!(ok("udpout://192.168.1.12:14550"), Endpoint::UdpOut("192.168.1.12:14550".into()));
        assert_eq!(ok("tcp://127.0.0.1:5760"), Endpoint::TcpOut("127.0.0.1:5760".into()));
        assert_eq!(ok("tcpout://127.0.0.1:5760"), Endpoint::TcpOut("127.0.0.1:5760".into()));
        assert_eq!(ok("tcpin://:5760"), Endpoint::TcpIn("0.0.0.0:5760".into()));
        assert_eq!(ok("serial:///dev/ttyACM0:57600"), Endpoint::Serial { device: "/dev/ttyACM0".into(), baud: 57_600 });
        // Sending needs somewhere to send to.
        assert_eq!(problem("udpout://:14550"), "missing HOST");
        assert_eq!(problem("tcp://:5760"), "missing HOST");
        assert_eq!(problem("serial:///dev/ttyACM0"), "missing :BAUD");
        assert!(problem("memory://x").contains("unknown scheme"), "the tests' transport is not a URL");
        // The usage names what users type, not the tests' transport.
        let usage = problem("nonsense");
        assert!(usage.contains("udpin://:14540") && !usage.contains("memory"), "{usage}");
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    async fn next(rx: &mut broadcast::Receiver<(MavHeader, MavMessage)>) -> (MavHeader, MavMessage) {
        tokio::time::timeout(Duration::from_secs(5), rx.recv()).await.expect("a message within 5 s").unwrap()
    }

    #[tokio::test]
    async fn a_memory_link_carries_real_frames_both_ways_with_their_senders() {
        let autopilot = Link::open(&Endpoint::Memory("link-test".into()), 1, 1, None).await.unwrap();
        let companion = Link::open(&Endpoint::Memory("link-test".into()), 1, 191, None).await.unwrap();
        let (mut at_autopilot, mut at_companion) = (autopilot.subscribe(), companion.subscribe());
        companion.send(&heartbeat()).await.unwrap();
        let (header, msg) = next(&mut at_autopilot).await;
        assert_eq!((header.system_id, header.component_id), (1, 191));
        assert!(matches!(msg, MavMessage::HEARTBEAT(_)));
        let text = MavMessage::STATUSTEXT(STATUSTEXT_DATA { text: "hello".into(), ..Default::default() });
        autopilot.send_as(255, 190, &text).await.unwrap();
        let (header, msg) = next(&mut at_companion).await;
        assert_eq!((header.system_id, header.component_id), (255, 190));
        assert!(matches!(msg, MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap().starts_with("hello")));
        // A broken checksum is dropped, as on a socket.
        let mut broken = MAVLinkV2MessageRaw::new();
        broken.serialize_message(MavHeader::default(), &heartbeat());
        let len = broken.raw_bytes().len();
        broken.as_mut_slice()[len - 1] ^= 0x5a;
        autopilot.send_raw(&MAVLinkMessageRaw::V2(broken)).await.unwrap();
        autopilot.send(&heartbeat()).await.unwrap();
        let (header, _) = next(&mut at_companion).await;
        assert_eq!(header.component_id, 1, "the broken frame was dropped, the good one came");
    }

    #[tokio::test]
    async fn a_keyed_memory_link_accepts_only_frames_signed_with_its_key() {
        let key = [7u8; 32];
        let autopilot = Link::open(&Endpoint::Memory("link-signed".into()), 1, 1, Some(key)).await.unwrap();
        let good = Link::open(&Endpoint::Memory("link-signed".into()), 1, 191, Some(key)).await.unwrap();
        let mut heard = autopilot.subscribe();
        good.send(&heartbeat()).await.unwrap();
        assert_eq!(next(&mut heard).await.0.component_id, 191);
        drop(good);
        let stranger = Link::open(&Endpoint::Memory("link-signed".into()), 1, 191, Some([8u8; 32])).await.unwrap();
        let unsigned = Link::open(&Endpoint::Memory("link-signed".into()), 1, 191, None).await.unwrap();
        stranger.send(&heartbeat()).await.unwrap();
        unsigned.send(&heartbeat()).await.unwrap();
        let counted = async {
            while autopilot.signing_stats().unsigned.load(Ordering::Relaxed) == 0 {
                tokio::task::yield_now().await;
            }
        };
        tokio::time::timeout(Duration::from_secs(5), counted).await.expect("both frames read");
        assert_eq!(autopilot.signing_stats().bad_signature.load(Ordering::Relaxed), 1);
        assert!(heard.try_recv().is_err(), "neither was accepted");
        assert!(autopilot.signing_stats().hint(true).unwrap().contains("another key"));
    }
}
