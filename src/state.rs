//! Persistent learned state and the mission log (docs/state.md), per (plan fingerprint, method), kept so
//! that the two can never disagree, whatever instant the process dies at.
//!
//! Layout under the state directory: `staygo.lock` (held by the agent for its whole life) and, per
//! plan, `<plan name>-<fingerprint>/` with, per method:
//! - `<method>.missions.jsonl`: one JSON line per mission, numbers strictly increasing. It is the
//!   write-ahead log: a mission learned from is appended (and fsynced) *before* the state.
//! - `<method>.state.json`: the method's whole state, the number of missions learned from and the
//!   number of the last one; replaced atomically (temp file, fsync, rename, fsync of the folder).
//! - `<method>.in-flight.json`: present while a mission is flown.
//!
//! and, for the vehicle whatever it flies, `vehicle.calibration.json`: its flight-time calibration
//! (docs/calibration.md), replaced atomically after each mission flown to the end, before the
//! mission is logged (what was measured was flown, whether learned from or not).
//!
//! At start, [`StateStore::reconcile_log`] repairs what a crash can leave: a record cut short is
//! removed; a mission logged as learned but missing from the state is learned again from its
//! record (the methods are deterministic given their state and the outcomes); a mission in flight
//! that never reached the log is logged as interrupted. So every mission learned from is in the log
//! exactly once, and the state is the log's learned missions folded into the method.
//!
//! A state file that cannot be read, or was written by an incompatible version, is renamed aside
//! with a warning and never overwritten.

use std::fs::{self, File, OpenOptions};
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::calibration::{Calibration, LegTime, TimeScale};
use crate::files;
use crate::mission::{FlightRecord, MAX_MISSION, PointRecord, Progress};
use crate::plan::Route;

/// The copy of the plan in its state folder.
pub const PLAN_FILE: &str = "plan.json";

/// Version of the state file's envelope (the method's own state carries its own version).
/// Version 1 had no `last_mission`: mission numbers were then the count of missions learned.
pub const SCHEMA: u32 = 2;

/// The state file's contents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredState {
    pub schema: u32,
    pub method: String,
    pub plan_name: String,
    pub plan_fingerprint: String,
    /// Missions learned from with this state.
    pub missions_completed: u64,
    /// The number of the last mission learned from (0: none): the key that ties the state to its
    /// record in the mission log.
    #[serde(default)]
    pub last_mission: u64,
    /// The method's own state ([`crate::decision::DecisionMethod::save`]).
    pub learner: serde_json::Value,
}

/// What was found in the state directory.
#[derive(Debug, Clone, PartialEq)]
pub enum Loaded {
    /// No state yet: a fresh start.
    Fresh,
    State(StoredState),
    /// A state file was unusable and was renamed to `to`; a fresh start.
    MovedAside {
        to: PathBuf,
        reason: String,
    },
}

/// A state directory problem the agent cannot work around.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("{path}: {action}: {source}")]
    Io { path: PathBuf, action: &'static str, source: std::io::Error },
    /// Another agent holds the state directory.
    #[error(
        "{dir}: in use by another staygo-agent{}: one agent per state directory (stop it, or give this one another --state-dir)",
        .pid.map(|p| format!(" (PID {p})")).unwrap_or_default()
    )]
    Locked { dir: PathBuf, pid: Option<u32> },
    /// A file is there and readable, but what it holds cannot be used.
    #[error("{path}: {problem}")]
    Unusable { path: PathBuf, problem: String },
}

fn io_err<'a>(path: &'a Path, action: &'static str) -> impl FnOnce(std::io::Error) -> StateError + 'a {
    move |source| StateError::Io { path: path.to_path_buf(), action, source }
}

/// What became of a mission, as its log record says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Flown to the end and learned from: the state holds it.
    Learned,
    /// Flown to the end, not learned from (the learner diverged): the state is the one before.
    NotLearned,
    /// Given up (a failure, a takeover, a stop request): nothing learned.
    Aborted,
    /// The agent stopped during the mission (killed, crashed, power lost); found at the next start.
    Interrupted,
}

/// One line of the mission log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissionRecord {
    pub mission: u64,
    pub method: String,
    pub outcome: Outcome,
    /// Whether the state holds this mission: `outcome == learned`, for readers of the log.
    pub learned: bool,
    /// The number of the last mission the state had learned from when this one started: a learned
    /// record can be learned again only into that state.
    pub state_before: u64,
    /// From arming to disarmed on the ground, seconds, for a mission flown to the end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mission_time_s: Option<f64>,
    /// The mission time the calibrated flight model predicted for what was decided and found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_time_s: Option<f64>,
    /// The calibration the decisions used (docs/calibration.md): learning the record again uses it.
    #[serde(default, skip_serializing_if = "TimeScale::is_identity")]
    pub scale: TimeScale,
    /// What happened at each point, for a mission flown to the end.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub points: Vec<PointRecord>,
    /// Each leg and fly-back timed: predicted and measured.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub legs: Vec<LegTime>,
    /// The flights, when the battery made the mission more than one (docs/battery.md).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flights: Vec<FlightRecord>,
    /// Why the mission was not learned from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub plan: String,
    pub plan_fingerprint: String,
    /// Wall-clock end of the mission, seconds since the Unix epoch.
    pub finished_unix_s: u64,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// The end of the mission log, as far as reconciliation needs it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogTail {
    /// The highest mission number in the log's last readable record.
    pub last_mission: Option<u64>,
    /// That record, when it is a learned one this build can read.
    pub last_learned: Option<MissionRecord>,
    /// Bytes of a last record cut short (a crash while appending), removed from the file.
    pub removed_bytes: u64,
}

