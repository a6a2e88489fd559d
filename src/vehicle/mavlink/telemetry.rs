//! What the autopilot says: which messages are trusted and the latest state they give, kept in a
//! `watch` channel by the telemetry task.

use mavlink::dialects::ardupilotmega::{
    HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::time::Instant;

use super::Flavour;
use crate::plan::GeoPoint;

/// A global position as the autopilot reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    pub lat: f64,
    pub lon: f64,
    /// Metres AMSL.
    pub alt_amsl: f64,
    /// Metres above home.
    pub rel_alt: f64,
    /// Ground speed, m/s.
    pub ground_speed: f64,
}

/// The position the autopilot flies to, as its `POSITION_TARGET_GLOBAL_INT` says: when it was
/// heard, latitude and longitude in 1e-7 degrees, and the altitude in `frame`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Echo {
    pub at: Instant,
    pub lat_int: i32,
    pub lon_int: i32,
    pub alt: f32,
    pub frame: mavlink::dialects::ardupilotmega::MavFrame,
}

impl Echo {
    pub fn lat(&self) -> f64 {
        f64::from(self.lat_int) * 1e-7
    }

    pub fn lon(&self) -> f64 {
        f64::from(self.lon_int) * 1e-7
    }
}

/// An autopilot heard on the link: its system, component and family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Autopilot {
    pub system: u8,
    pub component: u8,
    pub flavour: Flavour,
}

/// MAV_COMP_ID_AUTOPILOT1: the component an autopilot speaks as.
const AUTOPILOT_COMPONENT: u8 = 1;

/// Whether a heartbeat is that of a multicopter's autopilot, the only vehicle the agent flies:
/// from an autopilot component, of a PX4 or ArduPilot autopilot, of a rotorcraft type. A ground
/// station, a companion, a camera or gimbal, or another kind of vehicle is not adopted.
fn multicopter_autopilot(hb: &HEARTBEAT_DATA, component: u8) -> Option<Flavour> {
    use MavType::*;
    let rotorcraft = matches!(
        hb.mavtype,
        MAV_TYPE_QUADROTOR
            | MAV_TYPE_COAXIAL
            | MAV_TYPE_HELICOPTER
            | MAV_TYPE_HEXAROTOR
            | MAV_TYPE_OCTOROTOR
            | MAV_TYPE_TRICOPTER
            | MAV_TYPE_DODECAROTOR
            | MAV_TYPE_DECAROTOR
            | MAV_TYPE_GENERIC_MULTIROTOR
    );
    if component == AUTOPILOT_COMPONENT && rotorcraft { Flavour::from_autopilot(hb.autopilot) } else { None }
}

/// The latest of everything the autopilot said, kept by the telemetry task.
#[derive(Debug, Clone, Default)]
pub struct Telemetry {
    /// The autopilot adopted by [`MavlinkVehicle::connect`]: only its messages are trusted.
    pub autopilot: Option<Autopilot>,
    /// Every multicopter autopilot heard on the link, in order.
    pub autopilots: Vec<Autopilot>,
    /// Heartbeats heard that are no multicopter's autopilot, `(system, component, type)`, for the
    /// error when none is found.
    pub not_autopilots: Vec<(u8, u8, MavType)>,
    /// The last heartbeat of each autopilot in `autopilots`, so the one adopted starts from it.
    last_of_each: Vec<(Autopilot, Instant, HEARTBEAT_DATA)>,
    pub last_heartbeat: Option<Instant>,
    pub armed: bool,
    pub custom_mode: u32,
    pub system_status: Option<MavState>,
    /// `None` until the estimator has a fix (GLOBAL_POSITION_INT is all zeros before).
    pub fix: Option<Fix>,
    pub home: Option<GeoPoint>,
    pub on_ground: Option<bool>,
    /// The autopilot's last STATUSTEXTs, oldest first: when, how severe, what.
    pub status_texts: std::collections::VecDeque<(Instant, MavSeverity, String)>,
    /// The last POSITION_TARGET_GLOBAL_INT: the position the autopilot is flying to (ArduPilot's
    /// echo of a GUIDED target, PX4's current setpoint).
    pub target_echo: Option<Echo>,
    /// The autopilot's own clock, seconds since boot, from its last timestamped position.
    pub boot_s: Option<f64>,
    /// The battery left, %: BATTERY_STATUS of battery 0 where the autopilot sends it, else
    /// SYS_STATUS; `None` while neither says (−1 is "unknown" in both).
    pub battery_pct: Option<f64>,
    /// Whether BATTERY_STATUS was heard: it then wins over SYS_STATUS.
    battery_status_heard: bool,
    /// The autopilot's mission as MISSION_CURRENT last gave it: its item count and `mission_id`
    /// (PX4's checksum of it; 0 where not given).
    pub mission_seen: Option<(u16, u32)>,
    /// How many times the autopilot's mission was seen to change (an upload while connected).
    pub mission_changes: u64,
    /// Messages heard from the adopted autopilot so far: orders what was heard when.
    heard: u64,
    /// The value of `heard` at the last position, and when `custom_mode` last changed: a position
    /// older than the mode change says nothing about where the vehicle was in the new mode.
    fix_heard: u64,
    mode_heard: u64,
    /// The value of `heard` when the arming state last changed, and at the last landed state.
    arm_heard: u64,
    landed_heard: u64,
}

