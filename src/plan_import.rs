//! Importing missions planned in QGroundControl (`.plan`, JSON) or Mission Planner (`.waypoints`, the
//! `QGC WPL 110` text format) as a [`PlanFile`], so an operator can plan a survey in the ground station
//! they already use instead of writing plan JSON by hand.
//!
//! Only waypoints become points of interest; [`import_text`] lists what is skipped and what is refused.
//! Every [`ImportError`] names the file, where in it (`line 5`, `mission.items[3].params[4]`) and the
//! problem on one line, like the plan loader's errors.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use crate::check::Validate;
pub use crate::plan::PlannerFormat as Format;
use crate::plan::{GeoPoint, PlanFile, PlanPoint, Timing};

/// A mission file that cannot be imported, and why.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file is missing, unreadable or not UTF-8; kept apart so callers can tell a wrong path from
    /// a wrong file.
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The file is fine but asks for something a list of waypoints cannot express (a survey, a loiter,
    /// altitudes above terrain): the operator has to change the mission, not fix a typo.
    #[error("{file}: {at}: {problem}")]
    Unsupported { file: PathBuf, at: String, problem: String },
    /// The file is malformed, or a value in it is missing or out of range.
    #[error("{file}: {at}: {problem}")]
    Invalid { file: PathBuf, at: String, problem: String },
}

/// An imported plan, and what of the file it leaves out that the operator may have meant.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    pub plan: PlanFile,
    /// One line each: speed changes, hold times, and the other items skipped, with where they are.
    pub notes: Vec<String>,
}

/// Reads `path`, detects its format and imports it; see [`import_text`].
pub fn import(path: &Path, name: Option<&str>) -> Result<Imported, ImportError> {
    let text = crate::files::read_text(path, crate::files::limit::IMPORT)
        .map_err(|source| ImportError::Io { file: path.into(), source })?;
    import_noted(path, &text, name)
}

/// Tells the two formats apart by content first, because Mission Planner also saves `.txt` files and
/// people rename things, then by extension, so a truncated file still gets its own format's error.
/// Any `QGC WPL` header counts, so an unsupported version is reported as such.
pub fn detect(path: &Path, text: &str) -> Option<Format> {
    if let Some(format) = Format::of_text(text) {
        return Some(format);
    }
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "plan" => Some(Format::QgcPlan),
        "waypoints" => Some(Format::Waypoints),
        _ => None,
    }
}

/// Imports a mission from `text`; `path` names the file in errors and, without `name`, gives the plan
/// its name (the file stem). The result has passed [`PlanFile::validate`].
///
/// What becomes of each MAVLink command:
/// - 16 `NAV_WAYPOINT`: a point of interest, with id `wp1`, `wp2`, … in mission order.
/// - 22 `NAV_TAKEOFF`: the first one's altitude is the plan altitude when the waypoints do not settle
///   it (no altitude is shared by more waypoints than any other).
/// - Skipped, because the agent takes off, paces and returns by itself: 20 `NAV_RETURN_TO_LAUNCH`,
///   21 `NAV_LAND`, and every command outside the NAV range, i.e. all `DO_` commands (178
///   `DO_CHANGE_SPEED`, 177 `DO_JUMP`, 183 `DO_SET_SERVO`, 189 `DO_LAND_START`, 201 `DO_SET_ROI`, 206
///   `DO_SET_CAM_TRIGG_DIST`, …), `CONDITION_` commands (112 `CONDITION_DELAY`, 115 `CONDITION_YAW`, …)
///   and camera commands (2000 `IMAGE_START_CAPTURE`, …). Their parameters are not checked.
/// - Refused, because they move the vehicle in ways a waypoint list cannot express: every other NAV
///   command (0–95, e.g. 17/18/19 loiters, 82 spline waypoint, 84/85 VTOL, 93 delay; 213
///   `NAV_SET_YAW_SPEED`; 5000–5004 and 5100 fence and rally items; 31000–31009 user waypoints;
///   ArduPilot's 42702/42703), and QGroundControl's `ComplexItem`s (surveys, corridor and structure
///   scans, landing patterns).
///
/// Altitudes: frames 3 and 6 are already above home; frames 0 and 5 (AMSL) are converted with the
/// home altitude; frames 10 and 11 (above terrain) and non-global frames are refused. The plan
/// altitude is the altitude most waypoints share; a waypoint more than 1 cm off it keeps its own.
///
/// Home comes from `mission.plannedHomePosition` or the `.waypoints` row with index 0 (which must be
/// the first row); without one, or at latitude 0, longitude 0 (what planners write when they know no
/// home), `home` stays `None` and the agent takes the vehicle's.
pub fn import_text(path: &Path, text: &str, name: Option<&str>) -> Result<PlanFile, ImportError> {
    import_noted(path, text, name).map(|i| i.plan)
}

/// [`import_text`], with the notes on what the plan leaves out.
pub fn import_noted(path: &Path, text: &str, name: Option<&str>) -> Result<Imported, ImportError> {
    let format = detect(path, text).ok_or_else(|| {
        Fault::invalid(
            "line 1",
            "not a QGroundControl plan (JSON with \"fileType\": \"Plan\") nor a \"QGC WPL 110\" waypoints file",
        )
        .into_error(path)
    })?;
    let mission = match format {
        Format::QgcPlan => parse_qgc_plan(text),
        Format::Waypoints => parse_waypoints(text),
    }
    .map_err(|f| f.into_error(path))?;
    let name = match name {
        Some(n) => n.to_string(),
        None => path.file_stem().map_or_else(|| "imported".to_string(), |s| s.to_string_lossy().into_owned()),
    };
    finish(mission, name, path)
}

/// The plan of a mission read from `source`, checked, with its notes.
fn finish(mission: Mission, name: String, source: &Path) -> Result<Imported, ImportError> {
    let notes = mission.notes();
    let (plan, sources) = assemble(mission, name).map_err(|f| f.into_error(source))?;
    plan.validate().map_err(|e| Fault::invalid(sources.locate(&e.path()), e.problem()).into_error(source))?;
    Ok(Imported { plan, notes })
}

/// A problem found before the file name is attached.
#[derive(Debug)]
struct Fault {
    unsupported: bool,
    at: String,
    problem: String,
}

impl Fault {
    fn invalid(at: impl Into<String>, problem: impl Into<String>) -> Self {
        Fault { unsupported: false, at: at.into(), problem: problem.into() }
    }

    fn unsupported(at: impl Into<String>, problem: impl Into<String>) -> Self {
        Fault { unsupported: true, at: at.into(), problem: problem.into() }
    }

    fn into_error(self, file: &Path) -> ImportError {
        // Messages quote bits of the input; a stray newline would break the one-line promise.
        let (file, at, problem) = (file.to_path_buf(), crate::one_line(&self.at), crate::one_line(&self.problem));
        if self.unsupported {
            ImportError::Unsupported { file, at, problem }
        } else {
            ImportError::Invalid { file, at, problem }
        }
    }
}

/// Where in the input something came from, for error messages.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Loc {
    /// `mission.items[i]` of a `.plan`.
    Item(usize),
    /// `mission.plannedHomePosition` of a `.plan`.
    PlannedHome,
    /// A 1-based line of a `.waypoints` file.
    Line(usize),
    /// An item of the mission downloaded from the autopilot, by its sequence number.
    Seq(u16),
}

/// The part of an item a problem is in; `.waypoints` rows are reported by line only.
#[derive(Debug, Clone, Copy)]
enum Part {
    Whole,
    Type,
    Command,
    Frame,
    Params,
    Lat,
    Lon,
    Alt,
}

impl Loc {
    fn at(self, part: Part) -> String {
        match self {
            Loc::Line(n) => format!("line {n}"),
            Loc::Seq(n) => format!("item {n}"),
            Loc::PlannedHome => match part {
                Part::Lat => "mission.plannedHomePosition[0]".into(),
                Part::Lon => "mission.plannedHomePosition[1]".into(),
                Part::Alt => "mission.plannedHomePosition[2]".into(),
                _ => "mission.plannedHomePosition".into(),
            },
            Loc::Item(i) => match part {
                Part::Whole => format!("mission.items[{i}]"),
                Part::Type => format!("mission.items[{i}].type"),
                Part::Command => format!("mission.items[{i}].command"),
                Part::Frame => format!("mission.items[{i}].frame"),
                Part::Params => format!("mission.items[{i}].params"),
                Part::Lat => format!("mission.items[{i}].params[4]"),
                Part::Lon => format!("mission.items[{i}].params[5]"),
                Part::Alt => format!("mission.items[{i}].params[6]"),
            },
        }
    }
}

