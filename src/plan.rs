//! The mission plan: the JSON file an operator writes (docs/cli.md#the-plan-file), its validation, and the [`Route`]
//! the rest of the agent flies, with every point placed in the local frame around home.
//!
//! Validation runs before anything flies, and each [`PlanError`] names the file, the field and the
//! problem on one line, e.g. `plan.json: points[3].lat: 123 is not a latitude (-90..=90)`.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::geo::{Enu, LocalFrame, MAX_RANGE_M};

/// A plan file as written on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanFile {
    /// Human-readable name, used in logs and state file names.
    pub name: String,
    /// Take-off and landing point. Optional in the file: a real autopilot reports its own home.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub home: Option<GeoPoint>,
    /// Mission altitude above home, metres.
    pub altitude: f64,
    /// Expected durations at each point; defaults are the study's.
    #[serde(default)]
    pub timing: Timing,
    /// Points of interest, in the order they are visited.
    pub points: Vec<PlanPoint>,
}

/// A latitude/longitude in degrees, optionally with an altitude (AMSL for home).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeoPoint {
    pub lat: f64,
    pub lon: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alt: Option<f64>,
}

/// A point of interest as written in the plan file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanPoint {
    /// Stable name of the point; defaults to `p1`, `p2`, … by position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    pub lat: f64,
    pub lon: f64,
    /// Altitude above home, metres; defaults to the plan's `altitude`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alt: Option<f64>,
}

/// Durations at each point of interest, seconds (docs/methods.md#the-mission-and-its-time: `senseT`, `procT`, `actT`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Timing {
    #[serde(rename = "senseT")]
    pub sense_t: f64,
    #[serde(rename = "procT")]
    pub proc_t: f64,
    #[serde(rename = "actT")]
    pub act_t: f64,
}

impl Default for Timing {
    /// The study's values (docs/results.md#the-evaluations-setup).
    fn default() -> Self {
        Timing { sense_t: 1.0, proc_t: 10.0, act_t: 10.0 }
    }
}

/// A plan that cannot be used, and why.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The JSON does not have the plan's shape; `field` is the path where it went wrong.
    #[error("{file}: {}{problem}", crate::field_prefix(.field))]
    Syntax { file: PathBuf, field: String, problem: String },
    /// The JSON has the right shape but a value is wrong.
    #[error("{file}: {error}")]
    Invalid { file: PathBuf, error: FieldError },
}

/// One waypoint of a route, geographic and local.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoint {
    pub id: String,
    pub lat: f64,
    pub lon: f64,
    /// Altitude above home, metres.
    pub alt: f64,
    /// Position in the local frame around home (`up` = `alt`).
    pub enu: Enu,
}

/// A validated plan placed in the local frame: what the mission executor, the vehicles and the
/// decision methods work with. `wp_1` and `wp_N` of docs/methods.md#the-mission-and-its-time are `home` (at mission altitude),
/// `wp_2 … wp_{N-1}` are `points`.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    pub name: String,
    pub home: Waypoint,
    /// Home altitude AMSL when the plan gives it (PX4 needs AMSL targets).
    pub home_amsl: Option<f64>,
    pub altitude: f64,
    pub timing: Timing,
    pub points: Vec<Waypoint>,
    pub frame: LocalFrame,
    /// Identifies the points (ids, positions, altitudes) so learned state is never applied to a
    /// different survey. Home is left out: a vehicle's reported home drifts by a few metres.
    pub fingerprint: u64,
}

impl Route {
    /// Length of the leg from point of interest `i` to the next waypoint (the next point, or home
    /// after the last), metres.
    pub fn leg_after(&self, i: usize) -> f64 {
        let next = self.points.get(i + 1).unwrap_or(&self.home);
        self.points[i].enu.distance(next.enu)
    }

    /// The waypoint after point of interest `i`: the next point, or home after the last.
    pub fn next_after(&self, i: usize) -> &Waypoint {
        self.points.get(i + 1).unwrap_or(&self.home)
    }