/// The step of a save at which a test asks the process to die (see [`crash_point`]).
///
/// `STAYGO_CRASH_AT=<step>[#<n>]` kills the agent with SIGKILL right after the `n`-th time (the
/// first by default) it passes `<step>`, the way `kill -9` or a power cut would at that instant.
/// It is how `tests/crash.rs` proves that no instant loses a mission; nothing else sets it.
pub fn crash_point(step: &str) {
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicU32, Ordering};
    static AT: OnceLock<Option<(String, u32)>> = OnceLock::new();
    static HITS: AtomicU32 = AtomicU32::new(0);
    let at = AT.get_or_init(|| {
        let v = std::env::var("STAYGO_CRASH_AT").ok()?;
        let (name, n) = v.split_once('#').map_or((v.as_str(), 1), |(s, n)| (s, n.parse().unwrap_or(1)));
        Some((name.to_string(), n))
    });
    if let Some((name, n)) = at
        && name == step
        && HITS.fetch_add(1, Ordering::SeqCst) + 1 == *n
    {
        let _ = nix::sys::signal::kill(nix::unistd::getpid(), nix::sys::signal::Signal::SIGKILL);
    }
}

/// The advisory lock on a state directory, held for the agent's whole life and released by the
/// kernel however the process ends (`kill -9` included).
#[derive(Debug)]
pub struct DirLock {
    _dir: File,
}

impl DirLock {
    /// Locks `state_dir` (creating it), or says which process holds it. The lock is on the
    /// directory itself, which cannot be deleted from under a running agent the way a lock file
    /// can (issue 26, item 13: a deleted `staygo.lock` let a second agent in); `staygo.lock` only
    /// says who holds it.
    pub fn acquire(state_dir: &Path) -> Result<DirLock, StateError> {
        fs::create_dir_all(state_dir).map_err(io_err(state_dir, "cannot create the state directory"))?;
        if fs::symlink_metadata(state_dir).is_ok_and(|m| m.file_type().is_symlink()) {
            tracing::info!(dir = %state_dir.display(), "the state directory is a symbolic link: its target is used");
        }
        let dir = File::open(state_dir).map_err(io_err(state_dir, "cannot open the state directory"))?;
        let path = state_dir.join("staygo.lock");
        match dir.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                let pid = files::read_own_text(&path, 64).ok().and_then(|t| t.trim().parse().ok());
                return Err(StateError::Locked { dir: state_dir.to_path_buf(), pid });
            }
            Err(fs::TryLockError::Error(e)) => return Err(io_err(state_dir, "cannot lock")(e)),
        }
        // Ours now: say who holds it, for the next one to report.
        let mut file = files::open_own(&path, OpenOptions::new().write(true).create(true).truncate(true))
            .map_err(io_err(&path, "cannot write the lock file"))?;
        writeln!(file, "{}", std::process::id()).map_err(io_err(&path, "cannot write"))?;
        Ok(DirLock { _dir: dir })
    }
}

/// The learned state and mission log of one method flying one plan.
#[derive(Debug, Clone)]
pub struct StateStore {
    dir: PathBuf,
    state_file: PathBuf,
    log_file: PathBuf,
    /// Present while a mission is being flown: found at start, it means the last run stopped.
    in_flight_file: PathBuf,
    /// The vehicle's calibration, shared by every plan and method.
    calibration_file: PathBuf,
    /// Present between two flights of a mission (docs/battery.md).
    progress_file: PathBuf,
    method: String,
    plan_name: String,
    fingerprint: String,
}

/// Where an unusable `file.json` is moved: `file.json.corrupt-<n>`, the first free `n`.
fn aside(path: &Path) -> PathBuf {
    (1..)
        .map(|n| path.with_extension(format!("json.corrupt-{n}")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| path.with_extension("json.corrupt"))
}

/// Keeps file names portable: letters, digits, `-` and `_`; everything else becomes `_`.
pub fn file_name_part(s: &str) -> String {
    let cleaned: String =
        s.chars().take(48).map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    if cleaned.is_empty() { "plan".into() } else { cleaned }
}

/// The simulated vehicle's key: its calibration is never an autopilot's.
pub const SIMULATOR: &str = "sim";

/// The key of a vehicle's calibration (docs/calibration.md#one-per-vehicle): the autopilot family,
/// its system id, and the unique id of its board (AUTOPILOT_VERSION's `uid`) where it gives one:
/// `px4-sys1-0123456789abcdef`, `ardupilot-sys1`.
pub fn vehicle_key(flavour: &str, system: u8, uid: Option<u64>) -> String {
    match uid.filter(|u| *u != 0) {
        Some(uid) => format!("{flavour}-sys{system}-{uid:016x}"),
        None => format!("{flavour}-sys{system}"),
    }
}

/// `<state-dir>/vehicle-<key>.calibration.json`: the calibration of vehicle `vehicle`.
pub fn calibration_file(state_dir: &Path, vehicle: &str) -> PathBuf {
    state_dir.join(format!("vehicle-{}.calibration.json", file_name_part(vehicle)))
}

/// Reads vehicle `vehicle`'s calibration without changing anything (`staygo-agent check`): a fresh
/// one if there is none; an unusable one is an error naming the file.
pub fn read_calibration(state_dir: &Path, vehicle: &str) -> Result<Calibration, StateError> {
    let path = calibration_file(state_dir, vehicle);
    let unusable = |problem: String| StateError::Unusable { path: path.clone(), problem };
    match files::read_own_text(&path, files::limit::STATE) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Calibration::new()),
        Err(e) => Err(StateError::Io { path: path.clone(), action: "cannot read", source: e }),
        Ok(text) => {
            let c: Calibration = serde_json::from_str(&text).map_err(|e| unusable(format!("unreadable: {e}")))?;
            c.check().map_err(|e| unusable(e.to_string()))?;
            Ok(c)
        }
    }
}

/// The calibration file of before calibrations were kept per vehicle: it mixed the simulator's
/// flights with the autopilots'.
pub const UNKEYED_CALIBRATION: &str = "vehicle.calibration.json";

/// The in-flight note: which mission, since when, by which process.
#[derive(Debug, Serialize, Deserialize)]
struct InFlight {
    mission: u64,
    /// Which flight of the mission (docs/battery.md): 1 unless the battery made it several.
    #[serde(default = "first_flight")]
    flight: usize,
    #[serde(default)]
    started_unix_s: u64,
    #[serde(default)]
    pid: u32,
    /// Why the mission's record could not be written, when that is how it ended.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    unrecorded: Option<String>,
}