/// How many STATUSTEXTs are kept to explain a refusal.
const STATUS_TEXTS_KEPT: usize = 16;

impl Telemetry {
    /// What a heartbeat of the adopted autopilot says.
    fn heartbeat(&mut self, hb: &HEARTBEAT_DATA, at: Instant) {
        self.last_heartbeat = Some(at);
        let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        if armed != self.armed {
            self.arm_heard = self.heard;
        }
        self.armed = armed;
        if self.custom_mode != hb.custom_mode {
            self.mode_heard = self.heard;
        }
        self.custom_mode = hb.custom_mode;
        self.system_status = Some(hb.system_status);
    }

    /// The last position if it was heard after the last change of flight mode: on a lossy link the
    /// last position may be from before the switch, from where the vehicle was in the old mode.
    pub fn fix_in_this_mode(&self) -> Option<Fix> {
        self.fix.filter(|_| self.fix_heard > self.mode_heard)
    }

    /// Whether a position, and a landed state if the autopilot sends them, were heard since the
    /// arming state and the mode last changed: on a lossy link, the last position heard may be one
    /// from before a landing, still high above home (docs/daemon.md#between-missions).
    pub fn settled(&self) -> bool {
        let since = self.arm_heard.max(self.mode_heard);
        self.fix_heard > since && (self.landed_heard == 0 || self.landed_heard > since)
    }

    /// Trusts `autopilot` from now on, starting from its last heartbeat.
    pub(super) fn adopt(&mut self, autopilot: Autopilot) {
        self.autopilot = Some(autopilot);
        if let Some((_, at, hb)) = self.last_of_each.iter().find(|(a, _, _)| *a == autopilot).cloned() {
            self.heartbeat(&hb, at);
        }
    }
}

/// A `battery_remaining` field: 0–100 %, or unknown (−1, or anything else out of range).
fn percent(remaining: i8) -> Option<f64> {
    (0..=100).contains(&remaining).then_some(f64::from(remaining))
}