    /// The fingerprint as the 16 hex digits used in file names.
    pub fn fingerprint_hex(&self) -> String {
        format!("{:016x}", self.fingerprint)
    }

    /// The plan of this route, home included: the same points, so the same fingerprint (kept in
    /// the plan's state folder, where `report` finds the mission read from an autopilot).
    pub fn plan_file(&self) -> PlanFile {
        PlanFile {
            name: self.name.clone(),
            home: Some(GeoPoint { lat: self.home.lat, lon: self.home.lon, alt: self.home_amsl }),
            altitude: self.altitude,
            timing: self.timing,
            points: self
                .points
                .iter()
                .map(|p| PlanPoint { id: Some(p.id.clone()), lat: p.lat, lon: p.lon, alt: Some(p.alt) })
                .collect(),
        }
    }
}

/// What `--mission` says to read the mission from the autopilot (docs/daemon.md#the-mission-from-the-autopilot).
pub const FROM_AUTOPILOT: &str = "autopilot";

/// Whether a `--mission` value means the autopilot's mission rather than a file (`./autopilot`
/// is the file).
pub fn from_autopilot(path: &Path) -> bool {
    path.as_os_str() == FROM_AUTOPILOT
}

/// Reads, parses and validates a plan file.
pub fn load(path: &Path) -> Result<PlanFile, PlanError> {
    let text = crate::files::read_text(path, crate::files::limit::PLAN)
        .map_err(|source| PlanError::Io { file: path.into(), source })?;
    parse(path, &text)
}

/// Parses and validates plan JSON; `path` is only used in error messages.
pub fn parse(path: &Path, text: &str) -> Result<PlanFile, PlanError> {
    if let Some(format) = PlannerFormat::of_text(text) {
        return Err(PlanError::Syntax {
            file: path.into(),
            field: String::new(),
            problem: format!(
                "{}, not a staygo plan: convert it with `staygo-agent plan import {} --out plan.json`",
                format.describe(),
                path.display()
            ),
        });
    }
    let mut de = serde_json::Deserializer::from_str(text);
    let plan: PlanFile = serde_path_to_error::deserialize(&mut de).map_err(|e| PlanError::Syntax {
        file: path.into(),
        field: crate::field_path(e.path()),
        problem: crate::one_line(&e.inner().to_string()),
    })?;
    de.end().map_err(|e| PlanError::Syntax { file: path.into(), field: String::new(), problem: e.to_string() })?;
    plan.validate().map_err(|error| PlanError::Invalid { file: path.into(), error })?;
    Ok(plan)
}

/// A ground station's mission file format, which `plan import` converts (crate::plan_import).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerFormat {
    /// QGroundControl's JSON plan (`"fileType": "Plan"`), usually `*.plan`.
    QgcPlan,
    /// The `QGC WPL 110` text format Mission Planner writes, usually `*.waypoints`.
    Waypoints,
}

impl PlannerFormat {
    /// The format `text` is in by its content, if it is one: any `QGC WPL` header, or JSON with
    /// `"fileType": "Plan"`. A staygo plan is neither.
    pub fn of_text(text: &str) -> Option<Self> {
        let body = text.trim_start_matches('\u{feff}').trim_start();
        if body.starts_with("QGC WPL") {
            return Some(PlannerFormat::Waypoints);
        }
        let json = body.starts_with('{').then(|| serde_json::from_str::<serde_json::Value>(body).ok()).flatten()?;
        (json.get("fileType").and_then(serde_json::Value::as_str) == Some("Plan")).then_some(PlannerFormat::QgcPlan)
    }

    /// For messages: "a QGroundControl plan".
    pub fn describe(self) -> &'static str {
        match self {
            PlannerFormat::QgcPlan => "a QGroundControl plan",
            PlannerFormat::Waypoints => "a Mission Planner waypoints file",
        }
    }
}

fn check_lat(lat: f64) -> Result<(), FieldError> {
    if lat.is_finite() && (-90.0..=90.0).contains(&lat) {
        Ok(())
    } else {
        Err(FieldError::new("lat", format!("{lat} is not a latitude (-90..=90)")))
    }
}