/// A planner's home point and where it was read.
#[derive(Debug)]
struct Home {
    point: GeoPoint,
    loc: Loc,
}

/// An altitude above home, metres, and where it was read.
#[derive(Debug, Clone, Copy)]
struct Alt {
    alt: f64,
    loc: Loc,
}

/// A waypoint with its altitude above home, metres.
#[derive(Debug)]
struct Wp {
    lat: f64,
    lon: f64,
    alt: f64,
    loc: Loc,
}

/// What both formats reduce to before the plan is assembled.
#[derive(Debug)]
struct Mission {
    home: Option<Home>,
    takeoff: Option<Alt>,
    waypoints: Vec<Wp>,
    /// Where "no waypoints" is reported.
    items_at: &'static str,
    /// Items skipped: command and where.
    skipped: Vec<(u32, Loc)>,
    /// Waypoints with a hold time (param 1), s: which waypoint (1-based) and how long.
    holds: Vec<(usize, f64)>,
}

const NAV_WAYPOINT: u32 = 16;
const NAV_RETURN_TO_LAUNCH: u32 = 20;
const NAV_LAND: u32 = 21;
const NAV_TAKEOFF: u32 = 22;
const DO_CHANGE_SPEED: u32 = 178;

/// The name of a command the import skips, for its note.
fn skipped_name(c: u32) -> String {
    let name = match c {
        NAV_RETURN_TO_LAUNCH => "NAV_RETURN_TO_LAUNCH",
        NAV_LAND => "NAV_LAND",
        112 => "CONDITION_DELAY",
        113 => "CONDITION_CHANGE_ALT",
        114 => "CONDITION_DISTANCE",
        115 => "CONDITION_YAW",
        176 => "DO_SET_MODE",
        177 => "DO_JUMP",
        179 => "DO_SET_HOME",
        183 => "DO_SET_SERVO",
        184 => "DO_REPEAT_SERVO",
        189 => "DO_LAND_START",
        195 => "DO_SET_ROI_LOCATION",
        197 => "DO_SET_ROI_NONE",
        201 => "DO_SET_ROI",
        202 => "DO_DIGICAM_CONFIGURE",
        203 => "DO_DIGICAM_CONTROL",
        205 => "DO_MOUNT_CONTROL",
        206 => "DO_SET_CAM_TRIGG_DIST",
        214 => "DO_SET_CAM_TRIGG_INTERVAL",
        530 => "SET_CAMERA_MODE",
        1000 => "DO_GIMBAL_MANAGER_PITCHYAW",
        2000 => "IMAGE_START_CAPTURE",
        2001 => "IMAGE_STOP_CAPTURE",
        2500 => "VIDEO_START_CAPTURE",
        2501 => "VIDEO_STOP_CAPTURE",
        _ => return format!("command {c}"),
    };
    name.to_string()
}

/// What an item contributes to the plan.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Role {
    Waypoint,
    Takeoff,
    Skip,
}

fn role(command: u32) -> Result<Role, String> {
    match command {
        NAV_WAYPOINT => Ok(Role::Waypoint),
        NAV_TAKEOFF => Ok(Role::Takeoff),
        NAV_RETURN_TO_LAUNCH | NAV_LAND => Ok(Role::Skip),
        c if is_nav(c) => {
            Err(format!("command {c} ({}) cannot be imported: replace it with a waypoint (16)", nav_name(c)))
        }
        _ => Ok(Role::Skip),
    }
}

/// Commands that move the vehicle: those numbered up to `NAV_LAST` (95), plus the NAV commands
/// numbered elsewhere in common.xml and ardupilotmega.xml.
fn is_nav(c: u32) -> bool {
    c <= 95 || matches!(c, 213 | 5000..=5004 | 5100 | 31000..=31009 | 42702 | 42703)
}

fn nav_name(c: u32) -> &'static str {
    match c {
        17 => "NAV_LOITER_UNLIM",
        18 => "NAV_LOITER_TURNS",
        19 => "NAV_LOITER_TIME",
        23 => "NAV_LAND_LOCAL",
        24 => "NAV_TAKEOFF_LOCAL",
        25 => "NAV_FOLLOW",
        30 => "NAV_CONTINUE_AND_CHANGE_ALT",
        31 => "NAV_LOITER_TO_ALT",
        32 => "DO_FOLLOW",
        33 => "DO_FOLLOW_REPOSITION",
        34 => "DO_ORBIT",
        35 => "DO_FIGURE_EIGHT",
        36 => "NAV_ARC_WAYPOINT",
        80 => "NAV_ROI",
        81 => "NAV_PATHPLANNING",
        82 => "NAV_SPLINE_WAYPOINT",
        83 => "NAV_ALTITUDE_WAIT",
        84 => "NAV_VTOL_TAKEOFF",
        85 => "NAV_VTOL_LAND",
        92 => "NAV_GUIDED_ENABLE",
        93 => "NAV_DELAY",
        94 => "NAV_PAYLOAD_PLACE",
        213 => "NAV_SET_YAW_SPEED",
        5000..=5004 => "a geofence item",
        5100 => "NAV_RALLY_POINT",
        31000..=31004 => "WAYPOINT_USER",
        31005..=31009 => "SPATIAL_USER",
        42702 => "NAV_SCRIPT_TIME",
        42703 => "NAV_ATTITUDE_TIME",
        _ => "an unknown NAV command",
    }
}

fn frame_name(frame: u32) -> &'static str {
    match frame {
        0 => "GLOBAL",
        1 => "LOCAL_NED",
        2 => "MISSION",
        3 => "GLOBAL_RELATIVE_ALT",
        4 => "LOCAL_ENU",
        5 => "GLOBAL_INT",
        6 => "GLOBAL_RELATIVE_ALT_INT",
        7 => "LOCAL_OFFSET_NED",
        8 => "BODY_NED",
        9 => "BODY_OFFSET_NED",
        10 => "GLOBAL_TERRAIN_ALT",
        11 => "GLOBAL_TERRAIN_ALT_INT",
        12 => "BODY_FRD",
        20 => "LOCAL_FRD",
        21 => "LOCAL_FLU",
        _ => "unknown",
    }
}