fn first_flight() -> usize {
    1
}

/// The in-flight note's size on disk: padded with spaces, so that it can later be overwritten in
/// place — on a full disk, where writing a new file is what fails.
const NOTE_BYTES: usize = 1024;

/// `note` as JSON, padded to [`NOTE_BYTES`] (a reason that would not fit is cut).
fn padded(note: &InFlight) -> Vec<u8> {
    let mut text = serde_json::to_string(note).unwrap_or_default();
    if text.len() >= NOTE_BYTES {
        let mut shorter = InFlight { unrecorded: None, ..*note };
        if let Some(reason) = &note.unrecorded {
            let room = NOTE_BYTES.saturating_sub(200);
            shorter.unrecorded = Some(reason.chars().take(room / 4).collect());
        }
        text = serde_json::to_string(&shorter).unwrap_or_default();
    }
    let mut bytes = text.into_bytes();
    bytes.resize(NOTE_BYTES - 1, b' ');
    bytes.push(b'\n');
    bytes
}

/// The folder `route`'s state is kept in under `state_dir`, if it was flown there:
/// `<plan name>-<fingerprint>`, or the folder of another name with the same fingerprint (the same
/// survey renamed keeps its state), the first by name.
pub fn plan_folder(state_dir: &Path, route: &Route) -> Option<PathBuf> {
    let fingerprint = route.fingerprint_hex();
    let named = state_dir.join(format!("{}-{fingerprint}", file_name_part(&route.name)));
    if named.is_dir() {
        return Some(named);
    }
    let suffix = format!("-{fingerprint}");
    let mut found: Vec<PathBuf> = fs::read_dir(state_dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_str().is_some_and(|n| n.ends_with(&suffix)))
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .map(|e| e.path())
        .collect();
    found.sort();
    let dir = found.into_iter().next()?;
    tracing::info!(folder = %dir.display(), "the plan was flown under another name: its learned state is kept there");
    Some(dir)
}