fn check_lon(lon: f64) -> Result<(), FieldError> {
    if lon.is_finite() && (-180.0..=180.0).contains(&lon) {
        Ok(())
    } else {
        Err(FieldError::new("lon", format!("{lon} is not a longitude (-180..=180)")))
    }
}

/// Heights above home a multicopter survey can use, metres.
const ALTITUDE_RANGE: std::ops::RangeInclusive<f64> = 1.0..=1000.0;

fn check_altitude(key: &'static str, alt: f64) -> Result<(), FieldError> {
    if alt.is_finite() && ALTITUDE_RANGE.contains(&alt) {
        Ok(())
    } else {
        Err(FieldError::new(key, format!("{alt} m is not a usable altitude above home (1..=1000 m)")))
    }
}

/// What a point id may be, as error messages and the README say it.
pub const ID_RULE: &str = "1 to 64 of A-Z a-z 0-9 _ - ., starting with a letter, a digit or _";

/// Whether `id` may name a point of interest: 1 to 64 ASCII letters, digits, `_`, `-` and `.`,
/// starting with a letter, a digit or `_`. An id names the payload's output folder, goes into
/// command lines and environment variables, and heads a trace's column, so it can hold no path
/// separator, no `..`, no leading `-` (an option to the command it is passed to), no quote, space,
/// comma or control character.
pub fn is_safe_id(id: &str) -> bool {
    let allowed = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    let first_ok = id.chars().next().is_some_and(|c| c.is_ascii_alphanumeric() || c == '_');
    first_ok && id.len() <= 64 && id.chars().all(allowed)
}

/// The most points of interest a plan may have.
pub const MAX_POINTS: usize = 100_000;

/// Checks every value; `Err`'s path is the plan file's (`points[3].lat`).
impl Validate for PlanFile {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        if self.name.trim().is_empty() {
            return Err(FieldError::new("name", "must not be empty"));
        }
        if self.name.chars().count() > 200 || self.name.contains(char::is_control) {
            return Err(FieldError::new("name", "must be 1 to 200 characters, none of them control characters"));
        }
        check_altitude("altitude", self.altitude)?;
        if let Some(home) = &self.home {
            let in_home = |e: FieldError| e.within("home");
            check_lat(home.lat).map_err(in_home)?;
            check_lon(home.lon).map_err(in_home)?;
            if let Some(alt) = home.alt.filter(|a| !a.is_finite() || a.abs() > 10_000.0) {
                return Err(FieldError::new("alt", format!("{alt} m is not an altitude AMSL")).within("home"));
            }
        }
        let t = &self.timing;
        for (key, value, min) in [("senseT", t.sense_t, 0.0), ("procT", t.proc_t, 0.0), ("actT", t.act_t, 0.0)] {
            if !(value.is_finite() && value >= min && value <= 3600.0) {
                let problem = format!("{value} s is not a duration (0..=3600 s)");
                return Err(FieldError::new(key, problem).within("timing"));
            }
        }
        if self.points.is_empty() {
            return Err(FieldError::new("points", "a plan needs at least one point of interest"));
        }
        if self.points.len() > MAX_POINTS {
            let problem = format!("{} points of interest; a plan may have at most {MAX_POINTS}", self.points.len());
            return Err(FieldError::new("points", problem));
        }
        let mut seen: HashMap<String, usize> = HashMap::new();
        for (i, p) in self.points.iter().enumerate() {
            let in_point = |e: FieldError| e.at_index(i).within("points");
            check_lat(p.lat).map_err(in_point)?;
            check_lon(p.lon).map_err(in_point)?;
            if let Some(alt) = p.alt {
                check_altitude("alt", alt).map_err(in_point)?;
            }
            let id = self.point_id(i);
            if !is_safe_id(&id) {
                return Err(in_point(FieldError::new("id", format!("{id:?} is not an id ({ID_RULE})"))));
            }
            if let Some(first) = seen.insert(id.clone(), i) {
                let problem = format!("duplicate id {id:?} (first used by points[{first}])");
                return Err(in_point(FieldError::new("id", problem)));
            }
        }
        if let Some(home) = &self.home {
            let frame = LocalFrame::new(home.lat, home.lon);
            for (i, p) in self.points.iter().enumerate() {
                let d = frame.to_enu(p.lat, p.lon, 0.0).norm();
                if d > MAX_RANGE_M {
                    let problem =
                        format!("{:.1} km from home; points must be within {} km", d / 1000.0, MAX_RANGE_M / 1000.0);
                    return Err(FieldError::here(problem).at_index(i).within("points"));
                }
            }
        }
        Ok(())
    }
}