/// The vehicle side of the MAVLink vehicle: which messages to trust and what they mean.
pub(super) fn track_telemetry(tel: &mut Telemetry, header: &mavlink::MavHeader, msg: &MavMessage, pinned_system: u8) {
    let from_sys = u8::try_from(header.system_id).unwrap_or(0);
    if let MavMessage::HEARTBEAT(hb) = msg {
        let comp = header.component_id;
        match multicopter_autopilot(hb, comp) {
            Some(flavour) => {
                let heard = Autopilot { system: from_sys, component: comp, flavour };
                tel.last_of_each.retain(|(a, _, _)| *a != heard);
                tel.last_of_each.push((heard, Instant::now(), hb.clone()));
                if !tel.autopilots.contains(&heard) && tel.autopilots.len() < 16 {
                    tel.autopilots.push(heard);
                    if let Some(ours) = tel.autopilot.filter(|ours| *ours != heard) {
                        if pinned_system == 0 {
                            tracing::warn!(
                                system = from_sys,
                                component = comp,
                                ?flavour,
                                ours = ours.system,
                                "another autopilot on the link: ignored; only system {} is flown (pin mavlink.system_id)",
                                ours.system
                            );
                        } else {
                            tracing::info!(
                                system = from_sys,
                                ours = ours.system,
                                "another autopilot on the link: ignored (mavlink.system_id = {pinned_system})"
                            );
                        }
                    }
                }
            }
            None if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                && !tel.not_autopilots.iter().any(|&(s, c, _)| s == from_sys && c == comp)
                && tel.not_autopilots.len() < 16 =>
            {
                tel.not_autopilots.push((from_sys, comp, hb.mavtype));
            }
            None => {}
        }
    }
    let Some(Autopilot { system: sys, component: comp, .. }) = tel.autopilot else { return };
    // Only the autopilot itself: other systems on the link, and other components of the vehicle
    // (a camera, a gimbal, a second GPS), may send the same messages with other meanings.
    if from_sys != sys || header.component_id != comp {
        return;
    }
    tel.heard += 1;
    match msg {
        MavMessage::HEARTBEAT(hb) => tel.heartbeat(hb, Instant::now()),
        MavMessage::GLOBAL_POSITION_INT(p) => {
            tel.fix_heard = tel.heard;
            tel.boot_s = Some(f64::from(p.time_boot_ms) / 1000.0);
            tel.fix = (p.lat != 0 || p.lon != 0).then(|| Fix {
                lat: f64::from(p.lat) * 1e-7,
                lon: f64::from(p.lon) * 1e-7,
                alt_amsl: f64::from(p.alt) * 1e-3,
                rel_alt: f64::from(p.relative_alt) * 1e-3,
                ground_speed: f64::from(p.vx).hypot(f64::from(p.vy)) * 0.01,
            });
        }
        MavMessage::HOME_POSITION(h) if h.latitude != 0 || h.longitude != 0 => {
            tel.home = Some(GeoPoint {
                lat: f64::from(h.latitude) * 1e-7,
                lon: f64::from(h.longitude) * 1e-7,
                alt: Some(f64::from(h.altitude) * 1e-3),
            });
        }
        MavMessage::EXTENDED_SYS_STATE(s) => {
            use mavlink::dialects::ardupilotmega::MavLandedState::*;
            tel.landed_heard = tel.heard;
            tel.on_ground = match s.landed_state {
                MAV_LANDED_STATE_ON_GROUND => Some(true),
                MAV_LANDED_STATE_UNDEFINED => None,
                _ => Some(false),
            };
        }
        MavMessage::STATUSTEXT(t) => {
            let text = crate::one_line(t.text.to_str().unwrap_or("").trim_end_matches('\0'));
            tracing::info!(severity = ?t.severity, "autopilot: {text}");
            if tel.status_texts.len() == STATUS_TEXTS_KEPT {
                tel.status_texts.pop_front();
            }
            tel.status_texts.push_back((Instant::now(), t.severity, text));
        }
        MavMessage::MISSION_CURRENT(m) => {
            let now = (m.total, m.mission_id);
            // PX4 and ArduPilot say 65535 / 0 items before a mission is known.
            if let Some(before) = tel.mission_seen.replace(now)
                && before != now
            {
                tel.mission_changes += 1;
                tracing::warn!(
                    "the autopilot's mission changed ({} items, was {}): an upload; it is read before the next mission, never during one",
                    now.0,
                    before.0
                );
            }
        }
        MavMessage::BATTERY_STATUS(b) if b.id == 0 => {
            tel.battery_status_heard = true;
            tel.battery_pct = percent(b.battery_remaining);
        }
        MavMessage::SYS_STATUS(s) if !tel.battery_status_heard => tel.battery_pct = percent(s.battery_remaining),
        MavMessage::POSITION_TARGET_GLOBAL_INT(p) => {
            tel.target_echo = Some(Echo {
                at: Instant::now(),
                lat_int: p.lat_int,
                lon_int: p.lon_int,
                alt: p.alt,
                frame: p.coordinate_frame,
            });
        }
        _ => {}
    }
}

