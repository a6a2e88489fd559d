//! What was learned, at a glance (`staygo-agent report`, docs/cli.md#report): for a plan and a
//! method, from the state and the mission log, without flying and without taking the state
//! directory's lock (a report beside a running daemon reads what it last wrote).
//!
//! Per point: the method's estimate of the event probability where it has one, what it would
//! decide now (the next mission, if it found what the last one found), the events seen in the
//! last missions, and the last decision. Per mission: the time flown, the time staying everywhere
//! would have taken under the calibrated flight model of that mission, the difference (saved, or
//! lost when negative), stays, goes, events, fly-backs, payload failures.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::calibration::Prediction;
use crate::config::Config;
use crate::decision::{Decision, Geometry, MissionBrief};
use crate::plan::Route;
use crate::state::{MissionRecord, Outcome, StoredState};

/// How many of the last missions the per-point event counts look at.
pub const RECENT: usize = 10;

/// One point of the plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointLine {
    pub id: String,
    pub lat: f64,
    pub lon: f64,
    /// The method's estimate of the event probability, where it keeps one.
    pub estimate: Option<f64>,
    /// What it would decide at the start of the next mission, if that mission found at the points
    /// before this one what the last mission found.
    pub would: String,
    /// Events found in the last [`RECENT`] missions flown to the end, and how many those were.
    pub events: usize,
    pub of: usize,
    /// The decision of the last mission flown to the end.
    pub last: Option<String>,
}

/// One mission of the log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MissionLine {
    pub mission: u64,
    pub outcome: Outcome,
    /// From arming to disarmed on the ground, s.
    pub flown_s: Option<f64>,
    /// Staying at every point with the events found, under the mission's calibrated model, s.
    pub staying_s: Option<f64>,
    /// `staying_s − flown_s`: time saved (lost when negative), s.
    pub saved_s: Option<f64>,
    pub stays: usize,
    pub goes: usize,
    pub events: usize,
    pub fly_backs: usize,
    pub payload_failures: usize,
    pub finished_unix_s: u64,
}

/// The report of one plan and method.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub plan: String,
    pub folder: PathBuf,
    pub method: String,
    pub missions_learned: u64,
    pub points: Vec<PointLine>,
    pub missions: Vec<MissionLine>,
    /// The sum of `saved_s` over the missions flown to the end, s.
    pub saved_s: f64,
    #[serde(skip)]
    pub route: Route,
}

/// Why there is nothing to report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(
        "{dir}: no state for plan {plan:?} (fingerprint {fingerprint}): it was never flown with this state directory"
    )]
    NoFolder { dir: PathBuf, plan: String, fingerprint: String },
    #[error("{file}: {problem}")]
    Unreadable { file: PathBuf, problem: String },
    #[error("{0}")]
    Method(String),
}

/// The plan's folder in `state_dir` ([`crate::state::plan_folder`]), or why there is none.
pub fn folder(state_dir: &Path, route: &Route) -> Result<PathBuf, ReportError> {
    crate::state::plan_folder(state_dir, route).ok_or_else(|| ReportError::NoFolder {
        dir: state_dir.to_path_buf(),
        plan: route.name.clone(),
        fingerprint: route.fingerprint_hex(),
    })
}

