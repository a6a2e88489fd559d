//! What several integration tests share.

pub mod track;

use staygo_agent::decision::{Decision, DecisionError, DecisionMethod, MissionBrief};

/// Decides from a script, so a test chooses every decision, and remembers what it was told.
#[allow(dead_code)]
pub struct Scripted {
    pub decisions: Vec<Decision>,
    pub feedback: Vec<(usize, Decision, bool)>,
    pub ended: bool,
}

#[allow(dead_code)]
impl Scripted {
    pub fn new(decisions: Vec<Decision>) -> Self {
        Scripted { decisions, feedback: Vec::new(), ended: false }
    }
}

impl DecisionMethod for Scripted {
    fn name(&self) -> &'static str {
        "scripted"
    }
    fn mission_begin(&mut self, _: &MissionBrief) -> Result<(), DecisionError> {
        Ok(())
    }
    fn decide(&mut self, point: usize, _: f64) -> Decision {
        self.decisions[point]
    }
    fn feedback(&mut self, point: usize, d: Decision, e: bool) {
        self.feedback.push((point, d, e));
    }
    fn mission_end(&mut self) {
        self.ended = true;
    }
    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        Ok(serde_json::Value::Null)
    }
    fn load(&mut self, _: serde_json::Value) -> Result<(), DecisionError> {
        Ok(())
    }
}

/// The plan's folder under a state directory (beside the directory's lock file), if there is one.
#[allow(dead_code)]
pub fn plan_folder(state: &std::path::Path) -> Option<std::path::PathBuf> {
    std::fs::read_dir(state).ok()?.filter_map(Result::ok).map(|e| e.path()).find(|p| p.is_dir())
}

/// A JSON value read strictly: an object that names a key twice is an error (serde_json's own
/// `Value` keeps the last silently, which is how a log line's `message` was once lost).
#[allow(dead_code)]
pub struct StrictJson(pub serde_json::Value);

impl<'de> serde::Deserialize<'de> for StrictJson {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = StrictJson;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("JSON")
            }
            fn visit_bool<E>(self, v: bool) -> Result<StrictJson, E> {
                Ok(StrictJson(v.into()))
            }
            fn visit_i64<E>(self, v: i64) -> Result<StrictJson, E> {
                Ok(StrictJson(v.into()))
            }
            fn visit_u64<E>(self, v: u64) -> Result<StrictJson, E> {
                Ok(StrictJson(v.into()))
            }
            fn visit_f64<E>(self, v: f64) -> Result<StrictJson, E> {
                Ok(StrictJson(v.into()))
            }
            fn visit_str<E>(self, v: &str) -> Result<StrictJson, E> {
                Ok(StrictJson(v.into()))
            }
            fn visit_unit<E>(self) -> Result<StrictJson, E> {
                Ok(StrictJson(serde_json::Value::Null))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<StrictJson, A::Error> {
                let mut items = Vec::new();
                while let Some(StrictJson(v)) = seq.next_element()? {
                    items.push(v);
                }
                Ok(StrictJson(items.into()))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<StrictJson, A::Error> {
                let mut object = serde_json::Map::new();
                while let Some((key, StrictJson(value))) = map.next_entry::<String, StrictJson>()? {
                    if object.insert(key.clone(), value).is_some() {
                        return Err(serde::de::Error::custom(format!("the key {key:?} appears twice")));
                    }
                }
                Ok(StrictJson(object.into()))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// Checks every line a process wrote to stderr with `--log-format json`: each is one JSON object
/// with no key twice and a message, except the final `error: …` line of a failed run. Returns the
/// objects.
#[allow(dead_code)]
pub fn json_log_lines(stderr: &str) -> Vec<serde_json::Value> {
    let mut lines = Vec::new();
    for line in stderr.lines().filter(|l| !l.is_empty()) {
        if line.starts_with("error: ") {
            continue;
        }
        let StrictJson(v) = serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON log line ({e}): {line}"));
        assert!(v["fields"]["message"].is_string(), "a log line without its message: {line}");
        assert!(!line.contains('\u{1b}'), "a colour code in a JSON log line: {line}");
        lines.push(v);
    }
    lines
}

/// Runs `cmd` to its end with its output captured, killing it (and failing the test) after
/// `limit`. Output is read while the child runs, so a child that writes more than a pipe holds
/// (64 KiB) cannot block on it.
#[allow(dead_code)]
pub fn run_bounded(cmd: &mut std::process::Command, limit: std::time::Duration) -> std::process::Output {
    use std::process::Stdio;
    let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("the program starts");
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(out) => out.expect("the program's output"),
        Err(_) => {
            let _ = std::process::Command::new("kill").args(["-KILL", &pid.to_string()]).status();
            let out = rx.recv_timeout(std::time::Duration::from_secs(10)).ok().and_then(Result::ok);
            let stderr = out.map(|o| String::from_utf8_lossy(&o.stderr).into_owned()).unwrap_or_default();
            panic!("{cmd:?} did not finish within {limit:?}; killed. Its stderr:\n{stderr}");
        }
    }
}

/// The calibration file of the one autopilot a state directory has flown
/// (`vehicle-<flavour>-sys<id>[-<uid>].calibration.json`).
#[allow(dead_code)]
pub fn autopilot_calibration(state: &std::path::Path) -> std::path::PathBuf {
    let found: Vec<std::path::PathBuf> = std::fs::read_dir(state)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with("vehicle-") && n.ends_with(".calibration.json") && n != "vehicle-sim.calibration.json"
            })
        })
        .collect();
    assert_eq!(found.len(), 1, "one autopilot's calibration in {}: {found:?}", state.display());
    found[0].clone()
}