impl StateStore {
    /// Opens (creating if needed) the store for `method` flying `route` under `state_dir`, with the
    /// calibration of `vehicle` ([`vehicle_key`]).
    pub fn open(state_dir: &Path, route: &Route, method: &str, vehicle: &str) -> Result<Self, StateError> {
        let fingerprint = route.fingerprint_hex();
        let dir = plan_folder(state_dir, route)
            .unwrap_or_else(|| state_dir.join(format!("{}-{fingerprint}", file_name_part(&route.name))));
        if fs::symlink_metadata(&dir).is_ok_and(|m| m.file_type().is_symlink()) {
            let link = std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "a symbolic link: the agent's own files are never reached through one (remove the link)",
            );
            return Err(io_err(&dir, "cannot use the plan's folder")(link));
        }
        fs::create_dir_all(&dir).map_err(io_err(&dir, "cannot create the state directory"))?;
        let method_part = file_name_part(method);
        let store = StateStore {
            state_file: dir.join(format!("{method_part}.state.json")),
            log_file: dir.join(format!("{method_part}.missions.jsonl")),
            in_flight_file: dir.join(format!("{method_part}.in-flight.json")),
            calibration_file: calibration_file(state_dir, vehicle),
            progress_file: dir.join(format!("{method_part}.progress.json")),
            dir,
            method: method.to_string(),
            plan_name: route.name.clone(),
            fingerprint,
        };
        store.keep_plan(route);
        Ok(store)
    }

    /// The plan's folder's `plan.json`: the plan flown, home included, written once, so that
    /// `report` can read a mission that came from an autopilot. A failure is said, not fatal.
    fn keep_plan(&self, route: &Route) {
        let path = self.dir.join(PLAN_FILE);
        if path.exists() {
            return;
        }
        let written = self.write_atomically_with("plan", &path, |w| {
            serde_json::to_writer_pretty(&mut *w, &route.plan_file()).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        });
        if let Err(e) = written {
            tracing::warn!("{e}; report needs the plan file given to it");
        }
    }

    /// The plan's folder's name: `<plan name>-<fingerprint>`, of the name it was first flown under.
    pub fn plan_folder_name(&self) -> String {
        self.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    }

    pub fn state_file(&self) -> &Path {
        &self.state_file
    }

    pub fn log_file(&self) -> &Path {
        &self.log_file
    }

    pub fn in_flight_file(&self) -> &Path {
        &self.in_flight_file
    }

    pub fn calibration_file(&self) -> &Path {
        &self.calibration_file
    }

    /// Reads the vehicle's calibration: a fresh one if there is none yet, or if the file is unusable
    /// (then renamed aside, with a warning: it is measurements, relearnt in a few missions).
    pub fn load_calibration(&self) -> Result<Calibration, StateError> {
        let path = &self.calibration_file;
        let problem = match files::read_own_text(path, files::limit::STATE) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Calibration::new()),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::InvalidData | std::io::ErrorKind::FileTooLarge) => {
                e.to_string()
            }
            Err(e) => return Err(io_err(path, "cannot read")(e)),
            Ok(text) => match serde_json::from_str::<Calibration>(&text) {
                Err(e) => format!("unreadable: {e}"),
                Ok(c) => match c.check() {
                    Ok(()) => return Ok(c),
                    Err(e) => e.to_string(),
                },
            },
        };
        let to = aside(path);
        fs::rename(path, &to).map_err(io_err(path, "cannot move the unusable calibration aside"))?;
        tracing::warn!(
            calibration = %path.display(), moved_to = %to.display(), reason = %crate::one_line(&problem),
            "unusable flight-time calibration moved aside: the flight model is calibrated afresh"
        );
        Ok(Calibration::new())
    }

    /// Replaces the vehicle's calibration atomically.
    pub fn save_calibration(&self, calibration: &Calibration) -> Result<(), StateError> {
        self.write_atomically_with("calibration", &self.calibration_file, |w| {
            serde_json::to_writer(&mut *w, calibration).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        })
    }

    pub fn method(&self) -> &str {
        &self.method
    }

    pub fn plan_name(&self) -> &str {
        &self.plan_name
    }

    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// A state envelope for this store around a method's state.
    pub fn envelope(&self, missions_completed: u64, last_mission: u64, learner: serde_json::Value) -> StoredState {
        StoredState {
            schema: SCHEMA,
            method: self.method.clone(),
            plan_name: self.plan_name.clone(),
            plan_fingerprint: self.fingerprint.clone(),
            missions_completed,
            last_mission,
            learner,
        }
    }

    /// Reads the state file; an unusable one is moved aside and reported in the result.
    pub fn load(&self) -> Result<Loaded, StateError> {
        let text = match files::read_own_text(&self.state_file, files::limit::STATE) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Loaded::Fresh),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::InvalidData | std::io::ErrorKind::FileTooLarge) => {
                return self.move_aside(&e.to_string());
            }
            Err(e) => return Err(io_err(&self.state_file, "cannot read")(e)),
        };
        let mut state: StoredState = match serde_json::from_str(&text) {
            Ok(s) => s,
            Err(e) => return self.move_aside(&format!("unreadable: {e}")),
        };
        if state.schema == 1 {
            // Before mission numbers went on past aborted missions, they counted learned ones.
            state.last_mission = state.missions_completed;
        }
        let problem = if !matches!(state.schema, 1 | SCHEMA) {
            Some(format!("schema {} (this build reads 1 and {SCHEMA})", state.schema))
        } else if state.method != self.method {
            Some(format!("written by method {:?}", state.method))
        } else if state.plan_fingerprint != self.fingerprint {
            Some(format!("written for plan fingerprint {}", state.plan_fingerprint))
        } else if state.last_mission > MAX_MISSION || state.missions_completed > state.last_mission {
            Some(format!(
                "missions_completed {} and last_mission {}: at most {MAX_MISSION}, and no more missions learned than flown",
                state.missions_completed, state.last_mission
            ))
        } else {
            None
        };
        match problem {
            Some(p) => self.move_aside(&format!("incompatible: {p}")),
            None => Ok(Loaded::State(state)),
        }
    }

    /// Renames the state file to `<name>.corrupt-<n>` (the first free `n`) and says where.
    pub fn move_aside(&self, reason: &str) -> Result<Loaded, StateError> {
        let to = aside(&self.state_file);
        fs::rename(&self.state_file, &to).map_err(io_err(&self.state_file, "cannot move the unusable state aside"))?;
        Ok(Loaded::MovedAside { to, reason: reason.to_string() })
    }

    /// Replaces the state file atomically.
    pub fn save(&self, state: &StoredState) -> Result<(), StateError> {
        // Streamed to the file: a DQN state with a full replay buffer is megabytes, and the daemon
        // should not hold a second copy of it as text (docs/results.md#memory-and-cpu: 20 MB resident).
        self.write_atomically_with("state", &self.state_file, |w| {
            serde_json::to_writer_pretty(&mut *w, state).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        })
    }

    fn write_atomically_with(
        &self,
        what: &str,
        path: &Path,
        write: impl FnOnce(&mut std::io::BufWriter<File>) -> std::io::Result<()>,
    ) -> Result<(), StateError> {
        write_atomically(path.parent().unwrap_or(&self.dir), path, what, write)
    }

    /// Notes that `mission` is being flown, until [`StateStore::landed`].
    pub fn taking_off(&self, mission: u64) -> Result<(), StateError> {
        self.taking_off_for(mission, 1)
    }

    /// Notes that flight `flight` of `mission` is being flown, until [`StateStore::landed`].
    pub fn taking_off_for(&self, mission: u64, flight: usize) -> Result<(), StateError> {
        let note = InFlight { mission, flight, started_unix_s: unix_now(), pid: std::process::id(), unrecorded: None };
        self.write_atomically_with("note", &self.in_flight_file, |w| w.write_all(&padded(&note)))
    }

    /// Adds to the in-flight note why the mission could not be recorded, overwriting the note in
    /// place (no new file, no new block: this works on a full disk). Best effort: if even that
    /// fails, the next start still finds the note and logs the mission as interrupted.
    pub fn note_unrecorded(&self, reason: &str) {
        let Ok(text) = files::read_own_text(&self.in_flight_file, files::limit::NOTE) else { return };
        let Ok(mut note) = serde_json::from_str::<InFlight>(&text) else { return };
        note.unrecorded =
            Some(format!("flown, but its record could not be written ({reason}); nothing was learned from it"));
        let written = files::open_own(&self.in_flight_file, OpenOptions::new().write(true)).and_then(|mut f| {
            f.write_all(&padded(&note))?;
            f.sync_data()
        });
        if let Err(e) = written {
            tracing::warn!(note = %self.in_flight_file.display(), error = %e, "cannot note why the mission is unrecorded");
        }
    }

    /// What [`StateStore::note_unrecorded`] noted, if anything.
    pub fn unrecorded_reason(&self) -> Option<String> {
        let text = files::read_own_text(&self.in_flight_file, files::limit::NOTE).ok()?;
        serde_json::from_str::<InFlight>(&text).ok()?.unrecorded
    }

    /// The mission is over and recorded in the log: the in-flight note goes.
    pub fn landed(&self) -> Result<(), StateError> {
        match fs::remove_file(&self.in_flight_file) {
            Ok(()) => {
                crash_point("note.remove");
                sync_dir(&self.dir)?;
                crash_point("note.remove-dir-fsync");
                Ok(())
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io_err(&self.in_flight_file, "cannot remove")(e)),
        }
    }

    /// The mission a previous run was flying when it stopped before recording it (killed, power
    /// lost): `Some(0)` if the note is unreadable. The note is left for [`StateStore::landed`].
    pub fn interrupted(&self) -> Option<u64> {
        let text = match files::read_own_text(&self.in_flight_file, files::limit::NOTE) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(_) => return Some(0),
        };
        Some(serde_json::from_str::<InFlight>(&text).map_or(0, |n| n.mission.min(MAX_MISSION)))
    }

    /// The flight of the mission the in-flight note is about (1 if it does not say).
    pub fn interrupted_flight(&self) -> usize {
        let text = files::read_own_text(&self.in_flight_file, files::limit::NOTE).unwrap_or_default();
        serde_json::from_str::<InFlight>(&text).map_or(1, |n| n.flight)
    }

    pub fn progress_file(&self) -> &Path {
        &self.progress_file
    }

    /// The mission between two flights, if one is (docs/battery.md). An unusable file is renamed
    /// aside with a warning: that mission is then given up, and nothing was learned from it.
    pub fn load_progress(&self) -> Result<Option<Progress>, StateError> {
        let path = &self.progress_file;
        let problem = match files::read_own_text(path, files::limit::STATE) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::InvalidData | std::io::ErrorKind::FileTooLarge) => {
                e.to_string()
            }
            Err(e) => return Err(io_err(path, "cannot read")(e)),
            Ok(text) => match serde_json::from_str::<Progress>(&text) {
                Ok(p) => return Ok(Some(p)),
                Err(e) => format!("unreadable: {e}"),
            },
        };
        let to = aside(path);
        fs::rename(path, &to).map_err(io_err(path, "cannot move the unusable progress aside"))?;
        tracing::warn!(
            progress = %path.display(), moved_to = %to.display(), reason = %crate::one_line(&problem),
            "unusable progress of a mission between flights moved aside: that mission is given up"
        );
        Ok(None)
    }

    /// Keeps a mission's progress between two flights, atomically.
    pub fn save_progress(&self, progress: &Progress) -> Result<(), StateError> {
        self.write_atomically_with("progress", &self.progress_file, |w| {
            serde_json::to_writer(&mut *w, progress).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        })
    }

    /// The mission is over (or given up): its progress goes.
    pub fn remove_progress(&self) -> Result<(), StateError> {
        match fs::remove_file(&self.progress_file) {
            Ok(()) => sync_dir(&self.dir),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io_err(&self.progress_file, "cannot remove")(e)),
        }
    }

    /// Reads the end of the mission log, removing a last record cut short by a crash (which can
    /// only be the mission being recorded when the agent died). Only the tail is read: a log of a
    /// year of missions is tens of megabytes.
    pub fn reconcile_log(&self) -> Result<LogTail, StateError> {
        let mut file = match files::open_own(&self.log_file, OpenOptions::new().read(true).write(true)) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(LogTail::default()),
            Err(e) => return Err(io_err(&self.log_file, "cannot open")(e)),
        };
        let meta = file.metadata().map_err(io_err(&self.log_file, "cannot read"))?;
        if !meta.is_file() {
            return Err(StateError::Io {
                path: self.log_file.clone(),
                action: "cannot read",
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a regular file"),
            });
        }
        let mut lines = ReverseLines::new(&mut file, meta.len()).map_err(io_err(&self.log_file, "cannot read"))?;
        let mut tail = LogTail::default();
        if lines.partial > 0 {
            tail.removed_bytes = lines.partial;
            let keep = meta.len() - lines.partial;
            drop(lines);
            file.set_len(keep).map_err(io_err(&self.log_file, "cannot truncate"))?;
            file.sync_all().map_err(io_err(&self.log_file, "cannot fsync"))?;
            lines = ReverseLines::new(&mut file, keep).map_err(io_err(&self.log_file, "cannot read"))?;
        }
        // The last record that reads as one; a few garbled lines (a disk fault) are looked past.
        for _ in 0..64 {
            let Some(line) = lines.next_line().map_err(io_err(&self.log_file, "cannot read"))? else { break };
            let Ok(value) = serde_json::from_slice::<serde_json::Value>(&line) else { continue };
            let Some(mission) = value.get("mission").and_then(serde_json::Value::as_u64) else { continue };
            tail.last_mission = Some(mission.min(MAX_MISSION));
            tail.last_learned =
                serde_json::from_value::<MissionRecord>(value).ok().filter(|r| r.outcome == Outcome::Learned);
            break;
        }
        Ok(tail)
    }

    /// Appends one record as a JSON line to the mission log and fsyncs it: the write-ahead record
    /// of a mission learned from, or the record of one that was not. A failed append is undone
    /// (the file cut back), so a full disk leaves no record cut short behind.
    pub fn append_log(&self, record: &MissionRecord) -> Result<(), StateError> {
        let mut line = serde_json::to_vec(record).map_err(|e| io_err(&self.log_file, "cannot encode")(e.into()))?;
        line.push(b'\n');
        let mut f = files::open_own(&self.log_file, OpenOptions::new().create(true).append(true))
            .map_err(io_err(&self.log_file, "cannot open"))?;
        crash_point("log.open");
        let before = f.metadata().map_err(io_err(&self.log_file, "cannot read"))?.len();
        let (first, second) = line.split_at(line.len() / 2);
        let written = f.write_all(first).and_then(|()| {
            crash_point("log.write-half");
            f.write_all(second)
        });
        if let Err(e) = written {
            let _ = f.set_len(before);
            return Err(io_err(&self.log_file, "cannot append")(e));
        }
        crash_point("log.write");
        f.sync_data().map_err(io_err(&self.log_file, "cannot fsync"))?;
        crash_point("log.fsync");
        Ok(())
    }
}

