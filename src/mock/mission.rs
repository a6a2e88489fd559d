//! The mock's mission store: the mission protocol's vehicle side, as each autopilot plays it
//! (docs/daemon.md#the-mission-from-the-autopilot).
//!
//! - Download: `MISSION_REQUEST_LIST` → `MISSION_COUNT`; `MISSION_REQUEST_INT` → `MISSION_ITEM_INT`,
//!   the deprecated `MISSION_REQUEST` → `MISSION_ITEM`; a sequence number out of range →
//!   `MISSION_ACK` `INVALID_SEQUENCE`. ArduPilot's item 0 is its home (AMSL), always there; PX4's
//!   items are the mission alone.
//! - Upload: `MISSION_COUNT` from a ground station → `MISSION_REQUEST_INT` for each item in turn,
//!   asked again after 1.5 s of silence (five times), then `MISSION_ACK` `ACCEPTED`, and the
//!   mission is replaced. ArduPilot keeps its home as item 0 whatever the upload's item 0 says.
//! - A `.waypoints` file (`--mission FILE`) stands for a mission uploaded before the agent came,
//!   and is read again when it changes: an operator uploading between flights.
//!
//! Pure: messages in, messages out, the time given; the shell sends them (through the drop fault).

// MISSION_REQUEST and MISSION_ITEM are deprecated; they are used on purpose, for the autopilots
// that still speak them.
#![allow(deprecated)]

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use mavlink::dialects::ardupilotmega::{
    MISSION_ACK_DATA, MISSION_COUNT_DATA, MISSION_CURRENT_DATA, MISSION_ITEM_DATA, MISSION_ITEM_INT_DATA,
    MISSION_REQUEST_INT_DATA, MavCmd, MavFrame, MavMessage, MavMissionResult, MavMissionType,
};
use num_traits::FromPrimitive;
use tokio::time::Instant;

use crate::plan::GeoPoint;
use crate::vehicle::mavlink::Flavour;

/// One stored item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Item {
    pub frame: MavFrame,
    pub command: MavCmd,
    pub params: [f32; 4],
    /// Degrees ×1e7, as `MISSION_ITEM_INT` carries them.
    pub x: i32,
    pub y: i32,
    pub z: f32,
}

/// An upload under way: from whom, how many, what has come.
#[derive(Debug)]
struct Upload {
    from: (u8, u8),
    count: u16,
    items: Vec<Item>,
    asked_at: Instant,
    asks: u32,
}

/// How long the vehicle waits for an uploaded item before asking again, and how often it asks.
const UPLOAD_TIMEOUT: Duration = Duration::from_millis(1500);
const UPLOAD_ASKS: u32 = 5;

/// The vehicle's mission.
#[derive(Debug)]
pub struct Missions {
    flavour: Flavour,
    home: GeoPoint,
    /// The mission's items, without ArduPilot's home.
    items: Vec<Item>,
    upload: Option<Upload>,
    /// The file standing for an earlier upload, and when it was last read.
    file: Option<(PathBuf, Option<SystemTime>)>,
    /// How many missions were stored (uploads and file reads), for the track.
    pub stored: u32,
    /// Whether `MISSION_REQUEST_INT` is answered (false: an old autopilot that knows only
    /// `MISSION_REQUEST`).
    pub answers_int: bool,
    /// Answer each item request only when the next request comes: every answer one step late,
    /// after the resend it provoked, so the requester sees stale and out-of-order items.
    pub late: bool,
    held: Option<MavMessage>,
}

impl Missions {
    /// No mission yet (ArduPilot: its home alone).
    pub fn new(flavour: Flavour, home: GeoPoint) -> Self {
        Missions {
            flavour,
            home,
            items: Vec::new(),
            upload: None,
            file: None,
            stored: 0,
            answers_int: true,
            late: false,
            held: None,
        }
    }

    /// The mission read from `path` (a `QGC WPL 110` file), and read again whenever it changes.
    pub fn from_file(flavour: Flavour, home: GeoPoint, path: &Path) -> Result<Self, String> {
        let mut missions = Missions::new(flavour, home);
        missions.file = Some((path.to_path_buf(), None));
        missions.reload().map(|_| missions)
    }