/// The report of `route` flown with `config.agent.method`, from `config.agent.state_dir`.
pub fn build(config: &Config, route: Route) -> Result<Report, ReportError> {
    let method = config.agent.method;
    let folder = folder(&config.agent.state_dir, &route)?;
    let part = crate::state::file_name_part(method.name());
    let log_file = folder.join(format!("{part}.missions.jsonl"));
    let records = read_log(&log_file)?;
    let flown: Vec<&MissionRecord> = records.iter().filter(|r| !r.points.is_empty()).collect();

    // The method as the state holds it, deciding the next mission.
    let geometry = Geometry::from_route(&route, config.flight);
    let mut learner = method.build(geometry, &config.methods).map_err(|e| ReportError::Method(e.to_string()))?;
    let state_file = folder.join(format!("{part}.state.json"));
    let mut missions_learned = 0;
    let mut next = 1;
    match crate::files::read_own_text(&state_file, crate::files::limit::STATE) {
        Ok(text) => {
            let stored: StoredState = serde_json::from_str(&text)
                .map_err(|e| ReportError::Unreadable { file: state_file.clone(), problem: e.to_string() })?;
            learner
                .load(stored.learner)
                .map_err(|e| ReportError::Unreadable { file: state_file.clone(), problem: e.to_string() })?;
            missions_learned = stored.missions_completed;
            next = stored.last_mission + 1;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(ReportError::Unreadable { file: state_file, problem: e.to_string() }),
    }
    next = next.max(records.last().map_or(0, |r| r.mission) + 1);
    let last = flown.last().copied();
    let scale = last.map(|r| r.scale).unwrap_or_default();
    let estimates: Vec<Option<f64>> = (0..route.points.len()).map(|i| learner.estimate(i)).collect();
    learner.mission_begin(&MissionBrief { mission: next, scale }).map_err(|e| ReportError::Method(e.to_string()))?;
    let recent: Vec<&MissionRecord> = flown.iter().rev().take(RECENT).copied().collect();
    let mut points = Vec::with_capacity(route.points.len());
    for (i, wp) in route.points.iter().enumerate() {
        let would = learner.decide(i, route.timing.proc_t);
        let last_point = last.and_then(|r| r.points.get(i));
        learner.feedback(i, would, last_point.and_then(|p| p.event).unwrap_or(false));
        let seen: Vec<bool> = recent.iter().filter_map(|r| r.points.get(i).and_then(|p| p.event)).collect();
        points.push(PointLine {
            id: wp.id.clone(),
            lat: wp.lat,
            lon: wp.lon,
            estimate: estimates[i],
            would: words(would),
            events: seen.iter().filter(|&&e| e).count(),
            of: seen.len(),
            last: last_point.and_then(|p| p.decision).map(words),
        });
    }

    let missions: Vec<MissionLine> = records.iter().map(|r| mission_line(&route, config.flight, r)).collect();
    let saved_s = missions.iter().filter_map(|m| m.saved_s).sum();
    Ok(Report {
        plan: route.name.clone(),
        folder,
        method: method.name().to_string(),
        missions_learned,
        points,
        missions,
        saved_s,
        route,
    })
}

/// The mission log's records, in order; a last line cut short (a crash while writing it) is left out.
fn read_log(path: &Path) -> Result<Vec<MissionRecord>, ReportError> {
    let text = match crate::files::read_own_text(path, crate::files::limit::STATE) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(ReportError::Unreadable { file: path.to_path_buf(), problem: e.to_string() }),
    };
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut records = Vec::with_capacity(lines.len());
    for (n, line) in lines.iter().enumerate() {
        match serde_json::from_str::<MissionRecord>(line) {
            Ok(r) => records.push(r),
            Err(_) if n + 1 == lines.len() && !text.ends_with('\n') => {}
            Err(e) => {
                return Err(ReportError::Unreadable {
                    file: path.to_path_buf(),
                    problem: format!("line {}: {e}", n + 1),
                });
            }
        }
    }
    Ok(records)
}

/// The time staying at every point of `route` would have taken with the `events` found, under
/// `prediction` (the flight model calibrated as the mission was), s; `None` unless every point
/// has its outcome.
pub fn staying_s(route: &Route, prediction: &Prediction, points: &[crate::mission::PointRecord]) -> Option<f64> {
    let complete = points.len() == route.points.len() && points.iter().all(|p| p.decision.is_some());
    complete.then(|| {
        let events: Vec<bool> = points.iter().map(|p| p.event.unwrap_or(false)).collect();
        crate::time_model::predicted_mission_time(route, prediction, &vec![Decision::Stay; events.len()], &events)
    })
}

/// What the last mission flown to the end in the log at `path` saved against staying everywhere, s.
pub fn last_saved(path: &Path, route: &Route, flight: crate::flight::FlightModel) -> Option<f64> {
    let records = read_log(path).ok()?;
    let last = records.iter().rev().find(|r| !r.points.is_empty())?;
    mission_line(route, flight, last).saved_s
}

/// `12 s`, `4 min 05 s`, for a STATUSTEXT: what a mission saved (lost when negative).
pub fn saved_words(saved_s: f64) -> String {
    if saved_s < 0.0 { format!("lost {}", duration(-saved_s)) } else { format!("saved {}", duration(saved_s)) }
}

fn mission_line(route: &Route, flight: crate::flight::FlightModel, r: &MissionRecord) -> MissionLine {
    let decisions: Vec<Decision> = r.points.iter().filter_map(|p| p.decision).collect();
    let staying_s = staying_s(route, &Prediction { flight, scale: r.scale }, &r.points);
    let flown_s = r.mission_time_s;
    MissionLine {
        mission: r.mission,
        outcome: r.outcome,
        flown_s,
        staying_s,
        saved_s: staying_s.zip(flown_s).map(|(s, f)| s - f),
        stays: decisions.iter().filter(|d| !d.leaves()).count(),
        goes: decisions.iter().filter(|d| d.leaves()).count(),
        events: r.points.iter().filter(|p| p.event == Some(true)).count(),
        fly_backs: r.points.iter().filter(|p| p.returned).count(),
        payload_failures: r.points.iter().filter(|p| p.payload_error.is_some()).count(),
        finished_unix_s: r.finished_unix_s,
    }
}

/// A decision as the report says it: `stay`, `go`, `go 2.0 m/s`.
fn words(d: Decision) -> String {
    match d {
        Decision::Stay => "stay".into(),
        Decision::Go => "go".into(),
        Decision::GoSlow(v) => format!("go {:.1} m/s", v.m_s()),
    }
}