/// Writes a file in `dir` through a temporary file, fsync and rename (and fsync of the folder):
/// after a crash the file is either the old one or the new one, never half of each. `what` names
/// the crash points of the steps.
pub(crate) fn write_atomically(
    dir: &Path,
    path: &Path,
    what: &str,
    write: impl FnOnce(&mut std::io::BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), StateError> {
    let tmp = path.with_extension("json.tmp");
    // Made afresh, never through a link: one left by a crash (or planted) is removed first, and
    // the new one must not exist (O_EXCL) — a link made in between is refused, not followed.
    match fs::remove_file(&tmp) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io_err(&tmp, "cannot remove")(e)),
        _ => {}
    }
    let f = files::open_own(&tmp, OpenOptions::new().write(true).create_new(true))
        .map_err(io_err(&tmp, "cannot create"))?;
    crash_point(&format!("{what}.tmp-create"));
    let mut w = std::io::BufWriter::new(f);
    write(&mut w).map_err(io_err(&tmp, "cannot write"))?;
    let f = w.into_inner().map_err(|e| io_err(&tmp, "cannot write")(e.into_error()))?;
    crash_point(&format!("{what}.tmp-write"));
    f.sync_all().map_err(io_err(&tmp, "cannot fsync"))?;
    crash_point(&format!("{what}.tmp-fsync"));
    drop(f);
    fs::rename(&tmp, path).map_err(io_err(path, "cannot replace"))?;
    crash_point(&format!("{what}.rename"));
    sync_dir(dir)?;
    crash_point(&format!("{what}.dir-fsync"));
    Ok(())
}