    /// Reads the file again if it changed; says whether the mission did.
    fn reload(&mut self) -> Result<bool, String> {
        let Some((path, seen)) = &mut self.file else { return Ok(false) };
        let modified =
            std::fs::metadata(&*path).and_then(|m| m.modified()).map_err(|e| format!("{}: {e}", path.display()))?;
        if *seen == Some(modified) {
            return Ok(false);
        }
        *seen = Some(modified);
        let text = std::fs::read_to_string(&*path).map_err(|e| format!("{}: {e}", path.display()))?;
        self.items = parse_waypoints(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        self.stored += 1;
        Ok(true)
    }

    /// Reads the file again if it changed (said if it cannot be read); says whether it did.
    pub fn refresh(&mut self) -> bool {
        self.reload().unwrap_or_else(|e| {
            tracing::warn!("{e}; the mission stays as it was");
            false
        })
    }

    /// The items as the protocol numbers them (ArduPilot's home first).
    fn numbered(&self) -> Vec<Item> {
        let mut all = Vec::with_capacity(self.items.len() + 1);
        if self.flavour == Flavour::ArduPilot {
            all.push(Item {
                frame: MavFrame::MAV_FRAME_GLOBAL,
                command: MavCmd::MAV_CMD_NAV_WAYPOINT,
                params: [0.0; 4],
                x: (self.home.lat * 1e7).round() as i32,
                y: (self.home.lon * 1e7).round() as i32,
                z: self.home.alt.unwrap_or(0.0) as f32,
            });
        }
        all.extend_from_slice(&self.items);
        all
    }

    /// The answers to a mission-protocol message from `from` (system, component), one step late
    /// for item requests with [`Missions::late`].
    pub fn answer(&mut self, now: Instant, from: (u8, u8), message: &MavMessage) -> Vec<MavMessage> {
        let answers = self.answer_now(now, from, message);
        let item_request = matches!(message, MavMessage::MISSION_REQUEST_INT(_) | MavMessage::MISSION_REQUEST(_));
        if !self.late || !item_request {
            return answers;
        }
        let late = self.held.take();
        self.held = answers.into_iter().next();
        late.into_iter().collect()
    }

    fn answer_now(&mut self, now: Instant, from: (u8, u8), message: &MavMessage) -> Vec<MavMessage> {
        let mission = MavMissionType::MAV_MISSION_TYPE_MISSION;
        let (target_system, target_component) = from;
        let ack = |result| {
            MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                target_system,
                target_component,
                mavtype: result,
                mission_type: mission,
                opaque_id: 0,
            })
        };
        match message {
            MavMessage::MISSION_REQUEST_LIST(r) if r.mission_type == mission => {
                self.refresh();
                let count = self.numbered().len() as u16;
                vec![MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                    count,
                    target_system,
                    target_component,
                    mission_type: mission,
                    opaque_id: 0,
                })]
            }
            MavMessage::MISSION_REQUEST_INT(_) if !self.answers_int => Vec::new(),
            MavMessage::MISSION_REQUEST_INT(r) if r.mission_type == mission => self.item(r.seq, from, true),
            MavMessage::MISSION_REQUEST(r) if r.mission_type == mission => self.item(r.seq, from, false),
            MavMessage::MISSION_COUNT(c) if c.mission_type == mission => {
                if c.count == 0 {
                    self.items.clear();
                    self.stored += 1;
                    return vec![ack(MavMissionResult::MAV_MISSION_ACCEPTED)];
                }
                self.upload = Some(Upload { from, count: c.count, items: Vec::new(), asked_at: now, asks: 1 });
                vec![self.ask(0)]
            }
            MavMessage::MISSION_ITEM_INT(i) if i.mission_type == mission => {
                let Some(upload) = self.upload.as_mut().filter(|u| u.from == from) else { return Vec::new() };
                if usize::from(i.seq) != upload.items.len() {
                    // A resend of an item already stored, or one ahead of its turn: ask for ours.
                    return vec![ask(from, upload.items.len() as u16)];
                }
                upload.items.push(Item {
                    frame: i.frame,
                    command: i.command,
                    params: [i.param1, i.param2, i.param3, i.param4],
                    x: i.x,
                    y: i.y,
                    z: i.z,
                });
                let next = upload.items.len() as u16;
                if next < upload.count {
                    upload.asked_at = now;
                    upload.asks = 1;
                    return vec![self.ask(next)];
                }
                let upload = self.upload.take().expect("an upload");
                let mut items = upload.items;
                if self.flavour == Flavour::ArduPilot {
                    // Item 0 of an upload is the ground station's idea of home; ArduPilot keeps its own.
                    items.remove(0);
                }
                self.items = items;
                self.stored += 1;
                vec![ack(MavMissionResult::MAV_MISSION_ACCEPTED)]
            }
            _ => Vec::new(),
        }
    }

    /// What is due at `now`: an unanswered upload request asked again, or the upload given up.
    pub fn tick(&mut self, now: Instant) -> Vec<MavMessage> {
        let Some(upload) = &mut self.upload else { return Vec::new() };
        if now.duration_since(upload.asked_at) < UPLOAD_TIMEOUT {
            return Vec::new();
        }
        if upload.asks >= UPLOAD_ASKS {
            let (target_system, target_component) = upload.from;
            self.upload = None;
            return vec![MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                target_system,
                target_component,
                mavtype: MavMissionResult::MAV_MISSION_OPERATION_CANCELLED,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                opaque_id: 0,
            })];
        }
        upload.asked_at = now;
        upload.asks += 1;
        let next = upload.items.len() as u16;
        vec![self.ask(next)]
    }

    fn ask(&self, seq: u16) -> MavMessage {
        ask(self.upload.as_ref().map_or((0, 0), |u| u.from), seq)
    }

    /// Item `seq` for `(system, component)`, as `MISSION_ITEM_INT` (`int`) or the float
    /// `MISSION_ITEM`; `INVALID_SEQUENCE` past the end.
    fn item(&self, seq: u16, (target_system, target_component): (u8, u8), int: bool) -> Vec<MavMessage> {
        let mission_type = MavMissionType::MAV_MISSION_TYPE_MISSION;
        let Some(item) = self.numbered().get(usize::from(seq)).copied() else {
            return vec![MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                target_system,
                target_component,
                mavtype: MavMissionResult::MAV_MISSION_INVALID_SEQUENCE,
                mission_type,
                opaque_id: 0,
            })];
        };
        let int_item = MISSION_ITEM_INT_DATA {
            param1: item.params[0],
            param2: item.params[1],
            param3: item.params[2],
            param4: item.params[3],
            x: item.x,
            y: item.y,
            z: item.z,
            seq,
            command: item.command,
            target_system,
            target_component,
            frame: item.frame,
            current: u8::from(seq == 0),
            autocontinue: 1,
            mission_type,
        };
        if int {
            return vec![MavMessage::MISSION_ITEM_INT(int_item)];
        }
        let i = int_item;
        vec![MavMessage::MISSION_ITEM(MISSION_ITEM_DATA {
            param1: i.param1,
            param2: i.param2,
            param3: i.param3,
            param4: i.param4,
            x: (f64::from(i.x) * 1e-7) as f32,
            y: (f64::from(i.y) * 1e-7) as f32,
            z: i.z,
            seq,
            command: i.command,
            target_system,
            target_component,
            frame: i.frame,
            current: i.current,
            autocontinue: i.autocontinue,
            mission_type,
        })]
    }

    /// MISSION_CURRENT, which both autopilots stream: the item count, and PX4's `mission_id`
    /// (a checksum of the mission; ArduPilot sends 0).
    pub fn current(&self) -> MavMessage {
        let items = self.numbered();
        let mission_id = match self.flavour {
            Flavour::Px4 => {
                let text = format!("{items:?}");
                crate::plan::fnv1a64(text.as_bytes()) as u32
            }
            Flavour::ArduPilot => 0,
        };
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq: 0,
            total: items.len() as u16,
            mission_id,
            ..Default::default()
        })
    }

    /// The mission's items (without ArduPilot's home).
    pub fn items(&self) -> &[Item] {
        &self.items
    }
}