/// Seconds for people: `1 h 02 min`, `4 min 05 s`, `12.3 s`, signed.
fn duration(s: f64) -> String {
    // A difference of rounding noise is none: never "-0.0 s".
    let s = if s.abs() < 0.05 { 0.0 } else { s };
    let sign = if s < 0.0 { "-" } else { "" };
    let a = s.abs();
    if a < 59.95 {
        return format!("{sign}{a:.1} s");
    }
    // Rounded once, to the unit shown, so that 4 min 59.6 s is 5 min 00 s.
    if a < 3599.5 {
        let whole = a.round() as u64;
        return format!("{sign}{} min {:02} s", whole / 60, whole % 60);
    }
    let minutes = (a / 60.0).round() as u64;
    format!("{sign}{} h {:02} min", minutes / 60, minutes % 60)
}

impl Report {
    /// The text report: a summary line, the points, the missions (rounded, aligned).
    pub fn text(&self) -> String {
        use std::fmt::Write as _;
        let mut out = String::new();
        let flown: Vec<&MissionLine> = self.missions.iter().filter(|m| m.saved_s.is_some()).collect();
        let _ = writeln!(
            out,
            "plan {:?}, method {}: {} missions logged, {} learned from; saved {} over {} missions flown to the end ({})",
            self.plan,
            self.method,
            self.missions.len(),
            self.missions_learned,
            duration(self.saved_s),
            flown.len(),
            self.folder.display()
        );
        let _ = writeln!(out);
        let _ = writeln!(
            out,
            "{:<10} {:>8}  {:<12} {:>10}  {:<6}",
            "point",
            "estimate",
            "would now",
            format!("events/{RECENT}"),
            "last"
        );
        for p in &self.points {
            let estimate = p.estimate.map_or("-".to_string(), |e| format!("{e:.2}"));
            let _ = writeln!(
                out,
                "{:<10} {:>8}  {:<12} {:>10}  {:<6}",
                p.id,
                estimate,
                p.would,
                format!("{}/{}", p.events, p.of),
                p.last.as_deref().unwrap_or("-")
            );
        }
        let _ = writeln!(out);
        let _ = writeln!(
            out,
            "{:>7}  {:<12} {:>12} {:>12} {:>12}  {:>5} {:>4} {:>6} {:>9} {:>8}",
            "mission", "outcome", "flown", "staying", "saved", "stays", "goes", "events", "fly-backs", "failures"
        );
        for m in &self.missions {
            let t = |s: Option<f64>| s.map_or("-".to_string(), duration);
            let _ = writeln!(
                out,
                "{:>7}  {:<12} {:>12} {:>12} {:>12}  {:>5} {:>4} {:>6} {:>9} {:>8}",
                m.mission,
                outcome_words(m.outcome),
                t(m.flown_s),
                t(m.staying_s),
                t(m.saved_s),
                m.stays,
                m.goes,
                m.events,
                m.fly_backs,
                m.payload_failures
            );
        }
        out
    }

    /// The points as GeoJSON (RFC 7946): home, the path flown staying everywhere, and each point
    /// with its report, for QGIS, geojson.io or any web map.
    pub fn geojson(&self) -> serde_json::Value {
        use serde_json::json;
        let route = &self.route;
        let mut features = vec![json!({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [route.home.lon, route.home.lat]},
            "properties": {"id": "home"}
        })];
        let mut path = vec![[route.home.lon, route.home.lat]];
        path.extend(route.points.iter().map(|p| [p.lon, p.lat]));
        path.push([route.home.lon, route.home.lat]);
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": path},
            "properties": {"id": "path", "plan": self.plan}
        }));
        for (p, wp) in self.points.iter().zip(&route.points) {
            features.push(json!({
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [wp.lon, wp.lat, wp.alt]},
                "properties": {
                    "id": p.id,
                    "estimate": p.estimate,
                    "would": p.would,
                    "events": p.events,
                    "of": p.of,
                    "last": p.last,
                }
            }));
        }
        json!({"type": "FeatureCollection", "features": features})
    }
}

fn outcome_words(o: Outcome) -> &'static str {
    match o {
        Outcome::Learned => "learned",
        Outcome::NotLearned => "not learned",
        Outcome::Aborted => "aborted",
        Outcome::Interrupted => "interrupted",
    }
}

#[cfg(test)]
mod tests {
    use super::duration;

    #[test]
    fn durations_round_once_to_the_unit_shown() {
        let cases = [
            (0.02, "0.0 s"),
            (-0.03, "0.0 s"),
            (12.34, "12.3 s"),
            (-12.34, "-12.3 s"),
            (59.94, "59.9 s"),
            (59.96, "1 min 00 s"),
            (100.0, "1 min 40 s"),
            (299.6, "5 min 00 s"),
            (-245.0, "-4 min 05 s"),
            (3599.4, "59 min 59 s"),
            (3599.6, "1 h 00 min"),
            (3725.0, "1 h 02 min"),
            (7169.0, "1 h 59 min"),
            (7171.0, "2 h 00 min"),
        ];
        for (s, words) in cases {
            assert_eq!(duration(s), words, "{s} s");
        }
    }
}