/// Reads a file's lines backwards from `end`, in chunks: the last lines of a long file without
/// reading the rest. `partial` is the length of a last line without its newline. Linear in what it
/// reads and bounded in memory, however long a line (issue 26, item 15: a 32 MiB tail without a
/// newline took 18.8 s, each chunk copying all the ones after it).
struct ReverseLines<'a> {
    file: &'a mut File,
    /// Bytes before `buf` not read yet.
    pos: u64,
    /// Read, not yet returned, the start of the file side first.
    buf: Vec<u8>,
    partial: u64,
    /// Bytes read so far (the tests hold it to the file's length).
    #[cfg(test)]
    read: u64,
}

impl<'a> ReverseLines<'a> {
    const CHUNK: u64 = 64 * 1024;
    /// The longest line returned whole, bytes; a longer one comes back empty (a garbled record,
    /// looked past), not held in memory.
    const LINE_MAX: usize = 64 << 20;

    fn new(file: &'a mut File, end: u64) -> std::io::Result<Self> {
        let mut lines = ReverseLines {
            file,
            pos: end,
            buf: Vec::new(),
            partial: 0,
            #[cfg(test)]
            read: 0,
        };
        // Back to the last newline, keeping nothing of what follows it: it was never finished.
        while lines.pos > 0 {
            let chunk = lines.read_chunk()?;
            if let Some(nl) = chunk.iter().rposition(|&b| b == b'\n') {
                lines.partial = end - (lines.pos + nl as u64 + 1);
                lines.buf = chunk[..nl].to_vec();
                return Ok(lines);
            }
        }
        lines.partial = end;
        Ok(lines)
    }

    /// Reads the chunk before `pos` (moving `pos` back), and returns it.
    fn read_chunk(&mut self) -> std::io::Result<Vec<u8>> {
        let n = Self::CHUNK.min(self.pos);
        self.pos -= n;
        let mut chunk = vec![0u8; n as usize];
        self.file.seek(SeekFrom::Start(self.pos))?;
        self.file.read_exact(&mut chunk)?;
        #[cfg(test)]
        {
            self.read += n;
        }
        Ok(chunk)
    }

    /// The line before the ones returned so far, without its newline; `None` at the start.
    fn next_line(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        // The line's parts, the end of the line first; joined once.
        let mut parts: Vec<Vec<u8>> = Vec::new();
        let (mut len, mut too_long, mut any) = (0usize, false, false);
        loop {
            if let Some(nl) = self.buf.iter().rposition(|&b| b == b'\n') {
                let part = self.buf.split_off(nl + 1);
                self.buf.truncate(nl);
                parts.push(part);
                break;
            }
            if self.pos == 0 {
                if self.buf.is_empty() && !any {
                    return Ok(None);
                }
                parts.push(std::mem::take(&mut self.buf));
                break;
            }
            let part = std::mem::take(&mut self.buf);
            any = true;
            len += part.len();
            if len > Self::LINE_MAX {
                too_long = true;
            } else {
                parts.push(part);
            }
            self.buf = self.read_chunk()?;
        }
        if too_long {
            return Ok(Some(Vec::new()));
        }
        parts.reverse();
        Ok(Some(parts.concat()))
    }
}