impl PlanFile {
    /// The id of point `i`: its own, or `p{i+1}`.
    pub fn point_id(&self, i: usize) -> String {
        self.points[i].id.clone().unwrap_or_else(|| format!("p{}", i + 1))
    }

    /// Places the plan in the local frame around `home` (the plan's own, unless overridden by the
    /// vehicle's). `Err` when neither exists.
    pub fn route(&self, home_override: Option<GeoPoint>) -> Result<Route, FieldError> {
        let home = home_override.or(self.home).ok_or_else(|| {
            FieldError::new("home", "missing: the simulated vehicle needs a home point to take off from")
        })?;
        let frame = LocalFrame::new(home.lat, home.lon);
        let points: Vec<Waypoint> = (0..self.points.len())
            .map(|i| {
                let p = &self.points[i];
                let alt = p.alt.unwrap_or(self.altitude);
                Waypoint { id: self.point_id(i), lat: p.lat, lon: p.lon, alt, enu: frame.to_enu(p.lat, p.lon, alt) }
            })
            .collect();
        let home_wp = Waypoint {
            id: "home".into(),
            lat: home.lat,
            lon: home.lon,
            alt: self.altitude,
            enu: Enu::new(0.0, 0.0, self.altitude),
        };
        Ok(Route {
            name: self.name.clone(),
            home: home_wp,
            home_amsl: home.alt,
            altitude: self.altitude,
            timing: self.timing,
            fingerprint: self.fingerprint(),
            points,
            frame,
        })
    }

    /// FNV-1a (64 bit) over a canonical text of the mission altitude and the points: stable across
    /// platforms and Rust releases, unlike `std`'s hasher.
    pub fn fingerprint(&self) -> u64 {
        let mut canonical = format!("staygo-plan-v1;alt={:.3}", self.altitude);
        for (i, p) in self.points.iter().enumerate() {
            let alt = p.alt.unwrap_or(self.altitude);
            canonical.push_str(&format!(";{}@{:.8},{:.8},{:.3}", self.point_id(i), p.lat, p.lon, alt));
        }
        fnv1a64(canonical.as_bytes())
    }
}

