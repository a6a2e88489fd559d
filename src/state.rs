//! Persistent learned state and the mission log (SPEC §7), per (plan fingerprint, method).
//!
//! Layout under the state directory: `<plan name>-<fingerprint>/<method>.state.json` holds the
//! method's whole state and the number of missions completed; `<method>.missions.jsonl` gets one
//! JSON line per mission. The state file is replaced atomically (temp file, fsync, rename, fsync of
//! the directory), so a crash leaves either the old or the new state, never half of one. A state
//! file that cannot be read, or was written by an incompatible version, is renamed aside with a
//! warning and never overwritten.

use std::fs::{self, File, OpenOptions};
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::plan::Route;

/// Version of the state file's envelope (the method's own state carries its own version).
pub const SCHEMA: u32 = 1;

/// The state file's contents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredState {
    pub schema: u32,
    pub method: String,
    pub plan_name: String,
    pub plan_fingerprint: String,
    /// Missions flown to the end with this state; the next mission is number `missions_completed + 1`.
    pub missions_completed: u64,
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
}

fn io_err<'a>(path: &'a Path, action: &'static str) -> impl FnOnce(std::io::Error) -> StateError + 'a {
    move |source| StateError::Io { path: path.to_path_buf(), action, source }
}

/// The learned state and mission log of one method flying one plan.
#[derive(Debug, Clone)]
pub struct StateStore {
    dir: PathBuf,
    state_file: PathBuf,
    log_file: PathBuf,
    /// Present while a mission is being flown: found at start, it means the last run was killed.
    in_flight_file: PathBuf,
    method: String,
    plan_name: String,
    fingerprint: String,
}

/// Keeps file names portable: letters, digits, `-` and `_`; everything else becomes `_`.
fn file_name_part(s: &str) -> String {
    let cleaned: String =
        s.chars().take(48).map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    if cleaned.is_empty() { "plan".into() } else { cleaned }
}

impl StateStore {
    /// Opens (creating if needed) the store for `method` flying `route` under `state_dir`.
    pub fn open(state_dir: &Path, route: &Route, method: &str) -> Result<Self, StateError> {
        let fingerprint = route.fingerprint_hex();
        let dir = state_dir.join(format!("{}-{fingerprint}", file_name_part(&route.name)));
        fs::create_dir_all(&dir).map_err(io_err(&dir, "cannot create the state directory"))?;
        let method_part = file_name_part(method);
        Ok(StateStore {
            state_file: dir.join(format!("{method_part}.state.json")),
            log_file: dir.join(format!("{method_part}.missions.jsonl")),
            in_flight_file: dir.join(format!("{method_part}.in-flight.json")),
            dir,
            method: method.to_string(),
            plan_name: route.name.clone(),
            fingerprint,
        })
    }

    pub fn state_file(&self) -> &Path {
        &self.state_file
    }

    pub fn log_file(&self) -> &Path {
        &self.log_file
    }

    /// A state envelope for this store around a method's state.
    pub fn envelope(&self, missions_completed: u64, learner: serde_json::Value) -> StoredState {
        StoredState {
            schema: SCHEMA,
            method: self.method.clone(),
            plan_name: self.plan_name.clone(),
            plan_fingerprint: self.fingerprint.clone(),
            missions_completed,
            learner,
        }
    }