/// Metres, rounded to the millimetre so float noise from the AMSL subtraction stays out of the plan.
fn round_mm(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// An item's altitude in `frame` as metres above home.
fn height_above_home(loc: Loc, frame: u32, alt: f64, home_amsl: Option<f64>) -> Result<f64, Fault> {
    match frame {
        3 | 6 => Ok(alt),
        0 | 5 => home_amsl.map(|h| round_mm(alt - h)).ok_or_else(|| {
            Fault::invalid(
                loc.at(Part::Frame),
                format!(
                    "frame {frame} ({}) gives altitudes AMSL, but the file has no home altitude",
                    frame_name(frame)
                ),
            )
        }),
        10 | 11 => Err(Fault::unsupported(
            loc.at(Part::Frame),
            format!(
                "frame {frame} ({}) cannot be imported: altitudes above terrain need terrain data; use frame 3",
                frame_name(frame)
            ),
        )),
        _ => Err(Fault::unsupported(
            loc.at(Part::Frame),
            format!("frame {frame} ({}) cannot be imported: only global frames (0, 3, 5, 6) can", frame_name(frame)),
        )),
    }
}

impl Mission {
    fn new(home: Option<Home>, items_at: &'static str) -> Self {
        Mission { home, takeoff: None, waypoints: Vec::new(), items_at, skipped: Vec::new(), holds: Vec::new() }
    }

    /// Notes a waypoint's hold time, if it has one: the agent stays only when it decides to.
    fn hold(&mut self, seconds: f64) {
        if seconds > 0.0 {
            self.holds.push((self.waypoints.len(), seconds));
        }
    }

    /// What the plan leaves out, one line each: speed changes, hold times, and the rest skipped.
    fn notes(&self) -> Vec<String> {
        let at = |locs: Vec<Loc>| {
            let mut places: Vec<String> = locs.iter().take(3).map(|l| l.at(Part::Whole)).collect();
            if locs.len() > 3 {
                places.push(format!("and {} more", locs.len() - 3));
            }
            places.join(", ")
        };
        let mut notes = Vec::new();
        let speeds: Vec<Loc> = self.skipped.iter().filter(|(c, _)| *c == DO_CHANGE_SPEED).map(|&(_, l)| l).collect();
        if !speeds.is_empty() {
            notes.push(format!(
                "speed changes (DO_CHANGE_SPEED) dropped at {}: the agent flies at flight.cruise_speed",
                at(speeds)
            ));
        }
        if !self.holds.is_empty() {
            let mut held: Vec<String> =
                self.holds.iter().take(3).map(|(wp, s)| format!("wp{wp} {}", crate::check::number(*s))).collect();
            if self.holds.len() > 3 {
                held.push(format!("and {} more", self.holds.len() - 3));
            }
            notes.push(format!(
                "hold times dropped (s: {}): the agent stays at a point only when it decides to, for the processing",
                held.join(", ")
            ));
        }
        let mut others: Vec<(u32, Vec<Loc>)> = Vec::new();
        for &(c, l) in self.skipped.iter().filter(|(c, _)| *c != DO_CHANGE_SPEED) {
            match others.iter_mut().find(|(k, _)| *k == c) {
                Some((_, locs)) => locs.push(l),
                None => others.push((c, vec![l])),
            }
        }
        for (c, locs) in others {
            let why = match c {
                NAV_RETURN_TO_LAUNCH | NAV_LAND => "the agent returns and lands by itself",
                _ => "the agent does not run it",
            };
            notes.push(format!("{} ({c}) skipped at {}: {why}", skipped_name(c), at(locs)));
        }
        notes
    }

    /// One mission item after the home: refused, skipped, or read for its altitude, position and
    /// hold time, which `number` gives (`Part::Alt`, `Part::Lat`, `Part::Lon`, `Part::Params` for
    /// param 1) only when they are needed. The one conversion of `.plan`, `.waypoints` and the
    /// autopilot's items.
    fn item(
        &mut self,
        loc: Loc,
        command: u32,
        frame: impl FnOnce() -> Result<u32, Fault>,
        mut number: impl FnMut(Part) -> Result<f64, Fault>,
    ) -> Result<(), Fault> {
        let role = role(command).map_err(|p| Fault::unsupported(loc.at(Part::Whole), p))?;
        if role == Role::Skip {
            self.skipped.push((command, loc));
            return Ok(());
        }
        let frame = frame()?;
        let alt = number(Part::Alt)?;
        let position = match role {
            Role::Waypoint => Some((number(Part::Lat)?, number(Part::Lon)?)),
            _ => None,
        };
        self.add(role, loc, frame, position, alt)?;
        if role == Role::Waypoint {
            self.hold(number(Part::Params)?);
        }
        Ok(())
    }

    /// Records a takeoff or waypoint item once its values have been read.
    fn add(&mut self, role: Role, loc: Loc, frame: u32, position: Option<(f64, f64)>, alt: f64) -> Result<(), Fault> {
        let home_amsl = self.home.as_ref().and_then(|h| h.point.alt);
        let alt = height_above_home(loc, frame, alt, home_amsl)?;
        match (role, position) {
            (Role::Takeoff, _) => {
                self.takeoff.get_or_insert(Alt { alt, loc });
            }
            (Role::Waypoint, Some((lat, lon))) => {
                if lat == 0.0 && lon == 0.0 {
                    // ArduPilot flies a waypoint at 0, 0 as "where you are now"; it is no place to survey.
                    return Err(Fault::invalid(
                        loc.at(Part::Whole),
                        "waypoint at latitude 0, longitude 0: give it a position",
                    ));
                }
                self.waypoints.push(Wp { lat, lon, alt, loc });
            }
            _ => {}
        }
        Ok(())
    }
}

/// A home at 0, 0 is what planners write when they know none; treat it as absent.
fn home_at(lat: f64, lon: f64, alt: Option<f64>, loc: Loc) -> Option<Home> {
    (lat != 0.0 || lon != 0.0).then_some(Home { point: GeoPoint { lat, lon, alt }, loc })
}

// --- QGroundControl .plan -------------------------------------------------------------------------

/// The parts of a `.plan` the import reads; QGroundControl writes many more, which are ignored.
#[derive(Deserialize)]
struct QgcFile {
    mission: QgcMission,
}

#[derive(Deserialize)]
struct QgcMission {
    #[serde(rename = "plannedHomePosition", default)]
    planned_home: Option<Vec<Option<f64>>>,
    items: Vec<QgcItem>,
}

#[derive(Deserialize)]
struct QgcItem {
    #[serde(rename = "type")]
    kind: String,
    #[serde(rename = "complexItemType", default)]
    complex_type: Option<String>,
    #[serde(default)]
    command: Option<u32>,
    #[serde(default)]
    frame: Option<u32>,
    /// QGroundControl writes NaN as `null`, which is normal for unused `p1..p4`.
    #[serde(default)]
    params: Option<Vec<Option<f64>>>,
    /// Only present in an older QGroundControl layout that kept lat/lon/alt out of `params`.
    #[serde(default)]
    coordinate: Option<serde::de::IgnoredAny>,
}

/// A JSON value for an error message, cut short so one bad value cannot flood the line.
fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 { format!("{}…", s.chars().take(40).collect::<String>()) } else { s }
}

fn json_syntax(e: &serde_json::Error) -> Fault {
    let full = e.to_string();
    let position = format!(" at line {} column {}", e.line(), e.column());
    let problem = full.strip_suffix(&position).unwrap_or(&full);
    Fault::invalid(format!("line {}, column {}", e.line(), e.column()), problem)
}

fn parse_qgc_plan(text: &str) -> Result<Mission, Fault> {
    let value: Value = serde_json::from_str(text.trim_start_matches('\u{feff}')).map_err(|e| json_syntax(&e))?;
    let Some(top) = value.as_object() else {
        return Err(Fault::invalid("top level", format!("expected a JSON object, found {}", short(&value))));
    };
    match top.get("fileType") {
        Some(Value::String(s)) if s == "Plan" => {}
        Some(other) => {
            return Err(Fault::invalid(
                "fileType",
                format!("{} is not a QGroundControl plan (expected \"Plan\")", short(other)),
            ));
        }
        None => return Err(Fault::invalid("fileType", "missing: a QGroundControl plan has \"fileType\": \"Plan\"")),
    }
    let file: QgcFile = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = crate::field_path(e.path());
        Fault::invalid(
            if path.is_empty() { "top level".to_string() } else { path },
            crate::one_line(&e.inner().to_string()),
        )
    })?;

    let home = match file.mission.planned_home.as_deref() {
        None => None,
        Some([lat, lon, rest @ ..]) if rest.len() <= 1 => {
            let lat = lat.ok_or_else(|| Fault::invalid(Loc::PlannedHome.at(Part::Lat), "latitude is null"))?;
            let lon = lon.ok_or_else(|| Fault::invalid(Loc::PlannedHome.at(Part::Lon), "longitude is null"))?;
            home_at(lat, lon, rest.first().copied().flatten(), Loc::PlannedHome)
        }
        Some(other) => {
            return Err(Fault::invalid(
                Loc::PlannedHome.at(Part::Whole),
                format!("has {} values, expected [latitude, longitude, altitude AMSL]", other.len()),
            ));
        }
    };

    let mut mission = Mission::new(home, "mission.items");
    for (i, item) in file.mission.items.iter().enumerate() {
        let loc = Loc::Item(i);
        match item.kind.as_str() {
            "SimpleItem" => {}
            "ComplexItem" => {
                let kind = item.complex_type.as_ref().map_or_else(String::new, |t| format!(" ({t})"));
                return Err(Fault::unsupported(
                    loc.at(Part::Whole),
                    format!(
                        "ComplexItem{kind} cannot be imported: QGroundControl turns it into waypoints only when \
                         it uploads it; upload the plan to the vehicle and fly it with --mission autopilot"
                    ),
                ));
            }
            other => {
                return Err(Fault::invalid(
                    loc.at(Part::Type),
                    format!("unknown item type {other:?} (expected \"SimpleItem\" or \"ComplexItem\")"),
                ));
            }
        }
        let command = item.command.ok_or_else(|| Fault::invalid(loc.at(Part::Command), "missing"))?;
        let frame = || item.frame.ok_or_else(|| Fault::invalid(loc.at(Part::Frame), "missing"));
        let mut params = None;
        mission.item(loc, command, frame, |part| {
            let params = match params {
                Some(p) => p,
                None => *params.insert(seven_params(item, loc)?),
            };
            let (index, what) = match part {
                Part::Lat => (4, "latitude"),
                Part::Lon => (5, "longitude"),
                Part::Alt => (6, "altitude"),
                // A hold time left null is none.
                _ => return Ok(params[0].unwrap_or(0.0)),
            };
            params[index].ok_or_else(|| Fault::invalid(loc.at(part), format!("{what} is null")))
        })?;
    }
    Ok(mission)
}