/// Makes a rename durable: fsync the directory holding it (a no-op where directories cannot be
/// opened as files).
pub(crate) fn sync_dir(dir: &Path) -> Result<(), StateError> {
    match File::open(dir) {
        Ok(d) => d.sync_all().map_err(io_err(dir, "cannot fsync")),
        Err(_) => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan;

    fn route() -> Route {
        let text = r#"{"name": "t 1", "home": {"lat": 52.0, "lon": 5.0}, "altitude": 20,
            "points": [{"lat": 52.0005, "lon": 5.0}]}"#;
        plan::parse(Path::new("p"), text).unwrap().route(None).unwrap()
    }

    fn record(store: &StateStore, mission: u64, outcome: Outcome) -> MissionRecord {
        MissionRecord {
            mission,
            method: store.method.clone(),
            outcome,
            learned: outcome == Outcome::Learned,
            state_before: mission - 1,
            mission_time_s: Some(100.0),
            predicted_time_s: None,
            scale: TimeScale::default(),
            points: Vec::new(),
            legs: Vec::new(),
            flights: Vec::new(),
            reason: None,
            plan: store.plan_name.clone(),
            plan_fingerprint: store.fingerprint.clone(),
            finished_unix_s: 0,
        }
    }

    #[test]
    fn the_in_flight_note_tells_an_interrupted_mission() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        assert_eq!(store.interrupted(), None);
        store.taking_off(7).unwrap();
        assert_eq!(store.interrupted(), Some(7));
        store.landed().unwrap();
        assert_eq!(store.interrupted(), None);
        store.landed().unwrap();
        std::fs::write(&store.in_flight_file, "{garbage").unwrap();
        assert_eq!(store.interrupted(), Some(0), "an unreadable note still means interrupted");
    }

    #[test]
    fn a_renamed_plan_keeps_its_state() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        store.save(&store.envelope(1, 1, serde_json::json!({"version": 1}))).unwrap();
        let mut renamed = route();
        renamed.name = "the same survey".into();
        let again = StateStore::open(dir.path(), &renamed, "2bit", SIMULATOR).unwrap();
        assert_eq!(again.state_file(), store.state_file(), "found by its fingerprint");
        assert!(matches!(again.load().unwrap(), Loaded::State(_)));
        let text = r#"{"name": "t 1", "home": {"lat": 52.0, "lon": 5.0}, "altitude": 20,
            "points": [{"lat": 52.0006, "lon": 5.0}]}"#;
        let moved = plan::parse(Path::new("p"), text).unwrap().route(None).unwrap();
        let other = StateStore::open(dir.path(), &moved, "2bit", SIMULATOR).unwrap();
        assert_ne!(other.state_file(), store.state_file(), "a moved point is another plan");
    }

    #[test]
    fn saves_and_loads_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        assert_eq!(store.load().unwrap(), Loaded::Fresh);
        let state = store.envelope(3, 5, serde_json::json!({"version": 1}));
        store.save(&state).unwrap();
        assert_eq!(store.load().unwrap(), Loaded::State(state));
        assert!(!store.state_file().with_extension("json.tmp").exists());
        assert!(store.state_file().parent().unwrap().file_name().unwrap().to_str().unwrap().starts_with("t_1-"));
    }

    #[test]
    fn a_schema_1_state_numbered_its_missions_by_the_count_learned() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        let mut state = store.envelope(4, 0, serde_json::json!({"version": 1}));
        state.schema = 1;
        let mut text = serde_json::to_value(&state).unwrap();
        text.as_object_mut().unwrap().remove("last_mission");
        std::fs::write(store.state_file(), text.to_string()).unwrap();
        let Loaded::State(loaded) = store.load().unwrap() else { panic!("not loaded") };
        assert_eq!((loaded.missions_completed, loaded.last_mission), (4, 4));
    }

    #[test]
    fn out_of_range_mission_counts_are_moved_aside() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        for (completed, last) in [(u64::MAX, u64::MAX), (0, MAX_MISSION + 1), (5, 4)] {
            store.save(&store.envelope(completed, last, serde_json::json!({"version": 1}))).unwrap();
            let loaded = store.load().unwrap();
            assert!(
                matches!(&loaded, Loaded::MovedAside { reason, .. } if reason.contains("at most 1000000000")),
                "{completed} {last}: {loaded:?}"
            );
        }
    }

    #[test]
    fn a_truncated_file_is_moved_aside_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        store.save(&store.envelope(3, 3, serde_json::json!({"version": 1}))).unwrap();
        let text = fs::read_to_string(store.state_file()).unwrap();
        fs::write(store.state_file(), &text[..text.len() / 2]).unwrap();
        let Loaded::MovedAside { to, reason } = store.load().unwrap() else { panic!("not moved aside") };
        assert!(reason.starts_with("unreadable"), "{reason}");
        assert_eq!(fs::read_to_string(&to).unwrap(), text[..text.len() / 2]);
        assert_eq!(store.load().unwrap(), Loaded::Fresh);
        // A second bad file goes beside the first, not over it.
        fs::write(store.state_file(), "{").unwrap();
        let Loaded::MovedAside { to: second, .. } = store.load().unwrap() else { panic!("not moved aside") };
        assert_ne!(second, to);
        assert!(to.exists() && second.exists());
    }

    #[test]
    fn another_methods_or_schemas_state_is_incompatible() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        let mut state = store.envelope(1, 1, serde_json::json!({}));
        state.method = "perceptron".into();
        store.save(&state).unwrap();
        assert!(matches!(store.load().unwrap(), Loaded::MovedAside { reason, .. } if reason.contains("perceptron")));
        state.method = "2bit".into();
        state.schema = 99;
        store.save(&state).unwrap();
        assert!(matches!(store.load().unwrap(), Loaded::MovedAside { reason, .. } if reason.contains("schema 99")));
    }

    #[test]
    fn the_log_gets_one_line_per_record_and_its_tail_is_the_last() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "go", SIMULATOR).unwrap();
        assert_eq!(store.reconcile_log().unwrap(), LogTail::default(), "no log yet");
        store.append_log(&record(&store, 1, Outcome::Learned)).unwrap();
        store.append_log(&record(&store, 2, Outcome::Aborted)).unwrap();
        let text = fs::read_to_string(store.log_file()).unwrap();
        assert_eq!(text.lines().count(), 2);
        let back: MissionRecord = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(back, record(&store, 1, Outcome::Learned));
        let tail = store.reconcile_log().unwrap();
        assert_eq!((tail.last_mission, tail.last_learned, tail.removed_bytes), (Some(2), None, 0));
        store.append_log(&record(&store, 3, Outcome::Learned)).unwrap();
        assert_eq!(store.reconcile_log().unwrap().last_learned, Some(record(&store, 3, Outcome::Learned)));
    }

    #[test]
    fn a_record_cut_short_is_removed_and_the_one_before_is_the_tail() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "go", SIMULATOR).unwrap();
        for m in [4, 6] {
            store.append_log(&record(&store, m, Outcome::Learned)).unwrap();
        }
        let whole = fs::read_to_string(store.log_file()).unwrap();
        fs::write(store.log_file(), format!("{whole}{{\"mission\": 9, \"meth")).unwrap();
        let tail = store.reconcile_log().unwrap();
        assert_eq!((tail.last_mission, tail.removed_bytes), (Some(6), 20));
        assert_eq!(fs::read_to_string(store.log_file()).unwrap(), whole, "cut back to the last whole record");
        // A log whose only record was cut short.
        fs::write(store.log_file(), "{\"missi").unwrap();
        let tail = store.reconcile_log().unwrap();
        assert_eq!((tail.last_mission, tail.removed_bytes), (None, 7));
        assert_eq!(fs::read(store.log_file()).unwrap(), b"");
    }

    /// A long last line without its newline (a record cut short, or garbage) is read once, not
    /// once per chunk, and dropped; lines longer than a chunk come back whole.
    #[test]
    fn a_long_unterminated_tail_is_read_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log");
        let long_line = "x".repeat(200_000);
        let tail = "y".repeat(4 << 20);
        fs::write(&path, format!("first\n{long_line}\n{tail}")).unwrap();
        let mut file = File::open(&path).unwrap();
        let len = file.metadata().unwrap().len();
        let mut lines = ReverseLines::new(&mut file, len).unwrap();
        assert_eq!(lines.partial, tail.len() as u64);
        assert!(lines.read <= len + ReverseLines::CHUNK, "read {} bytes of {len}", lines.read);
        assert_eq!(lines.next_line().unwrap().unwrap().len(), long_line.len());
        assert_eq!(lines.next_line().unwrap().unwrap(), b"first");
        assert_eq!(lines.next_line().unwrap(), None);
        assert!(lines.read <= len + 2 * ReverseLines::CHUNK, "read {} bytes of {len}", lines.read);
    }

    #[test]
    fn the_tail_of_a_long_log_is_found_across_chunks_and_past_garbled_lines() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "go", SIMULATOR).unwrap();
        let mut text = String::new();
        for m in 1..=3000 {
            text.push_str(&serde_json::to_string(&record(&store, m, Outcome::Learned)).unwrap());
            text.push('\n');
        }
        text.push_str("not json\n{\"no mission\": 1}\n");
        fs::write(store.log_file(), &text).unwrap();
        assert!(text.len() as u64 > 4 * ReverseLines::CHUNK);
        let tail = store.reconcile_log().unwrap();
        assert_eq!(tail.last_mission, Some(3000));
        assert_eq!(tail.last_learned.map(|r| r.mission), Some(3000));
    }

    /// A symbolic link planted in the state directory, in place of one of the agent's own files, is
    /// refused with one line or replaced as a link, and its target is never written (issue 26, item
    /// 12: six such cases truncated or overwrote their targets).
    #[test]
    fn links_planted_in_the_state_directory_are_never_followed() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        store.save(&store.envelope(1, 1, serde_json::json!({"version": 1}))).unwrap();
        let state = dir.path().join("state");
        std::fs::create_dir(&state).unwrap();
        let store_in = StateStore::open(&state, &route(), "2bit", SIMULATOR).unwrap();
        let link = |to: &Path| {
            let _ = fs::remove_file(to);
            fs::write(&victim, "precious").unwrap();
            std::os::unix::fs::symlink(&victim, to).unwrap();
        };
        let untouched = || assert_eq!(fs::read_to_string(&victim).unwrap(), "precious");
        // The lock file.
        link(&state.join("staygo.lock"));
        let e = DirLock::acquire(&state).unwrap_err().to_string();
        assert!(e.contains("staygo.lock: cannot write the lock file: a symbolic link"), "{e}");
        untouched();
        fs::remove_file(state.join("staygo.lock")).unwrap();
        // The mission log, appended to and reconciled.
        link(store_in.log_file());
        assert!(
            store_in
                .append_log(&record(&store_in, 1, Outcome::Learned))
                .unwrap_err()
                .to_string()
                .contains("a symbolic link")
        );
        assert!(store_in.reconcile_log().unwrap_err().to_string().contains("a symbolic link"));
        untouched();
        fs::remove_file(store_in.log_file()).unwrap();
        // The temporary file of an atomic write: the link is removed, the write goes on.
        for tmp in
            [store_in.state_file().with_extension("json.tmp"), store_in.calibration_file().with_extension("json.tmp")]
        {
            link(&tmp);
            store_in.save(&store_in.envelope(1, 1, serde_json::json!({"version": 1}))).unwrap();
            store_in.save_calibration(&Calibration::new()).unwrap();
            untouched();
        }
        // The state file itself, and the in-flight note.
        link(store_in.state_file());
        assert!(store_in.load().unwrap_err().to_string().contains("a symbolic link"));
        untouched();
        link(store_in.in_flight_file());
        store_in.note_unrecorded("disk full");
        untouched();
        let _ = store;
    }

    /// The lock is the directory's: deleting `staygo.lock` under a running agent lets no second one
    /// in (issue 26, item 13).
    #[test]
    fn deleting_the_lock_file_lets_no_second_agent_in() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path()).unwrap();
        fs::remove_file(dir.path().join("staygo.lock")).unwrap();
        assert!(matches!(DirLock::acquire(dir.path()), Err(StateError::Locked { .. })));
        drop(first);
        assert!(DirLock::acquire(dir.path()).is_ok());
    }

    #[test]
    fn one_agent_per_state_directory() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path()).unwrap();
        let second = DirLock::acquire(dir.path()).unwrap_err();
        assert_eq!(
            second.to_string(),
            format!(
                "{}: in use by another staygo-agent (PID {}): one agent per state directory (stop it, or give this one another --state-dir)",
                dir.path().display(),
                std::process::id()
            )
        );
        drop(first);
        assert!(DirLock::acquire(dir.path()).is_ok(), "released with its holder");
    }

    #[test]
    fn the_calibration_is_the_vehicles_and_an_unusable_one_is_moved_aside() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit", SIMULATOR).unwrap();
        assert_eq!(store.load_calibration().unwrap(), Calibration::new());
        let mut c = Calibration::new();
        c.legs = [1.4, 1.5].into();
        c.flights = 1;
        store.save_calibration(&c).unwrap();
        assert_eq!(store.calibration_file(), dir.path().join("vehicle-sim.calibration.json"));
        // Another method (and another plan) of the same vehicle reads it.
        let other = StateStore::open(dir.path(), &route(), "perceptron", SIMULATOR).unwrap();
        assert_eq!(other.load_calibration().unwrap(), c);
        for bad in [
            "{\"schema\": 1, \"flights\": 1, \"legs\": [1.4",
            r#"{"schema": 1, "flights": 1, "legs": [9.0], "fly_backs": []}"#,
        ] {
            fs::write(store.calibration_file(), bad).unwrap();
            assert_eq!(store.load_calibration().unwrap(), Calibration::new(), "{bad}");
            assert!(!store.calibration_file().exists());
        }
        assert!(dir.path().join("vehicle-sim.calibration.json.corrupt-1").exists());
        assert!(dir.path().join("vehicle-sim.calibration.json.corrupt-2").exists());
        // Another vehicle's is its own.
        let px4 = StateStore::open(dir.path(), &route(), "2bit", &vehicle_key("px4", 1, Some(0xabc))).unwrap();
        assert_eq!(px4.calibration_file(), dir.path().join("vehicle-px4-sys1-0000000000000abc.calibration.json"));
        assert_eq!(vehicle_key("ardupilot", 3, Some(0)), "ardupilot-sys3", "a uid of 0 is none");
    }
}