/// The 64-bit FNV-1a hash.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl fmt::Display for Waypoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({:.7}, {:.7}, {:.1} m)", self.id, self.lat, self.lon, self.alt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo() -> &'static str {
        r#"{"name": "t", "home": {"lat": 52.0, "lon": 5.0}, "altitude": 20,
            "points": [{"id": "a", "lat": 52.0005, "lon": 5.0}, {"lat": 52.0005, "lon": 5.001}]}"#
    }

    fn err(text: &str) -> String {
        parse(Path::new("plan.json"), text).unwrap_err().to_string()
    }

    #[test]
    fn a_good_plan_parses_with_defaults() {
        let plan = parse(Path::new("plan.json"), demo()).unwrap();
        assert_eq!(plan.point_id(1), "p2");
        assert_eq!(plan.timing, Timing::default());
        let route = plan.route(None).unwrap();
        assert!((route.points[0].enu.north - 55.6).abs() < 0.1, "{:?}", route.points[0].enu);
        assert!((route.leg_after(0) - 68.6).abs() < 0.1, "{}", route.leg_after(0));
        assert_eq!(route.next_after(1).id, "home");
    }

    #[test]
    fn errors_name_file_field_and_problem_on_one_line() {
        let bad_lat = demo().replace("52.0005, \"lon\": 5.0}", "123, \"lon\": 5.0}");
        assert_eq!(err(&bad_lat), "plan.json: points[0].lat: 123 is not a latitude (-90..=90)");
        let dup = demo().replace(r#"{"lat": 52.0005"#, r#"{"id": "a", "lat": 52.0005"#);
        assert_eq!(err(&dup), r#"plan.json: points[1].id: duplicate id "a" (first used by points[0])"#);
        let missing = r#"{"name": "t", "altitude": 20}"#;
        assert!(err(missing).starts_with("plan.json: missing field `points`"), "{}", err(missing));
        let wrong_type = demo().replace("\"altitude\": 20", "\"altitude\": \"high\"");
        assert!(err(&wrong_type).starts_with("plan.json: altitude: invalid type: string"), "{}", err(&wrong_type));
        let unknown = demo().replace("\"altitude\"", "\"altitud\": 1, \"altitude\"");
        assert!(err(&unknown).contains("unknown field `altitud`"), "{}", err(&unknown));
        for e in [err(&bad_lat), err(missing), err(&wrong_type), err("{")] {
            assert!(!e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn point_ids_are_a_safe_character_set() {
        for good in ["r1c1", "wp12", "_a", "9.b-c_d", &"x".repeat(64)] {
            assert!(is_safe_id(good), "{good}");
        }
        for bad in [
            "",
            ".",
            "..",
            "../../tmp/x",
            "/tmp/x",
            "a/b",
            "-rf",
            ".hidden",
            "a b",
            "it's",
            "a,b",
            "{out}",
            "é",
            "a\nb",
        ] {
            assert!(!is_safe_id(bad), "{bad}");
        }
        assert!(!is_safe_id(&"x".repeat(65)));
        let traversal = demo().replace(r#""id": "a""#, r#""id": "../../../../tmp/x""#);
        assert_eq!(err(&traversal), format!("plan.json: points[0].id: \"../../../../tmp/x\" is not an id ({ID_RULE})"));
        let absolute = demo().replace(r#""id": "a""#, r#""id": "/tmp/x""#);
        assert!(err(&absolute).starts_with("plan.json: points[0].id: \"/tmp/x\" is not an id"));
        let injection = demo().replace(r#""id": "a""#, r#""id": "{out};touch /tmp/x;""#);
        assert!(err(&injection).contains("is not an id"));
    }

    #[test]
    fn empty_points_and_far_points_are_rejected() {
        let empty = r#"{"name": "t", "altitude": 20, "points": []}"#;
        assert!(err(empty).contains("points: a plan needs at least one point"));
        let far = demo().replace("52.0005, \"lon\": 5.001", "52.5, \"lon\": 5.001");
        assert!(err(&far).starts_with("plan.json: points[1]: 55.6 km from home"), "{}", err(&far));
    }

    #[test]
    fn route_without_home_names_the_field() {
        let no_home = demo().replace(r#""home": {"lat": 52.0, "lon": 5.0}, "#, "");
        let plan = parse(Path::new("p.json"), &no_home).unwrap();
        assert_eq!(plan.route(None).unwrap_err().path(), "home");
        let home = GeoPoint { lat: 52.0, lon: 5.0, alt: None };
        assert!(plan.route(Some(home)).is_ok());
    }

    #[test]
    fn fingerprint_follows_points_not_name_or_home() {
        let a = parse(Path::new("p"), demo()).unwrap();
        let mut b = a.clone();
        b.name = "other".into();
        b.home = Some(GeoPoint { lat: 52.00001, lon: 5.0, alt: None });
        assert_eq!(a.fingerprint(), b.fingerprint());
        b.points[1].lat += 1e-5;
        assert_ne!(a.fingerprint(), b.fingerprint());
    }

    #[test]
    fn fnv1a64_known_values() {
        // Published test vectors of 64-bit FNV-1a.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }
}