/// A `.plan` item's seven params (p1–p4, latitude, longitude, altitude), or why it has not.
fn seven_params(item: &QgcItem, loc: Loc) -> Result<[Option<f64>; 7], Fault> {
    let params = item.params.as_deref().ok_or_else(|| Fault::invalid(loc.at(Part::Params), "missing"))?;
    params.try_into().map_err(|_| {
        let problem = if params.len() == 4 && item.coordinate.is_some() {
            "4 values and a separate coordinate: an old QGroundControl layout; open and save the file in a \
             current QGroundControl"
                .to_string()
        } else {
            format!("has {} values, expected 7 (p1, p2, p3, p4, latitude, longitude, altitude)", params.len())
        };
        Fault::invalid(loc.at(Part::Params), problem)
    })
}

// --- QGC WPL 110 (.waypoints) ---------------------------------------------------------------------

const WPL_HEADER: &str = "QGC WPL 110";
const WPL_FIELDS: usize = 12;
const WPL_LAYOUT: &str = "INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE";

/// A field for an error message, cut short so one bad value cannot flood the line.
fn quote(s: &str) -> String {
    if s.chars().count() > 24 { format!("{:?}…", s.chars().take(24).collect::<String>()) } else { format!("{s:?}") }
}

/// The `.waypoints` row being read: its line and whitespace-separated fields.
struct Row<'a> {
    loc: Loc,
    fields: Vec<&'a str>,
}

impl Row<'_> {
    fn field(&self, index: usize, name: &str) -> Result<&str, Fault> {
        self.fields.get(index).copied().ok_or_else(|| {
            Fault::invalid(self.loc.at(Part::Whole), format!("{name} is missing ({WPL_FIELDS} fields: {WPL_LAYOUT})"))
        })
    }

    fn whole(&self, index: usize, name: &str) -> Result<u32, Fault> {
        let s = self.field(index, name)?;
        s.parse()
            .map_err(|_| Fault::invalid(self.loc.at(Part::Whole), format!("{name} {} is not a whole number", quote(s))))
    }

    fn number(&self, index: usize, name: &str) -> Result<f64, Fault> {
        let s = self.field(index, name)?;
        // `f64::from_str` also takes "inf" and "NaN", which no planner means.
        s.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| Fault::invalid(self.loc.at(Part::Whole), format!("{name} {} is not a number", quote(s))))
    }
}

fn parse_waypoints(text: &str) -> Result<Mission, Fault> {
    let mut lines = text.lines().enumerate().map(|(i, line)| (i + 1, line));
    let header = lines.next().map_or("", |(_, line)| line.trim_start_matches('\u{feff}').trim());
    if header != WPL_HEADER {
        return Err(match header.strip_prefix("QGC WPL ") {
            // 120 is an old QGroundControl variant without the home row: say so rather than misread row 1.
            Some(version) => Fault::unsupported(
                "line 1",
                format!("QGC WPL version {} cannot be imported: only {WPL_HEADER}", quote(version.trim())),
            ),
            None => Fault::invalid("line 1", format!("expected {WPL_HEADER:?}, found {}", quote(header))),
        });
    }

    let mut mission = Mission::new(None, "mission");
    let mut first_row = true;
    for (n, line) in lines {
        let row = Row { loc: Loc::Line(n), fields: line.split_whitespace().collect() };
        if row.fields.is_empty() {
            continue;
        }
        if row.fields.len() < 4 {
            return Err(Fault::invalid(
                row.loc.at(Part::Whole),
                format!("expected {WPL_FIELDS} tab-separated fields ({WPL_LAYOUT}), found {}", row.fields.len()),
            ));
        }
        let index = row.whole(0, "INDEX")?;
        let frame = row.whole(2, "FRAME")?;
        let command = row.whole(3, "COMMAND")?;
        if row.fields.len() != WPL_FIELDS {
            return Err(Fault::invalid(
                row.loc.at(Part::Whole),
                format!("command {command} needs {WPL_FIELDS} tab-separated fields, found {}", row.fields.len()),
            ));
        }
        let is_home = first_row && index == 0;
        first_row = false;
        if is_home {
            let (lat, lon, alt) = (row.number(8, "LAT")?, row.number(9, "LON")?, row.number(10, "ALT")?);
            // The home row is AMSL by convention; one that says otherwise gives no usable home altitude.
            let amsl = matches!(frame, 0 | 5).then_some(alt);
            mission.home = home_at(lat, lon, amsl, row.loc);
            continue;
        }
        if index == 0 {
            return Err(Fault::invalid(row.loc.at(Part::Whole), "INDEX 0 is the home row and must come first"));
        }
        mission.item(
            row.loc,
            command,
            || Ok(frame),
            |part| match part {
                Part::Lat => row.number(8, "LAT"),
                Part::Lon => row.number(9, "LON"),
                Part::Alt => row.number(10, "ALT"),
                _ => row.number(4, "P1"),
            },
        )?;
    }
    Ok(mission)
}

// --- The autopilot's mission ----------------------------------------------------------------------

/// A mission item as the autopilot holds it (`MISSION_ITEM_INT`, coordinates in degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotItem {
    pub seq: u16,
    pub frame: u32,
    pub command: u32,
    /// Param 1: a waypoint's hold time, s.
    pub param1: f64,
    pub lat: f64,
    pub lon: f64,
    pub alt: f64,
}

/// What errors and notes call the mission downloaded from the autopilot.
pub const AUTOPILOT_SOURCE: &str = "the autopilot's mission";

/// Imports the mission downloaded from the autopilot as a `.waypoints` file is imported
/// ([`import_text`]): the same items give the same plan, the same notes and the same refusals,
/// which name the item by its sequence number (`item 3`). `home_first`: ArduPilot's item 0 is its
/// home (altitude AMSL), not a place to fly; every item of PX4's is the mission.
pub fn from_autopilot(items: &[AutopilotItem], home_first: bool, name: &str) -> Result<Imported, ImportError> {
    let source = Path::new(AUTOPILOT_SOURCE);
    let mut mission = Mission::new(None, "items");
    for (i, item) in items.iter().enumerate() {
        let loc = Loc::Seq(item.seq);
        if home_first && i == 0 {
            let amsl = (matches!(item.frame, 0 | 5) && item.alt.is_finite()).then_some(item.alt);
            mission.home = home_at(item.lat, item.lon, amsl, loc);
            continue;
        }
        let number = |part: Part| {
            let (value, what) = match part {
                Part::Lat => (item.lat, "latitude"),
                Part::Lon => (item.lon, "longitude"),
                Part::Alt => (item.alt, "altitude"),
                // PX4 leaves unused params NaN: no hold time.
                _ => return Ok(if item.param1.is_finite() { item.param1 } else { 0.0 }),
            };
            if value.is_finite() {
                Ok(value)
            } else {
                Err(Fault::invalid(loc.at(part), format!("{what} is not a number")))
            }
        };
        mission.item(loc, item.command, || Ok(item.frame), number).map_err(|f| f.into_error(source))?;
    }
    finish(mission, name.to_string(), source)
}