/// A Python with pymavlink (from PyPI), in a venv made once under `target/`. Made beside its place
/// and renamed into it, so that test binaries running at once do not make it twice into one folder.
#[allow(dead_code)]
pub fn pymavlink_python() -> std::path::PathBuf {
    use std::process::Command;
    let target = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target");
    let venv = target.join("pymavlink-venv");
    let python = venv.join("bin/python");
    if python.exists() {
        return python;
    }
    let making = target.join(format!("pymavlink-venv.{}", std::process::id()));
    let made = Command::new("python3").args(["-m", "venv"]).arg(&making).status().expect("python3 runs");
    assert!(made.success(), "python3 -m venv {} failed", making.display());
    let pip =
        Command::new(making.join("bin/pip")).args(["install", "--quiet", "pymavlink"]).status().expect("pip runs");
    assert!(pip.success(), "pip install pymavlink failed (PyPI is needed once, for the venv under target/)");
    // Another binary may have won the race: its venv is as good as ours.
    if std::fs::rename(&making, &venv).is_err() {
        let _ = std::fs::remove_dir_all(&making);
    }
    assert!(python.exists(), "no {}", python.display());
    python
}

/// Reads every `.tlog` named on the command line with pymavlink's own reader, as MAVProxy and
/// mavlogdump.py do, and prints, per file, the number of messages and of each type, and how many
/// had a good signature by the key in `STAYGO_KEY` (hex), as one JSON line.
const READ_TLOGS: &str = r#"
import json, os, sys
from pymavlink import mavutil
for path in sys.argv[1:]:
    log = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    if "STAYGO_KEY" in os.environ:
        log.setup_signing(bytes.fromhex(os.environ["STAYGO_KEY"]), sign_outgoing=False)
    types, signed, stamps = {}, 0, []
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            types["BAD_DATA"] = types.get("BAD_DATA", 0) + 1
            continue
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
        signed += int(bool(getattr(m, "_signed", False)))
        stamps.append(m._timestamp)
    print(json.dumps({"path": path, "count": sum(types.values()), "types": types, "signed": signed,
                      "first": stamps[0] if stamps else None, "last": stamps[-1] if stamps else None}))
"#;

/// What pymavlink reads in each of `files` (one JSON object per file: `count`, `types`, `signed`,
/// `first` and `last` time), checking signatures with `key_hex` if given.
#[allow(dead_code)]
pub fn pymavlink_reads_tlogs(
    python: &std::path::Path,
    files: &[std::path::PathBuf],
    key_hex: Option<&str>,
) -> Vec<serde_json::Value> {
    let mut read = std::process::Command::new(python);
    read.arg("-c").arg(READ_TLOGS).args(files);
    if let Some(key) = key_hex {
        read.env("STAYGO_KEY", key);
    }
    let out = read.output().expect("python runs");
    assert!(out.status.success(), "pymavlink: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}