/// Makes a silent link news: once no heartbeat has come for `timeout`, wakes everyone waiting on
/// the telemetry (they then see the silence in `last_heartbeat`), and again after each heartbeat
/// that is followed by silence. Without it a wait would learn of a lost link only from the next
/// message, which may never come.
pub(super) async fn watch_heartbeats(tx: Arc<watch::Sender<Telemetry>>, timeout: Duration) {
    let mut news = tx.subscribe();
    loop {
        let last = news.borrow_and_update().last_heartbeat;
        // Just past the time-out, so that the silence counts as longer than it.
        let due = last.unwrap_or_else(Instant::now) + timeout + Duration::from_millis(1);
        let silent = tokio::select! {
            _ = tokio::time::sleep_until(due) => true,
            heard = news.wait_for(|t| t.last_heartbeat != last) => match heard {
                Ok(_) => false,
                Err(_) => return,
            },
        };
        if silent {
            tx.send_modify(|_| {});
            // Nothing more to say until a heartbeat comes.
            if news.wait_for(|t| t.last_heartbeat != last).await.is_err() {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use mavlink::MavHeader;
    use mavlink::dialects::ardupilotmega::{GLOBAL_POSITION_INT_DATA, STATUSTEXT_DATA};

    use super::*;
    use crate::vehicle::mavlink::flavour::px4;

    fn from(system: u8, component: u8) -> MavHeader {
        MavHeader { system_id: system.into(), component_id: component, sequence: 0 }
    }

    fn quad(custom_mode: u32, armed: bool) -> MavMessage {
        let base_mode = if armed { MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED } else { MavModeFlag::empty() };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn at_height(rel_alt_m: f64) -> MavMessage {
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            lat: 473_977_420,
            lon: 85_455_940,
            relative_alt: (rel_alt_m * 1000.0) as i32,
            ..Default::default()
        })
    }

    /// A telemetry state that has adopted PX4 as system 1, component 1.
    fn adopted() -> Telemetry {
        let mut tel = Telemetry::default();
        track_telemetry(&mut tel, &from(1, 1), &quad(px4::TAKEOFF, true), 0);
        tel.adopt(Autopilot { system: 1, component: 1, flavour: Flavour::Px4 });
        tel
    }

    #[test]
    fn only_a_multicopters_autopilot_is_a_candidate() {
        let mut tel = Telemetry::default();
        track_telemetry(&mut tel, &from(1, 1), &quad(0, false), 0);
        track_telemetry(&mut tel, &from(1, 100), &quad(0, false), 0);
        let plane = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_FIXED_WING,
            ..match quad(0, false) {
                MavMessage::HEARTBEAT(hb) => hb,
                _ => unreachable!(),
            }
        });
        track_telemetry(&mut tel, &from(2, 1), &plane, 0);
        assert_eq!(tel.autopilots, [Autopilot { system: 1, component: 1, flavour: Flavour::Px4 }]);
        assert_eq!(tel.not_autopilots.len(), 2, "the camera component and the plane: {:?}", tel.not_autopilots);
        assert!(tel.last_heartbeat.is_none(), "nothing is trusted before an autopilot is adopted");
    }

    #[test]
    fn the_battery_is_battery_status_where_sent_else_sys_status_and_minus_one_is_unknown() {
        use mavlink::dialects::ardupilotmega::{BATTERY_STATUS_DATA, SYS_STATUS_DATA};
        let mut tel = adopted();
        let sys = |pct: i8| MavMessage::SYS_STATUS(SYS_STATUS_DATA { battery_remaining: pct, ..Default::default() });
        let bat = |id: u8, pct: i8| {
            MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA { id, battery_remaining: pct, ..Default::default() })
        };
        assert_eq!(tel.battery_pct, None);
        track_telemetry(&mut tel, &from(1, 1), &sys(-1), 0);
        assert_eq!(tel.battery_pct, None, "-1: unknown");
        track_telemetry(&mut tel, &from(1, 1), &sys(80), 0);
        assert_eq!(tel.battery_pct, Some(80.0));
        track_telemetry(&mut tel, &from(1, 1), &bat(1, 20), 0);
        assert_eq!(tel.battery_pct, Some(80.0), "a second battery is not the flight battery");
        track_telemetry(&mut tel, &from(1, 1), &bat(0, 75), 0);
        track_telemetry(&mut tel, &from(1, 1), &sys(81), 0);
        assert_eq!(tel.battery_pct, Some(75.0), "BATTERY_STATUS wins once heard");
        track_telemetry(&mut tel, &from(2, 1), &bat(0, 10), 0);
        assert_eq!(tel.battery_pct, Some(75.0), "another system's battery is not ours");
    }

    #[test]
    fn only_the_adopted_autopilot_is_trusted() {
        let mut tel = adopted();
        assert!(tel.armed && tel.custom_mode == px4::TAKEOFF, "adopted from its last heartbeat");
        track_telemetry(&mut tel, &from(2, 1), &at_height(50.0), 0);
        track_telemetry(&mut tel, &from(1, 154), &at_height(50.0), 0);
        assert!(tel.fix.is_none(), "another system's or a gimbal's position is not the vehicle's");
        track_telemetry(&mut tel, &from(1, 1), &at_height(5.0), 0);
        assert_eq!(tel.fix.map(|f| f.rel_alt), Some(5.0));
        let text = STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_CRITICAL,
            text: "Arm:\nbad".into(),
            ..Default::default()
        };
        track_telemetry(&mut tel, &from(1, 1), &MavMessage::STATUSTEXT(text), 0);
        assert_eq!(tel.status_texts.back().map(|t| t.2.as_str()), Some("Arm:\\nbad"), "one line");
    }

    #[test]
    fn a_position_from_before_a_mode_change_is_not_one_in_the_new_mode() {
        let mut tel = adopted();
        track_telemetry(&mut tel, &from(1, 1), &at_height(12.0), 0);
        assert_eq!(tel.fix_in_this_mode().map(|f| f.rel_alt), Some(12.0), "heard in TAKEOFF");
        // The position at the end of the climb was lost; PX4's switch to LOITER arrives.
        track_telemetry(&mut tel, &from(1, 1), &quad(px4::LOITER, true), 0);
        assert_eq!(tel.fix.map(|f| f.rel_alt), Some(12.0), "still the last position");
        assert_eq!(tel.fix_in_this_mode(), None, "but not one in LOITER");
        track_telemetry(&mut tel, &from(1, 1), &quad(px4::LOITER, true), 0);
        assert_eq!(tel.fix_in_this_mode(), None, "a heartbeat in the same mode is no position");
        track_telemetry(&mut tel, &from(1, 1), &at_height(20.0), 0);
        assert_eq!(tel.fix_in_this_mode().map(|f| f.rel_alt), Some(20.0));
    }

    #[tokio::test(start_paused = true)]
    async fn silence_is_news_once_the_time_out_has_passed() {
        let timeout = Duration::from_secs(3);
        let (tx, mut news) = watch::channel(Telemetry { last_heartbeat: Some(Instant::now()), ..Default::default() });
        let tx = Arc::new(tx);
        news.borrow_and_update();
        tokio::spawn(watch_heartbeats(tx.clone(), timeout));
        let start = Instant::now();
        news.changed().await.unwrap();
        let woke = start.elapsed();
        assert!(woke > timeout && woke < timeout + Duration::from_millis(10), "{woke:?}");
        let again = tokio::time::timeout(Duration::from_secs(60), news.changed()).await;
        assert!(again.is_err(), "said once per silence, not over and over");
        // A heartbeat, then silence again: news again a time-out after that heartbeat.
        tx.send_modify(|t| t.last_heartbeat = Some(Instant::now()));
        news.borrow_and_update();
        let heard = Instant::now();
        news.changed().await.unwrap();
        assert!(heard.elapsed() > timeout && heard.elapsed() < timeout + Duration::from_millis(10));
    }
}