// --- Assembling the plan ---------------------------------------------------------------------------

/// Waypoints within this of the plan altitude fly at it rather than carrying their own, metres.
const ALT_TOLERANCE_M: f64 = 0.01;

/// Where each part of the assembled plan came from, to point validation errors back into the file.
struct Sources {
    points: Vec<Loc>,
    altitude: Loc,
    home: Option<Loc>,
}

impl Sources {
    /// Turns a [`PlanFile::validate`] field path into a place in the imported file.
    fn locate(&self, field: &str) -> String {
        if let Some((index, tail)) = field.strip_prefix("points[").and_then(|rest| rest.split_once(']'))
            && let Some(loc) = index.parse::<usize>().ok().and_then(|i| self.points.get(i))
        {
            let part = match tail {
                ".lat" => Part::Lat,
                ".lon" => Part::Lon,
                ".alt" => Part::Alt,
                _ => Part::Whole,
            };
            return loc.at(part);
        }
        let home_part = match field {
            "home.lat" => Some(Part::Lat),
            "home.lon" => Some(Part::Lon),
            "home.alt" => Some(Part::Alt),
            _ => None,
        };
        match (field, home_part, self.home) {
            ("altitude", _, _) => self.altitude.at(Part::Alt),
            (_, Some(part), Some(home)) => home.at(part),
            _ => field.to_string(),
        }
    }
}

/// The plan altitude: the one most waypoints share, the first of them on a tie; on a tie the takeoff
/// altitude wins if there is one, since that is where the vehicle flies to and from home.
fn plan_altitude(waypoints: &[Wp], takeoff: Option<Alt>) -> Option<Alt> {
    let near = |a: f64, b: f64| (a - b).abs() <= ALT_TOLERANCE_M;
    // How many waypoints lie within the tolerance of each one's altitude: two binary searches in
    // the sorted altitudes, so a survey of 100 000 waypoints takes n·log n, not n².
    let mut sorted: Vec<f64> = waypoints.iter().map(|w| w.alt).collect();
    sorted.sort_by(f64::total_cmp);
    let counts: Vec<usize> = waypoints
        .iter()
        .map(|w| {
            // `a - w.alt` only grows with `a`, so those within the tolerance are one run of them.
            let below = sorted.partition_point(|&a| a - w.alt < -ALT_TOLERANCE_M);
            let up_to = sorted.partition_point(|&a| a - w.alt <= ALT_TOLERANCE_M);
            up_to - below
        })
        .collect();
    let best = counts.iter().copied().max()?;
    let mut leaders = waypoints.iter().zip(&counts).filter(|&(_, &c)| c == best).map(|(w, _)| w);
    let first = leaders.next()?;
    let tie = leaders.any(|w| !near(w.alt, first.alt));
    match takeoff {
        Some(t) if tie => Some(t),
        _ => Some(Alt { alt: first.alt, loc: first.loc }),
    }
}