    /// Reads the state file; an unusable one is moved aside and reported in the result.
    pub fn load(&self) -> Result<Loaded, StateError> {
        let text = match fs::read_to_string(&self.state_file) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Loaded::Fresh),
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
                return self.move_aside(&format!("not UTF-8 text: {e}"));
            }
            Err(e) => return Err(io_err(&self.state_file, "cannot read")(e)),
        };
        let state: StoredState = match serde_json::from_str(&text) {
            Ok(s) => s,
            Err(e) => return self.move_aside(&format!("unreadable: {e}")),
        };
        let problem = if state.schema != SCHEMA {
            Some(format!("schema {} (this build reads {SCHEMA})", state.schema))
        } else if state.method != self.method {
            Some(format!("written by method {:?}", state.method))
        } else if state.plan_fingerprint != self.fingerprint {
            Some(format!("written for plan fingerprint {}", state.plan_fingerprint))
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
        let to = (1..)
            .map(|n| self.state_file.with_extension(format!("json.corrupt-{n}")))
            .find(|p| !p.exists())
            .unwrap_or_else(|| self.state_file.with_extension("json.corrupt"));
        fs::rename(&self.state_file, &to).map_err(io_err(&self.state_file, "cannot move the unusable state aside"))?;
        Ok(Loaded::MovedAside { to, reason: reason.to_string() })
    }

    /// Replaces the state file atomically.
    pub fn save(&self, state: &StoredState) -> Result<(), StateError> {
        // Streamed to the file: a DQN state with a full replay buffer is megabytes, and the daemon
        // should not hold a second copy of it as text (SPEC §10: 20 MB resident).
        self.write_atomically_with(&self.state_file, |w| {
            serde_json::to_writer_pretty(&mut *w, state).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        })
    }

    /// Writes `text` to `path` through a temporary file, fsync and rename (and fsync of the
    /// folder): after a crash the file is either the old one or the new one, never half of each.
    fn write_atomically(&self, path: &Path, text: &str) -> Result<(), StateError> {
        self.write_atomically_with(path, |w| w.write_all(text.as_bytes()))
    }

    /// [`StateStore::write_atomically`] for content written by `write`.
    fn write_atomically_with(
        &self,
        path: &Path,
        write: impl FnOnce(&mut std::io::BufWriter<File>) -> std::io::Result<()>,
    ) -> Result<(), StateError> {
        let tmp = path.with_extension("json.tmp");
        let f = File::create(&tmp).map_err(io_err(&tmp, "cannot create"))?;
        let mut w = std::io::BufWriter::new(f);
        write(&mut w).map_err(io_err(&tmp, "cannot write"))?;
        let f = w.into_inner().map_err(|e| io_err(&tmp, "cannot write")(e.into_error()))?;
        f.sync_all().map_err(io_err(&tmp, "cannot fsync"))?;
        drop(f);
        fs::rename(&tmp, path).map_err(io_err(path, "cannot replace"))?;
        sync_dir(&self.dir)
    }

    /// Notes that `mission` is being flown, until [`StateStore::landed`].
    pub fn taking_off(&self, mission: u64) -> Result<(), StateError> {
        let started = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let note = serde_json::json!({"mission": mission, "started_unix_s": started, "pid": std::process::id()});
        self.write_atomically(&self.in_flight_file, &format!("{note}\n"))
    }

    /// The mission is over (learned from or logged as aborted).
    pub fn landed(&self) -> Result<(), StateError> {
        match fs::remove_file(&self.in_flight_file) {
            Ok(()) => sync_dir(&self.dir),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io_err(&self.in_flight_file, "cannot remove")(e)),
        }
    }

    /// The mission a previous run was flying when it stopped without finishing it (killed, power
    /// lost): `Some(0)` if the note is unreadable. The note is left for [`StateStore::landed`].
    pub fn interrupted(&self) -> Option<u64> {
        let text = fs::read_to_string(&self.in_flight_file).ok()?;
        let note: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        Some(note["mission"].as_u64().unwrap_or(0))
    }

    /// The highest mission number in the mission log, if it has any: where numbering goes on when
    /// the learned state had to be moved aside (a line cut short by a crash is skipped).
    pub fn last_logged_mission(&self) -> Option<u64> {
        let text = fs::read_to_string(&self.log_file).ok()?;
        text.lines()
            .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
            .filter_map(|record| record["mission"].as_u64())
            .max()
    }

    /// Appends one record as a JSON line to the mission log, and flushes it to disk.
    pub fn append_log<T: Serialize>(&self, record: &T) -> Result<(), StateError> {
        let mut line = serde_json::to_string(record).unwrap_or_default();
        line.push('\n');
        let mut f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log_file)
            .map_err(io_err(&self.log_file, "cannot open"))?;
        f.write_all(line.as_bytes()).map_err(io_err(&self.log_file, "cannot append"))?;
        f.sync_data().map_err(io_err(&self.log_file, "cannot fsync"))
    }
}

/// Makes a rename durable: fsync the directory holding it (a no-op where directories cannot be
/// opened as files).
fn sync_dir(dir: &Path) -> Result<(), StateError> {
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

    #[test]
    fn the_in_flight_note_tells_an_interrupted_mission() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit").unwrap();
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
    fn saves_and_loads_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit").unwrap();
        assert_eq!(store.load().unwrap(), Loaded::Fresh);
        let state = store.envelope(3, serde_json::json!({"version": 1}));
        store.save(&state).unwrap();
        assert_eq!(store.load().unwrap(), Loaded::State(state));
        assert!(!store.state_file().with_extension("json.tmp").exists());
        assert!(store.state_file().parent().unwrap().file_name().unwrap().to_str().unwrap().starts_with("t_1-"));
    }

    #[test]
    fn a_truncated_file_is_moved_aside_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "2bit").unwrap();
        store.save(&store.envelope(3, serde_json::json!({"version": 1}))).unwrap();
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
        let store = StateStore::open(dir.path(), &route(), "2bit").unwrap();
        let mut state = store.envelope(1, serde_json::json!({}));
        state.method = "perceptron".into();
        store.save(&state).unwrap();
        assert!(matches!(store.load().unwrap(), Loaded::MovedAside { reason, .. } if reason.contains("perceptron")));
        state.method = "2bit".into();
        state.schema = 99;
        store.save(&state).unwrap();
        assert!(matches!(store.load().unwrap(), Loaded::MovedAside { reason, .. } if reason.contains("schema 99")));
    }

    #[test]
    fn the_log_gets_one_line_per_record() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "go").unwrap();
        store.append_log(&serde_json::json!({"mission": 1})).unwrap();
        store.append_log(&serde_json::json!({"mission": 2})).unwrap();
        let text = fs::read_to_string(store.log_file()).unwrap();
        assert_eq!(text, "{\"mission\":1}\n{\"mission\":2}\n");
    }

    #[test]
    fn the_last_logged_mission_skips_a_line_cut_short() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path(), &route(), "go").unwrap();
        assert_eq!(store.last_logged_mission(), None, "no log yet");
        for m in [4, 6, 5] {
            store.append_log(&serde_json::json!({"mission": m})).unwrap();
        }
        let mut text = fs::read_to_string(store.log_file()).unwrap();
        text.push_str("{\"mission\": 9");
        fs::write(store.log_file(), text).unwrap();
        assert_eq!(store.last_logged_mission(), Some(6));
    }
}