/// The vehicle's request for item `seq` of the upload from `(system, component)`.
fn ask((target_system, target_component): (u8, u8), seq: u16) -> MavMessage {
    MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
        seq,
        target_system,
        target_component,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
    })
}

/// The items of a `QGC WPL 110` file after its home row, as a vehicle stores them.
pub fn parse_waypoints(text: &str) -> Result<Vec<Item>, String> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, header)) if header.trim() == "QGC WPL 110" => {}
        _ => return Err("line 1: expected \"QGC WPL 110\"".into()),
    }
    let mut items = Vec::new();
    for (n, line) in lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        let number = |i: usize| -> Result<f64, String> {
            f.get(i)
                .and_then(|s| s.parse::<f64>().ok())
                .ok_or_else(|| format!("line {}: field {} is not a number", n + 1, i + 1))
        };
        if f.len() != 12 {
            return Err(format!("line {}: expected 12 fields, found {}", n + 1, f.len()));
        }
        if number(0)? == 0.0 {
            continue; // the home row
        }
        let frame = MavFrame::from_u32(number(2)? as u32).ok_or_else(|| format!("line {}: unknown frame", n + 1))?;
        let command = MavCmd::from_u32(number(3)? as u32).ok_or_else(|| format!("line {}: unknown command", n + 1))?;
        let params = [number(4)? as f32, number(5)? as f32, number(6)? as f32, number(7)? as f32];
        let (x, y) = ((number(8)? * 1e7).round() as i32, (number(9)? * 1e7).round() as i32);
        items.push(Item { frame, command, params, x, y, z: number(10)? as f32 });
    }
    Ok(items)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{MISSION_REQUEST_DATA, MISSION_REQUEST_LIST_DATA};

    const WPL: &str = "QGC WPL 110\n\
        0\t1\t0\t16\t0\t0\t0\t0\t52.0\t5.0\t12.5\t1\n\
        1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t30\t1\n\
        2\t0\t3\t16\t0\t0\t0\t0\t52.0005\t5.0\t20\t1\n\
        3\t0\t3\t16\t2.5\t0\t0\t0\t52.0005\t5.001\t20\t1\n";

    const HOME: GeoPoint = GeoPoint { lat: 39.366, lon: 22.928, alt: Some(85.0) };
    const GCS: (u8, u8) = (255, 190);

    fn list() -> MavMessage {
        MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        })
    }

    fn count_of(answers: &[MavMessage]) -> u16 {
        match answers {
            [MavMessage::MISSION_COUNT(c)] => c.count,
            other => panic!("{other:?}"),
        }
    }

    fn store(flavour: Flavour) -> Missions {
        let mut m = Missions::new(flavour, HOME);
        m.items = parse_waypoints(WPL).unwrap();
        m
    }

    #[test]
    fn ardupilot_numbers_its_home_first_and_px4_does_not() {
        let now = Instant::now();
        let mut ardupilot = store(Flavour::ArduPilot);
        assert_eq!(count_of(&ardupilot.answer(now, GCS, &list())), 4);
        let request = |seq| {
            MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                ..Default::default()
            })
        };
        let home = ardupilot.answer(now, GCS, &request(0));
        assert!(
            matches!(&home[..], [MavMessage::MISSION_ITEM_INT(i)] if i.x == 393_660_000 && i.z == 85.0 && i.frame == MavFrame::MAV_FRAME_GLOBAL && i.target_system == 255),
            "{home:?}"
        );
        let mut px4 = store(Flavour::Px4);
        assert_eq!(count_of(&px4.answer(now, GCS, &list())), 3);
        let first = px4.answer(now, GCS, &request(0));
        assert!(
            matches!(&first[..], [MavMessage::MISSION_ITEM_INT(i)] if i.command == MavCmd::MAV_CMD_NAV_TAKEOFF),
            "{first:?}"
        );
        let past = px4.answer(now, GCS, &request(3));
        assert!(
            matches!(&past[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MavMissionResult::MAV_MISSION_INVALID_SEQUENCE)
        );
        // The deprecated float request gets the float item.
        let old = px4.answer(
            now,
            GCS,
            &MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                seq: 2,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                ..Default::default()
            }),
        );
        assert!(
            matches!(&old[..], [MavMessage::MISSION_ITEM(i)] if (i.y - 5.001).abs() < 1e-5 && i.param1 == 2.5),
            "{old:?}"
        );
    }

    /// A ground station's upload, one lost item asked for again, and the mission replaced.
    #[test]
    fn an_upload_is_asked_for_item_by_item_and_replaces_the_mission() {
        let start = Instant::now();
        let mut m = store(Flavour::ArduPilot);
        let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 3,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        });
        let asked = |out: &[MavMessage]| match out {
            [MavMessage::MISSION_REQUEST_INT(r)] => r.seq,
            other => panic!("{other:?}"),
        };
        assert_eq!(asked(&m.answer(start, GCS, &count)), 0);
        let item = |seq: u16, lat: f64| {
            MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                seq,
                x: (lat * 1e7) as i32,
                y: 50_000_000,
                z: 20.0,
                command: MavCmd::MAV_CMD_NAV_WAYPOINT,
                frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                ..Default::default()
            })
        };
        assert_eq!(asked(&m.answer(start, GCS, &item(0, 1.0))), 1);
        // Item 1 is lost: silence, then the vehicle asks again.
        assert!(m.tick(start + Duration::from_millis(1000)).is_empty());
        assert_eq!(asked(&m.tick(start + Duration::from_millis(1600))), 1);
        // A stale resend of item 0 gets item 1 asked for once more.
        assert_eq!(asked(&m.answer(start, GCS, &item(0, 1.0))), 1);
        assert_eq!(asked(&m.answer(start, GCS, &item(1, 52.1))), 2);
        let done = m.answer(start, GCS, &item(2, 52.2));
        assert!(
            matches!(&done[..], [MavMessage::MISSION_ACK(a)] if a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED)
        );
        // ArduPilot dropped the upload's item 0 (its home stays its own).
        assert_eq!(m.items().iter().map(|i| i.x).collect::<Vec<_>>(), [521_000_000, 522_000_000]);
        assert_eq!(count_of(&m.answer(start, GCS, &list())), 3);
    }

    #[test]
    fn an_upload_nobody_finishes_is_given_up() {
        let start = Instant::now();
        let mut m = store(Flavour::Px4);
        let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        });
        m.answer(start, GCS, &count);
        let mut asks = 1;
        let mut at = start;
        let ended = loop {
            at += Duration::from_secs(2);
            match &m.tick(at)[..] {
                [MavMessage::MISSION_REQUEST_INT(_)] => asks += 1,
                [MavMessage::MISSION_ACK(a)] => break a.mavtype,
                other => panic!("{other:?}"),
            }
            assert!(asks < 10);
        };
        assert_eq!((asks, ended), (UPLOAD_ASKS, MavMissionResult::MAV_MISSION_OPERATION_CANCELLED));
        assert_eq!(m.items().len(), 3, "the mission stays as it was");
    }

    #[test]
    fn the_file_is_read_again_when_it_changes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.waypoints");
        std::fs::write(&path, WPL).unwrap();
        let mut m = Missions::from_file(Flavour::Px4, HOME, &path).unwrap();
        let now = Instant::now();
        assert_eq!(count_of(&m.answer(now, GCS, &list())), 3);
        let shorter: String = WPL.lines().take(4).map(|l| format!("{l}\n")).collect();
        std::fs::write(&path, shorter).unwrap();
        let later = SystemTime::now() + Duration::from_secs(5);
        std::fs::File::options().write(true).open(&path).unwrap().set_modified(later).unwrap();
        assert_eq!(count_of(&m.answer(now, GCS, &list())), 2);
        assert_eq!(m.stored, 2);
        assert!(Missions::from_file(Flavour::Px4, HOME, &dir.path().join("none")).is_err());
    }
}