fn assemble(mission: Mission, name: String) -> Result<(PlanFile, Sources), Fault> {
    let altitude = plan_altitude(&mission.waypoints, mission.takeoff)
        .ok_or_else(|| Fault::invalid(mission.items_at, "no waypoints (MAV_CMD_NAV_WAYPOINT) to import"))?;
    let points = mission
        .waypoints
        .iter()
        .enumerate()
        .map(|(i, w)| PlanPoint {
            id: Some(format!("wp{}", i + 1)),
            lat: w.lat,
            lon: w.lon,
            alt: ((w.alt - altitude.alt).abs() > ALT_TOLERANCE_M).then_some(w.alt),
        })
        .collect();
    let sources = Sources {
        points: mission.waypoints.iter().map(|w| w.loc).collect(),
        altitude: altitude.loc,
        home: mission.home.as_ref().map(|h| h.loc),
    };
    let plan = PlanFile {
        name,
        home: mission.home.map(|h| h.point),
        altitude: altitude.alt,
        timing: Timing::default(),
        points,
    };
    Ok((plan, sources))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A takeoff to 30 m, a speed change, three waypoints (20, 20, 25 m) and a return to launch.
    const PLAN: &str = r#"{
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 12, "hoverSpeed": 5, "vehicleType": 2, "version": 2,
            "plannedHomePosition": [52.0, 5.0, 12.5],
            "items": [
                {"type": "SimpleItem", "command": 22, "frame": 3, "autoContinue": true, "doJumpId": 1,
                 "params": [0, 0, 0, null, 52.0, 5.0, 30]},
                {"type": "SimpleItem", "command": 178, "frame": 2, "autoContinue": true, "doJumpId": 2,
                 "params": [1, 8, -1, 0, 0, 0, 0]},
                {"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": true, "doJumpId": 3,
                 "params": [0, 0, 0, null, 52.0005, 5.0, 20]},
                {"type": "SimpleItem", "command": 16, "frame": 6, "autoContinue": true, "doJumpId": 4,
                 "params": [0, 0, 0, null, 52.0005, 5.001, 20.004]},
                {"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": true, "doJumpId": 5,
                 "params": [0, 0, 0, null, 52.0, 5.001, 25]},
                {"type": "SimpleItem", "command": 20, "frame": 2, "autoContinue": true, "doJumpId": 6,
                 "params": [0, 0, 0, 0, 0, 0, 0]}
            ]
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1
    }"#;

    /// The same mission as [`PLAN`] as Mission Planner writes it (CRLF, tabs), with a landing.
    const WPL: &str = "QGC WPL 110\r\n\
        0\t1\t0\t16\t0\t0\t0\t0\t52.000000\t5.000000\t12.500000\t1\r\n\
        1\t0\t3\t22\t0.00000000\t0.00000000\t0.00000000\t0.00000000\t0.00000000\t0.00000000\t30.000000\t1\r\n\
        2\t0\t3\t178\t1\t8\t-1\t0\t0\t0\t0\t1\r\n\
        3\t0\t3\t16\t0\t0\t0\t0\t52.0005\t5.000000\t20.000000\t1\r\n\
        4\t0\t3\t16\t0\t0\t0\t0\t52.0005\t5.001\t20.000000\t1\r\n\
        5\t0\t3\t16\t0\t0\t0\t0\t52.000000\t5.001\t25.000000\t1\r\n\
        6\t0\t3\t21\t0\t0\t0\t0\t0\t0\t0\t1\r\n";

    fn expected(name: &str) -> PlanFile {
        let p =
            |i: usize, lat: f64, lon: f64, alt: Option<f64>| PlanPoint { id: Some(format!("wp{i}")), lat, lon, alt };
        PlanFile {
            name: name.into(),
            home: Some(GeoPoint { lat: 52.0, lon: 5.0, alt: Some(12.5) }),
            altitude: 20.0,
            timing: Timing::default(),
            points: vec![p(1, 52.0005, 5.0, None), p(2, 52.0005, 5.001, None), p(3, 52.0, 5.001, Some(25.0))],
        }
    }

    fn err(file: &str, text: &str) -> String {
        import_text(Path::new(file), text, None).unwrap_err().to_string()
    }

    fn plan_with_items(home: &str, items: &str) -> String {
        format!(r#"{{"fileType": "Plan", "version": 1, "mission": {{{home} "version": 2, "items": [{items}]}}}}"#)
    }

    fn wp(command: u32, frame: u32, lat: f64, lon: f64, alt: f64) -> String {
        format!(
            r#"{{"type": "SimpleItem", "command": {command}, "frame": {frame}, "params": [0, 0, 0, null, {lat}, {lon}, {alt}]}}"#
        )
    }

    #[test]
    fn a_qgc_plan_imports_points_ids_altitude_and_home() {
        let plan = import_text(Path::new("survey.plan"), PLAN, None).unwrap();
        assert_eq!(plan, expected("survey"));
    }

    /// What the plan cannot carry is said, with where it was: nothing is dropped without a word.
    #[test]
    fn speed_changes_hold_times_and_skipped_items_are_noted() {
        let notes = import_noted(Path::new("survey.plan"), PLAN, None).unwrap().notes;
        assert_eq!(
            notes,
            [
                "speed changes (DO_CHANGE_SPEED) dropped at mission.items[1]: the agent flies at flight.cruise_speed",
                "NAV_RETURN_TO_LAUNCH (20) skipped at mission.items[5]: the agent returns and lands by itself",
            ]
        );
        let held =
            WPL.replace("3\t0\t3\t16\t0\t", "3\t0\t3\t16\t5\t").replace("5\t0\t3\t16\t0\t", "5\t0\t3\t16\t2.5\t");
        let extra: String = (7..12).map(|i| format!("{i}\t0\t0\t183\t1\t1500\t0\t0\t0\t0\t0\t1\r\n")).collect();
        let notes = import_noted(Path::new("m.waypoints"), &(held + &extra), None).unwrap().notes;
        assert_eq!(
            notes[0],
            "speed changes (DO_CHANGE_SPEED) dropped at line 4: the agent flies at flight.cruise_speed"
        );
        assert_eq!(
            notes[1],
            "hold times dropped (s: wp1 5, wp3 2.5): the agent stays at a point only when it decides to, for the processing"
        );
        assert_eq!(notes[2], "NAV_LAND (21) skipped at line 8: the agent returns and lands by itself");
        assert_eq!(
            notes[3],
            "DO_SET_SERVO (183) skipped at line 9, line 10, line 11, and 2 more: the agent does not run it"
        );
        assert_eq!(notes.len(), 4);
    }

    #[test]
    fn a_waypoints_file_imports_like_the_plan() {
        let plan = import_text(Path::new("dir/mission.waypoints"), WPL, Some("field 7")).unwrap();
        assert_eq!(plan, expected("field 7"));
        // Hand-written files separate fields with spaces.
        let spaced = WPL.replace('\t', "  ");
        assert_eq!(import_text(Path::new("m.txt"), &spaced, None).unwrap(), expected("m"));
    }

    /// [`WPL`]'s rows as the autopilot's items, numbered from 0 (ArduPilot's home) or 1 (PX4's).
    fn wpl_items(with_home: bool) -> Vec<AutopilotItem> {
        let rows = WPL.lines().skip(if with_home { 1 } else { 2 });
        rows.enumerate()
            .map(|(seq, row)| {
                let f: Vec<f64> = row.split_whitespace().map(|x| x.parse().unwrap()).collect();
                AutopilotItem {
                    seq: seq as u16,
                    frame: f[2] as u32,
                    command: f[3] as u32,
                    param1: f[4],
                    lat: f[8],
                    lon: f[9],
                    alt: f[10],
                }
            })
            .collect()
    }

    #[test]
    fn the_autopilots_items_import_as_the_waypoints_file_does() {
        let from_file = import_noted(Path::new("m.waypoints"), WPL, Some("autopilot")).unwrap();
        let ardupilot = from_autopilot(&wpl_items(true), true, "autopilot").unwrap();
        assert_eq!(ardupilot.plan, expected("autopilot"));
        assert_eq!(ardupilot.notes.len(), from_file.notes.len());
        assert!(ardupilot.notes.iter().any(|n| n.contains("item 2")), "{:?}", ardupilot.notes);
        // PX4 holds no home among its items: the plan takes the vehicle's.
        let px4 = from_autopilot(&wpl_items(false), false, "autopilot").unwrap();
        assert_eq!(px4.plan, PlanFile { home: None, ..expected("autopilot") });
        assert_eq!(px4.plan.fingerprint(), ardupilot.plan.fingerprint(), "the same points are the same plan");
    }

    #[test]
    fn the_autopilots_items_are_refused_by_their_number() {
        let mut items = wpl_items(true);
        items[4].command = 17;
        let e = from_autopilot(&items, true, "autopilot").unwrap_err();
        assert!(matches!(e, ImportError::Unsupported { .. }));
        assert_eq!(
            e.to_string(),
            "the autopilot's mission: item 4: command 17 (NAV_LOITER_UNLIM) cannot be imported: replace it with a \
             waypoint (16)"
        );
        let mut items = wpl_items(false);
        items[2].alt = f64::NAN;
        let e = from_autopilot(&items, false, "autopilot").unwrap_err();
        assert_eq!(e.to_string(), "the autopilot's mission: item 2: altitude is not a number");
        // PX4 leaves unused params NaN: no hold time, nothing refused.
        let mut items = wpl_items(false);
        items.iter_mut().for_each(|i| i.param1 = f64::NAN);
        assert_eq!(from_autopilot(&items, false, "a").unwrap().plan.points.len(), 3);
        // Only a home, or nothing: no waypoints.
        let e = from_autopilot(&wpl_items(true)[..1], true, "a").unwrap_err();
        assert_eq!(e.to_string(), "the autopilot's mission: items: no waypoints (MAV_CMD_NAV_WAYPOINT) to import");
    }

    #[test]
    fn amsl_frames_are_converted_with_the_home_altitude() {
        let home = r#""plannedHomePosition": [52.0, 5.0, 85.0],"#;
        let items = [wp(16, 0, 52.0005, 5.0, 105.3), wp(16, 5, 52.0005, 5.001, 105.3), wp(16, 3, 52.0, 5.001, 30.0)];
        let plan = import_text(Path::new("a.plan"), &plan_with_items(home, &items.join(",")), None).unwrap();
        assert_eq!(plan.altitude, 20.3);
        assert_eq!(plan.points.iter().map(|p| p.alt).collect::<Vec<_>>(), [None, None, Some(30.0)]);

        let wpl = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t52\t5\t85\t1\n1\t0\t0\t16\t0\t0\t0\t0\t52.0005\t5\t110\t1\n";
        assert_eq!(import_text(Path::new("a.waypoints"), wpl, None).unwrap().altitude, 25.0);

        let no_home_alt = r#""plannedHomePosition": [52.0, 5.0, null],"#;
        assert_eq!(
            err("a.plan", &plan_with_items(no_home_alt, &items.join(","))),
            "a.plan: mission.items[0].frame: frame 0 (GLOBAL) gives altitudes AMSL, but the file has no home altitude"
        );
        assert!(err("a.plan", &plan_with_items("", &items.join(","))).contains("no home altitude"));
    }

    #[test]
    fn a_complex_item_is_refused_with_a_hint() {
        let survey = r#"{"type": "ComplexItem", "complexItemType": "survey", "version": 5, "polygon": [[52, 5]]}"#;
        let items = [wp(22, 3, 0.0, 0.0, 20.0), wp(16, 3, 52.0, 5.0, 20.0), wp(178, 2, 0.0, 0.0, 0.0), survey.into()];
        let e = import_text(Path::new("survey.plan"), &plan_with_items("", &items.join(",")), None).unwrap_err();
        assert!(matches!(e, ImportError::Unsupported { .. }));
        assert_eq!(
            e.to_string(),
            "survey.plan: mission.items[3]: ComplexItem (survey) cannot be imported: QGroundControl turns it into \
             waypoints only when it uploads it; upload the plan to the vehicle and fly it with --mission autopilot"
        );
    }

    #[test]
    fn a_bad_row_names_its_line() {
        let short_row =
            WPL.replace("4\t0\t3\t16\t0\t0\t0\t0\t52.0005\t5.001\t20.000000\t1", "4\t0\t3\t16\t0\t0\t0\t0\t52.0");
        assert_eq!(
            err("mission.waypoints", &short_row),
            "mission.waypoints: line 6: command 16 needs 12 tab-separated fields, found 9"
        );
        let bad_lat = WPL.replace("52.0005\t5.001", "52,0005\t5.001");
        assert_eq!(err("m.waypoints", &bad_lat), r#"m.waypoints: line 6: LAT "52,0005" is not a number"#);
        let nan = WPL.replace("25.000000", "NaN");
        assert_eq!(err("m.waypoints", &nan), r#"m.waypoints: line 7: ALT "NaN" is not a number"#);
        let stub = format!("{WPL}7 0\n");
        assert!(err("m.waypoints", &stub).starts_with("m.waypoints: line 9: expected 12 tab-separated fields ("));
        assert_eq!(
            err("m.waypoints", &WPL.replace("\t178\t", "\tDO\t")),
            r#"m.waypoints: line 4: COMMAND "DO" is not a whole number"#
        );
        assert_eq!(
            err("m.waypoints", "QGC WPL 120\n1\t0\t3\t16\t0\t0\t0\t0\t52\t5\t20\t1\n"),
            r#"m.waypoints: line 1: QGC WPL version "120" cannot be imported: only QGC WPL 110"#
        );
        assert_eq!(
            err("m.waypoints", "waypoints\n"),
            r#"m.waypoints: line 1: expected "QGC WPL 110", found "waypoints""#
        );
    }

    #[test]
    fn other_nav_commands_and_frames_are_refused() {
        let items = [wp(16, 3, 52.0, 5.0, 20.0), wp(17, 3, 52.0, 5.0, 20.0)];
        let e = import_text(Path::new("x.plan"), &plan_with_items("", &items.join(",")), None).unwrap_err();
        assert!(matches!(e, ImportError::Unsupported { .. }));
        assert_eq!(
            e.to_string(),
            "x.plan: mission.items[1]: command 17 (NAV_LOITER_UNLIM) cannot be imported: replace it with a waypoint (16)"
        );
        let spline = WPL.replace("\t178\t", "\t82\t");
        assert_eq!(
            err("x.waypoints", &spline),
            "x.waypoints: line 4: command 82 (NAV_SPLINE_WAYPOINT) cannot be imported: replace it with a waypoint (16)"
        );
        let terrain = plan_with_items("", &wp(16, 10, 52.0, 5.0, 20.0));
        assert!(err("x.plan", &terrain).starts_with(
            "x.plan: mission.items[0].frame: frame 10 (GLOBAL_TERRAIN_ALT) cannot be imported: altitudes above terrain"
        ));
        let local = plan_with_items("", &wp(16, 1, 52.0, 5.0, 20.0));
        assert!(err("x.plan", &local).contains("frame 1 (LOCAL_NED) cannot be imported"), "{}", err("x.plan", &local));
    }

    #[test]
    fn a_mission_without_waypoints_is_an_error() {
        let items = [wp(22, 3, 0.0, 0.0, 20.0), wp(20, 2, 0.0, 0.0, 0.0)];
        assert_eq!(
            err("t.plan", &plan_with_items("", &items.join(","))),
            "t.plan: mission.items: no waypoints (MAV_CMD_NAV_WAYPOINT) to import"
        );
        assert_eq!(
            err("t.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t52\t5\t85\t1\n"),
            "t.waypoints: mission: no waypoints (MAV_CMD_NAV_WAYPOINT) to import"
        );
    }

    #[test]
    fn the_plan_altitude_is_the_commonest_then_the_takeoff_then_the_first() {
        let altitude = |alts: &[f64], takeoff: Option<f64>| {
            let mut items: Vec<String> = takeoff.map(|t| wp(22, 3, 0.0, 0.0, t)).into_iter().collect();
            items.extend(alts.iter().enumerate().map(|(i, &a)| wp(16, 3, 52.0, 5.0 + i as f64 * 1e-4, a)));
            let plan = import_text(Path::new("t.plan"), &plan_with_items("", &items.join(",")), None).unwrap();
            assert_eq!(plan.home, None);
            (plan.altitude, plan.points.iter().map(|p| p.alt).collect::<Vec<_>>())
        };
        assert_eq!(altitude(&[30.0, 40.0, 40.0], Some(30.0)), (40.0, vec![Some(30.0), None, None]));
        assert_eq!(altitude(&[30.0, 40.0], Some(50.0)), (50.0, vec![Some(30.0), Some(40.0)]));
        assert_eq!(altitude(&[30.0, 40.0, 40.0, 30.0], None), (30.0, vec![None, Some(40.0), Some(40.0), None]));
        assert_eq!(altitude(&[30.0], Some(50.0)), (30.0, vec![None]));
    }

    #[test]
    fn validation_errors_point_into_the_file() {
        let bad_lat = PLAN.replace("52.0005, 5.001, 20.004", "123, 5.001, 20.004");
        assert_eq!(err("s.plan", &bad_lat), "s.plan: mission.items[3].params[4]: 123 is not a latitude (-90..=90)");
        let far = PLAN.replace("52.0, 5.001, 25", "52.5, 5.001, 25");
        assert_eq!(err("s.plan", &far), "s.plan: mission.items[4]: 55.6 km from home; points must be within 20 km");
        let low = WPL.replace("25.000000", "0.2");
        assert_eq!(
            err("m.waypoints", &low),
            "m.waypoints: line 7: 0.2 m is not a usable altitude above home (1..=1000 m)"
        );
        let bad_home = PLAN.replace("[52.0, 5.0, 12.5]", "[52.0, 500.0, 12.5]");
        assert_eq!(
            err("s.plan", &bad_home),
            "s.plan: mission.plannedHomePosition[1]: 500 is not a longitude (-180..=180)"
        );
        let e = import_text(Path::new("s.plan"), PLAN, Some(" ")).unwrap_err().to_string();
        assert_eq!(e, "s.plan: name: must not be empty");
    }

    #[test]
    fn json_problems_name_the_json_path() {
        let null_lat = PLAN.replace("52.0005, 5.0, 20", "null, 5.0, 20");
        assert_eq!(err("s.plan", &null_lat), "s.plan: mission.items[2].params[4]: latitude is null");
        let string_param = PLAN.replace("[1, 8, -1, 0", "[1, \"fast\", -1, 0");
        assert!(
            err("s.plan", &string_param)
                .starts_with("s.plan: mission.items[1].params[1]: invalid type: string \"fast\""),
            "{}",
            err("s.plan", &string_param)
        );
        let six = PLAN.replace("[0, 0, 0, null, 52.0, 5.001, 25]", "[0, 0, 0, 52.0, 5.001, 25]");
        assert_eq!(
            err("s.plan", &six),
            "s.plan: mission.items[4].params: has 6 values, expected 7 (p1, p2, p3, p4, latitude, longitude, altitude)"
        );
        let old = plan_with_items(
            "",
            r#"{"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 0], "coordinate": [52, 5, 20]}"#,
        );
        assert!(err("o.plan", &old).contains("an old QGroundControl layout"), "{}", err("o.plan", &old));
        let zero = PLAN.replace("52.0005, 5.0, 20", "0, 0, 20");
        assert_eq!(
            err("s.plan", &zero),
            "s.plan: mission.items[2]: waypoint at latitude 0, longitude 0: give it a position"
        );
        assert_eq!(
            err("s.plan", &PLAN.replace("\"Plan\"", "\"Mission\"")),
            r#"s.plan: fileType: "Mission" is not a QGroundControl plan (expected "Plan")"#
        );
        assert_eq!(err("s.plan", "{\"fileType\": \"Plan\"}"), "s.plan: top level: missing field `mission`");
        assert_eq!(err("s.plan", "{\"fileType\": \"Plan\", "), "s.plan: line 1, column 21: EOF while parsing a value");
        let kind = PLAN.replace("\"type\": \"SimpleItem\", \"command\": 178", "\"type\": \"Simple\", \"command\": 178");
        assert_eq!(
            err("s.plan", &kind),
            r#"s.plan: mission.items[1].type: unknown item type "Simple" (expected "SimpleItem" or "ComplexItem")"#
        );
    }

    #[test]
    fn a_home_at_zero_zero_or_missing_is_no_home() {
        let wpl = WPL.replace("52.000000\t5.000000\t12.500000", "0\t0\t0");
        assert_eq!(import_text(Path::new("m.waypoints"), &wpl, None).unwrap().home, None);
        // Without an index-0 row the first row is a mission item.
        let headless: String =
            WPL.lines().enumerate().filter(|(i, _)| *i != 1).map(|(_, l)| format!("{l}\n")).collect();
        let plan = import_text(Path::new("m.waypoints"), &headless, None).unwrap();
        assert_eq!((plan.home, plan.points.len()), (None, 3));
        let late_home = format!("{WPL}0\t1\t0\t16\t0\t0\t0\t0\t52\t5\t85\t1\n");
        assert_eq!(err("m.waypoints", &late_home), "m.waypoints: line 9: INDEX 0 is the home row and must come first");
        let no_home = PLAN.replace("\"plannedHomePosition\": [52.0, 5.0, 12.5],", "");
        assert_eq!(import_text(Path::new("s.plan"), &no_home, None).unwrap().home, None);
    }

    #[test]
    fn the_format_is_detected_by_content_then_extension() {
        assert_eq!(detect(Path::new("x.txt"), WPL), Some(Format::Waypoints));
        assert_eq!(detect(Path::new("x.json"), PLAN), Some(Format::QgcPlan));
        assert_eq!(detect(Path::new("x.plan"), WPL), Some(Format::Waypoints));
        assert_eq!(detect(Path::new("x.PLAN"), "{"), Some(Format::QgcPlan));
        assert_eq!(detect(Path::new("x.Waypoints"), ""), Some(Format::Waypoints));
        assert_eq!(detect(Path::new("x.json"), r#"{"fileType": "Mission"}"#), None);
        assert_eq!(detect(Path::new("noext"), "hello"), None);
        assert_eq!(
            err("notes.txt", "hello"),
            r#"notes.txt: line 1: not a QGroundControl plan (JSON with "fileType": "Plan") nor a "QGC WPL 110" waypoints file"#
        );
    }

    /// Every error is one line naming the file; nothing panics.
    fn check_no_panic(file: &str, text: &str) -> bool {
        match import_text(Path::new(file), text, None) {
            Ok(plan) => {
                assert!(plan.validate().is_ok());
                true
            }
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.starts_with(&format!("{file}: ")) && !msg.contains('\n'), "{msg:?}");
                false
            }
        }
    }

    #[test]
    fn truncated_corrupted_and_garbage_input_gives_errors_not_panics() {
        for (file, text) in [("p.plan", PLAN), ("w.waypoints", WPL)] {
            let cuts: Vec<usize> = (0..text.len()).filter(|&i| text.is_char_boundary(i)).collect();
            let imported = cuts.iter().filter(|&&i| check_no_panic(file, &text[..i])).count();
            // Only cuts after a complete waypoint row can import; no JSON prefix can.
            assert!(imported < cuts.len() / 4, "{file}: {imported} of {} prefixes imported", cuts.len());
            for (i, _) in text.char_indices().step_by(7) {
                for junk in ["x", "\"", "}", "\t", "\n", "-", "9e999", "null", "[", "\u{0}"] {
                    check_no_panic(file, &format!("{}{junk}{}", &text[..i], &text[i + 1..]));
                }
            }
        }
        let deep = "[".repeat(10_000);
        for garbage in [
            "",
            " ",
            "\u{feff}",
            "{}",
            "[]",
            "null",
            "42",
            "\"Plan\"",
            &deep,
            "{\"fileType\": \"Plan\", \"mission\": 7}",
            "{\"fileType\": \"Plan\", \"mission\": {\"items\": [7]}}",
            "{\"fileType\": \"Plan\", \"mission\": {\"items\": [], \"plannedHomePosition\": []}}",
            "{\"fileType\": \"Plan\", \"mission\": {\"items\": [{\"type\": \"SimpleItem\", \"command\": 16}]}}",
            "{\"fileType\": \"Plan\", \"mission\": {\"items\": [{\"type\": \"SimpleItem\", \"command\": -16}]}}",
            "QGC WPL 110",
            "QGC WPL 110\n\t\t\t\n",
            "QGC WPL 110\n0 1 0 16 0 0 0 0 1e400 5 85 1\n",
            "QGC WPL 110\n99999999999 0 3 16 0 0 0 0 52 5 20 1\n",
            "QGC WPL 110\n1 0 3 16 0 0 0 0 inf 5 20 1\n",
            "QGC WPL\n",
            "QGC WPL 110\n1 0 3 16 0 0 0 0 52 5 20 1 extra\n",
        ] {
            for file in ["g.plan", "g.waypoints"] {
                check_no_panic(file, garbage);
            }
        }
    }

    /// The plan altitude from sorted counts is the one the plain count over every pair gives.
    #[test]
    fn the_plan_altitude_counts_as_every_pair_would() {
        use rand::{RngExt, SeedableRng};
        let brute = |wps: &[Wp], takeoff: Option<Alt>| {
            let near = |a: f64, b: f64| (a - b).abs() <= ALT_TOLERANCE_M;
            let counts: Vec<usize> = wps.iter().map(|w| wps.iter().filter(|o| near(o.alt, w.alt)).count()).collect();
            let best = counts.iter().copied().max()?;
            let mut leaders = wps.iter().zip(&counts).filter(|&(_, &c)| c == best).map(|(w, _)| w);
            let first = leaders.next()?;
            let tie = leaders.any(|w| !near(w.alt, first.alt));
            match takeoff {
                Some(t) if tie => Some(t.alt),
                _ => Some(first.alt),
            }
        };
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(3);
        for case in 0..300 {
            let n = rng.random_range(1..40);
            // Altitudes on a centimetre grid and off it, so that many sit at the tolerance's edge.
            let wps: Vec<Wp> = (0..n)
                .map(|i| {
                    let base = f64::from(rng.random_range(0..6u8)) * 0.01 + 20.0;
                    let alt = if rng.random::<bool>() { base } else { base + rng.random_range(-0.004..0.004) };
                    Wp { lat: 0.0, lon: 0.0, alt, loc: Loc::Item(i) }
                })
                .collect();
            let takeoff = Some(Alt { alt: 30.0, loc: Loc::Item(0) });
            assert_eq!(plan_altitude(&wps, takeoff).map(|a| a.alt), brute(&wps, takeoff), "case {case}");
        }
    }

    /// A survey of 100 000 waypoints imports (and this takes a second: the altitude count was once
    /// quadratic, 16 s for 80 000 items; `docs/` has the measurements).
    #[test]
    fn a_survey_of_a_hundred_thousand_waypoints_imports() {
        let mut text = String::from("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t52.0\t5.0\t10.0\t1\n");
        for i in 1..=100_000u32 {
            let (row, col) = (i / 300, i % 300);
            let alt = if i % 10 == 0 { 25.0 } else { 20.0 };
            text.push_str(&format!(
                "{i}\t0\t3\t16\t0\t0\t0\t0\t{:.7}\t{:.7}\t{alt}\t1\n",
                52.0 + f64::from(row) * 1e-4,
                5.0 + f64::from(col) * 1e-4
            ));
        }
        let plan = import_text(Path::new("big.waypoints"), &text, None).unwrap();
        assert_eq!((plan.points.len(), plan.altitude), (100_000, 20.0));
        assert_eq!(plan.points.iter().filter(|p| p.alt == Some(25.0)).count(), 10_000);
    }

    #[test]
    fn the_example_files_import_cleanly() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/qgc"));
        let from_plan = import(&dir.join("demo.plan"), None).unwrap().plan;
        let from_wpl = import(&dir.join("demo.waypoints"), None).unwrap().plan;
        assert_eq!(from_plan, from_wpl);
        assert_eq!(from_plan.name, "demo");
        assert_eq!(from_plan.home, Some(GeoPoint { lat: 39.366, lon: 22.928, alt: Some(85.0) }));
        assert_eq!(from_plan.altitude, 20.0);
        let ids: Vec<_> = from_plan.points.iter().map(|p| p.id.as_deref().unwrap_or("")).collect();
        assert_eq!(ids, ["wp1", "wp2", "wp3", "wp4"]);
        assert!(from_plan.points.iter().all(|p| p.alt.is_none()));
        let route = from_plan.route(None).unwrap();
        for i in 0..route.points.len() - 1 {
            let leg = route.leg_after(i);
            assert!((leg - 50.0).abs() < 1.0, "leg {i}: {leg:.1} m");
        }
        let e = import(&dir.join("missing.plan"), None).unwrap_err().to_string();
        assert!(e.contains("missing.plan: cannot read: "), "{e}");
    }
}
