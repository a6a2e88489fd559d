//! Scripted faults for the mock autopilot: what a real flight can throw at the agent, on cue.
//!
//! From a TOML file (`--faults FILE`) or flags. Times are seconds of *simulated* time after the
//! vehicle first armed, so a script means the same thing at any `--speedup`.
//!
//! ```toml
//! drop = 0.2                                   # fraction of packets lost, each way
//! [[heartbeat_stop]]                           # the autopilot goes silent
//! at_s = 30.0
//! duration_s = 5.0
//! [[deny]]                                     # answer a command with a failure
//! command = "MAV_CMD_NAV_TAKEOFF"
//! result = "DENIED"                            # DENIED, UNSUPPORTED, FAILED, TEMPORARILY_REJECTED, IN_PROGRESS
//! count = 1                                    # how many times (default 1)
//! [[ignore]]                                   # never answer a command
//! command = "MAV_CMD_DO_CHANGE_SPEED"
//! [[mode_change]]                              # the pilot switches mode
//! at_s = 40.0
//! mode = "LOITER"
//! [[disarm]]                                   # the vehicle disarms by itself (a motor failure)
//! at_s = 50.0
//! [[critical]]                                 # system status CRITICAL from then on
//! at_s = 60.0
//! junk = true                                  # hostile traffic: bad frames, other systems
//! second_autopilot = true                      # another vehicle's autopilot, heard first
//! [[lose_ack]]                                 # obey a command, but its ACK is lost
//! command = "MAV_CMD_NAV_TAKEOFF"
//! count = 1
//! [[gcs_hold]]                                 # a ground station presses Hold (pause)
//! at_s = 30.0
//! ```

use std::path::Path;

use mavlink::dialects::ardupilotmega::MavResult;
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::config::ConfigError;

/// The autopilot goes silent for a while.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeartbeatStop {
    pub at_s: f64,
    pub duration_s: f64,
}

/// A command answered with a failure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Denial {
    /// The command's MAVLink name, e.g. `MAV_CMD_COMPONENT_ARM_DISARM`.
    pub command: String,
    /// `DENIED`, `UNSUPPORTED`, `FAILED`, `TEMPORARILY_REJECTED` or `IN_PROGRESS`.
    pub result: String,
    #[serde(default = "one")]
    pub count: u32,
}

fn one() -> u32 {
    1
}

/// A command obeyed whose acknowledgement is lost on the way (the agent resends it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LostAck {
    pub command: String,
    #[serde(default = "one")]
    pub count: u32,
}

/// A command never answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ignore {
    pub command: String,
    /// How many sends are ignored; all of them if not given.
    #[serde(default)]
    pub count: Option<u32>,
}

/// A mode change nobody asked the agent about.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeChange {
    pub at_s: f64,
    pub mode: String,
}

/// Something that happens once, at a time after the first arming.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct At {
    pub at_s: f64,
}

/// Every scripted fault.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    pub drop: f64,
    pub heartbeat_stop: Vec<HeartbeatStop>,
    pub deny: Vec<Denial>,
    pub ignore: Vec<Ignore>,
    pub mode_change: Vec<ModeChange>,
    pub disarm: Vec<At>,
    pub critical: Vec<At>,
    pub lose_ack: Vec<LostAck>,
    /// A ground station's Hold: PX4 holds where it is (a reposition, no mode change), ArduPilot
    /// switches to BRAKE.
    pub gcs_hold: Vec<At>,
    /// Every heartbeat also sends hostile traffic: frames with a bad checksum, an unknown message
    /// id, heartbeats that are no multicopter's autopilot (a ground station and a fixed-wing
    /// autopilot of another system, an autopilot-looking heartbeat from another component of the
    /// vehicle, a camera), and plausible messages (acknowledgements, positions, an emergency) from
    /// another system and from another component of the vehicle.
    pub junk: bool,
    /// Another multicopter's autopilot on the link (system 42), its heartbeat sent just before
    /// each of the vehicle's: what a second vehicle, or a spoofer, on a shared radio looks like.
    pub second_autopilot: bool,
}

/// A fault names a command the mock never answers: it would never match (a typo, most often).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{name:?} is not a command the mock answers ({known})")]
pub struct UnknownCommand {
    pub name: String,
    /// The commands it answers, comma-separated.
    pub known: String,
}

/// A fault flag's value that cannot be used (clap shows it after the flag).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FlagError {
    #[error("{value:?}: expected {shape}")]
    Shape { value: String, shape: &'static str },
    /// One part of the value: `part` is not a `what` (a count, a number of seconds, a MAV_RESULT).
    #[error("{value:?}: {part:?} is not a {what}")]
    Part { value: String, part: String, what: &'static str },
    #[error("{value:?} is not a number of seconds")]
    Seconds { value: String },
    /// The command in a longer value.
    #[error("{value:?}: {command}")]
    CommandIn { value: String, command: UnknownCommand },
    /// The value is the command.
    #[error(transparent)]
    Command(#[from] UnknownCommand),
}

/// A command name a fault may name: one the mock answers (a typo would otherwise never match).
fn check_command(name: &str) -> Result<(), UnknownCommand> {
    if super::airframe::commands().any(|c| format!("{c:?}") == name) {
        return Ok(());
    }
    let names: Vec<String> = super::airframe::commands().map(|c| format!("{c:?}")).collect();
    Err(UnknownCommand { name: name.to_string(), known: names.join(", ") })
}

/// Parses a `MAV_RESULT_*` name, with or without its prefix: any answer the dialect defines but
/// `ACCEPTED`, which is no fault.
pub fn parse_result(name: &str) -> Option<MavResult> {
    use num_traits::FromPrimitive as _;
    let upper = name.trim().to_ascii_uppercase();
    let wanted = format!("MAV_RESULT_{}", upper.trim_start_matches("MAV_RESULT_"));
    // The dialect's values are small and dense: 0 (ACCEPTED) to 9 today.
    (1..=255u32).filter_map(MavResult::from_u32).find(|r| format!("{r:?}") == wanted)
}

impl Faults {
    /// Reads a faults file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::files::read_text(path, crate::files::limit::CONFIG)
            .map_err(|source| ConfigError::Io { file: path.into(), source })?;
        let invalid = |location: String, field: String, problem: String| ConfigError::Invalid {
            file: path.into(),
            location,
            field,
            problem,
        };
        let faults: Faults = crate::config::parse_toml(&text).map_err(|e| invalid(e.location, e.field, e.problem))?;
        faults.validate().map_err(|e| invalid(String::new(), e.path(), e.problem().to_string()))?;
        Ok(faults)
    }

    /// `--deny CMD:RESULT[:COUNT]`.
    pub fn parse_deny(s: &str) -> Result<Denial, FlagError> {
        let value = || s.to_string();
        let mut parts = s.split(':');
        let command = parts.next().unwrap_or_default().to_string();
        let result =
            parts.next().ok_or_else(|| FlagError::Shape { value: value(), shape: "CMD:RESULT[:COUNT]" })?.to_string();
        let count = match parts.next() {
            Some(c) => c.parse().map_err(|_| FlagError::Part { value: value(), part: c.into(), what: "count" })?,
            None => 1,
        };
        check_command(&command).map_err(|command| FlagError::CommandIn { value: value(), command })?;
        if parse_result(&result).is_none() {
            return Err(FlagError::Part { value: value(), part: result, what: "MAV_RESULT" });
        }
        Ok(Denial { command, result, count })
    }

    /// `--heartbeat-stop AT:DURATION`.
    pub fn parse_heartbeat_stop(s: &str) -> Result<HeartbeatStop, FlagError> {
        let (at, dur) =
            s.split_once(':').ok_or_else(|| FlagError::Shape { value: s.into(), shape: "AT:DURATION (seconds)" })?;
        Ok(HeartbeatStop { at_s: seconds_in(s, at)?, duration_s: seconds_in(s, dur)? })
    }

    /// `--mode-change AT:MODE`.
    pub fn parse_mode_change(s: &str) -> Result<ModeChange, FlagError> {
        let (at, mode) = s.split_once(':').ok_or_else(|| FlagError::Shape { value: s.into(), shape: "AT:MODE" })?;
        Ok(ModeChange { at_s: seconds_in(s, at)?, mode: mode.to_string() })
    }

    /// `--disarm-at AT` / `--critical-at AT`.
    pub fn parse_at(s: &str) -> Result<At, FlagError> {
        s.parse().map(|at_s| At { at_s }).map_err(|_| FlagError::Seconds { value: s.into() })
    }

    /// `--lose-ack CMD[:COUNT]`.
    pub fn parse_lose_ack(s: &str) -> Result<LostAck, FlagError> {
        let (command, count) = s.split_once(':').map_or((s, "1"), |(c, n)| (c, n));
        let count =
            count.parse().map_err(|_| FlagError::Part { value: s.into(), part: count.into(), what: "count" })?;
        check_command(command).map_err(|e| FlagError::CommandIn { value: s.into(), command: e })?;
        Ok(LostAck { command: command.to_string(), count })
    }

    /// `--ignore CMD`.
    /// `CMD` (every send ignored) or `CMD:COUNT` (the first COUNT sends).
    pub fn parse_ignore(s: &str) -> Result<Ignore, FlagError> {
        let (command, count) = match s.split_once(':') {
            Some((command, n)) => {
                let n = n.trim().parse::<u32>().map_err(|_| FlagError::Part {
                    value: s.to_string(),
                    part: n.to_string(),
                    what: "count",
                })?;
                (command, Some(n))
            }
            None => (s, None),
        };
        check_command(command)?;
        Ok(Ignore { command: command.to_string(), count })
    }

    /// Whether the system status is critical `t` seconds after arming.
    pub fn critical_at(&self, t: Option<f64>) -> bool {
        t.is_some_and(|t| self.critical.iter().any(|c| t >= c.at_s))
    }

    /// Whether the heartbeat is silenced `t` seconds after arming.
    pub fn silent_at(&self, t: Option<f64>) -> bool {
        t.is_some_and(|t| self.heartbeat_stop.iter().any(|h| t >= h.at_s && t < h.at_s + h.duration_s))
    }
}

/// `part` of flag value `value`, read as a number of seconds.
fn seconds_in(value: &str, part: &str) -> Result<f64, FlagError> {
    part.parse().map_err(|_| FlagError::Part { value: value.into(), part: part.into(), what: "number of seconds" })
}

/// A drop rate below 1, results the mock can answer with, commands it answers.
impl Validate for Faults {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        if !(0.0..1.0).contains(&self.drop) {
            return Err(FieldError::new("drop", format!("{} must be in 0..1", self.drop)));
        }
        let unknown = |list: &'static str, i: usize, e: UnknownCommand| {
            FieldError::new("command", e.to_string()).at_index(i).within(list)
        };
        for (i, d) in self.deny.iter().enumerate() {
            if parse_result(&d.result).is_none() {
                let problem =
                    format!("{:?} is not DENIED, UNSUPPORTED, FAILED, TEMPORARILY_REJECTED or IN_PROGRESS", d.result);
                return Err(FieldError::new("result", problem).at_index(i).within("deny"));
            }
            check_command(&d.command).map_err(|e| unknown("deny", i, e))?;
        }
        for (i, c) in self.ignore.iter().enumerate() {
            check_command(&c.command).map_err(|e| unknown("ignore", i, e))?;
        }
        for (i, c) in self.lose_ack.iter().enumerate() {
            check_command(&c.command).map_err(|e| unknown("lose_ack", i, e))?;
        }
        Ok(())
    }
}

/// What a command meets on its way into the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Never answered (`ignore`).
    Ignore,
    /// Answered with this failure, and not executed (`deny`).
    Deny(MavResult),
    /// Executed by the vehicle.
    Execute,
}

/// A scripted happening that is due.
#[derive(Debug, Clone, PartialEq)]
pub enum Scripted {
    /// The pilot switches to the mode named.
    ModeChange(String),
    /// A ground station presses Hold.
    GcsHold,
    /// The vehicle disarms by itself.
    Disarm,
}

/// Plays a [`Faults`] script: counts what a fault may do only so many times, fires timed faults
/// once, and draws the packet losses from a seeded generator.
#[derive(Debug)]
pub struct FaultPlayer {
    faults: Faults,
    deny_left: Vec<u32>,
    lose_left: Vec<u32>,
    /// Sends of each ignored command still to ignore (`None`: all).
    ignore_left: Vec<Option<u32>>,
    mode_changes_done: Vec<bool>,
    gcs_holds_done: Vec<bool>,
    disarms_done: Vec<bool>,
    rng: ChaCha8Rng,
}

impl FaultPlayer {
    pub fn new(faults: Faults, seed: u64) -> Self {
        FaultPlayer {
            deny_left: faults.deny.iter().map(|d| d.count).collect(),
            lose_left: faults.lose_ack.iter().map(|d| d.count).collect(),
            ignore_left: faults.ignore.iter().map(|i| i.count).collect(),
            mode_changes_done: vec![false; faults.mode_change.len()],
            gcs_holds_done: vec![false; faults.gcs_hold.len()],
            disarms_done: vec![false; faults.disarm.len()],
            rng: ChaCha8Rng::seed_from_u64(seed),
            faults,
        }
    }

    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Whether the next packet, either way, is lost.
    pub fn drops(&mut self) -> bool {
        self.faults.drop > 0.0 && self.rng.random::<f64>() < self.faults.drop
    }

    /// What happens to the command named `name` (`MAV_CMD_…`).
    pub fn command(&mut self, name: &str) -> Verdict {
        if let Some(i) = self.faults.ignore.iter().position(|i| i.command == name) {
            match &mut self.ignore_left[i] {
                None => return Verdict::Ignore,
                Some(left) if *left > 0 => {
                    *left -= 1;
                    return Verdict::Ignore;
                }
                Some(_) => {}
            }
        }
        let denied = self.faults.deny.iter().position(|d| d.command == name).filter(|&i| self.deny_left[i] > 0);
        match denied {
            Some(i) => {
                self.deny_left[i] -= 1;
                Verdict::Deny(parse_result(&self.faults.deny[i].result).unwrap_or(MavResult::MAV_RESULT_DENIED))
            }
            None => Verdict::Execute,
        }
    }

    /// Whether the acknowledgement of the command named `name` is lost.
    pub fn ack_lost(&mut self, name: &str) -> bool {
        let lost = self.faults.lose_ack.iter().position(|l| l.command == name).filter(|&i| self.lose_left[i] > 0);
        if let Some(i) = lost {
            self.lose_left[i] -= 1;
        }
        lost.is_some()
    }

    /// The timed faults due `since_armed` seconds after the first arming, each once, in script
    /// order: mode changes, then holds, then disarms.
    pub fn due(&mut self, since_armed: Option<f64>) -> Vec<Scripted> {
        let Some(since) = since_armed else { return Vec::new() };
        let mut due = Vec::new();
        for (change, done) in self.faults.mode_change.iter().zip(&mut self.mode_changes_done) {
            if !*done && since >= change.at_s {
                *done = true;
                due.push(Scripted::ModeChange(change.mode.clone()));
            }
        }
        for (hold, done) in self.faults.gcs_hold.iter().zip(&mut self.gcs_holds_done) {
            if !*done && since >= hold.at_s {
                *done = true;
                due.push(Scripted::GcsHold);
            }
        }
        for (disarm, done) in self.faults.disarm.iter().zip(&mut self.disarms_done) {
            if !*done && since >= disarm.at_s {
                *done = true;
                due.push(Scripted::Disarm);
            }
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_are_the_dialects_names_but_accepted() {
        assert_eq!(parse_result("DENIED"), Some(MavResult::MAV_RESULT_DENIED));
        assert_eq!(parse_result(" mav_result_temporarily_rejected"), Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED));
        assert_eq!(parse_result("IN_PROGRESS"), Some(MavResult::MAV_RESULT_IN_PROGRESS));
        assert_eq!(parse_result("CANCELLED"), Some(MavResult::MAV_RESULT_CANCELLED), "every answer the dialect has");
        assert_eq!(parse_result("ACCEPTED"), None, "no fault");
        assert_eq!(parse_result("NOPE"), None);
    }

    #[test]
    fn a_faults_file_parses() {
        let text = r#"
            drop = 0.2
            [[heartbeat_stop]]
            at_s = 30.0
            duration_s = 5.0
            [[deny]]
            command = "MAV_CMD_NAV_TAKEOFF"
            result = "DENIED"
            [[mode_change]]
            at_s = 40.0
            mode = "LOITER"
        "#;
        let f: Faults = toml::from_str(text).unwrap();
        assert!(f.validate().is_ok());
        assert_eq!(f.deny[0].count, 1);
        assert!(f.silent_at(Some(32.0)) && !f.silent_at(Some(36.0)) && !f.silent_at(None));
    }

    #[test]
    fn flags_parse_and_bad_ones_say_why() {
        assert_eq!(Faults::parse_deny("MAV_CMD_NAV_TAKEOFF:FAILED:2").unwrap().count, 2);
        assert!(Faults::parse_deny("MAV_CMD_NAV_TAKEOFF").is_err());
        assert_eq!(Faults::parse_heartbeat_stop("10:3").unwrap(), HeartbeatStop { at_s: 10.0, duration_s: 3.0 });
        assert!(Faults::parse_mode_change("x:LOITER").is_err());
        let bad = Faults {
            deny: vec![Denial { command: "MAV_CMD_X".into(), result: "NOPE".into(), count: 1 }],
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().starts_with("deny[0].result"));
        let refused = |e: FlagError| e.to_string();
        assert!(
            refused(Faults::parse_deny("MAV_CMD_BOGUS:DENIED").unwrap_err()).contains("not a command the mock answers")
        );
        assert_eq!(
            refused(Faults::parse_deny("MAV_CMD_NAV_LAND:MAYBE").unwrap_err()),
            "\"MAV_CMD_NAV_LAND:MAYBE\": \"MAYBE\" is not a MAV_RESULT"
        );
        assert_eq!(refused(Faults::parse_deny("X").unwrap_err()), "\"X\": expected CMD:RESULT[:COUNT]");
        assert_eq!(refused(Faults::parse_at("soon").unwrap_err()), "\"soon\" is not a number of seconds");
        assert_eq!(
            refused(Faults::parse_heartbeat_stop("10:x").unwrap_err()),
            "\"10:x\": \"x\" is not a number of seconds"
        );
        assert!(
            refused(Faults::parse_lose_ack("MAV_CMD_X:1").unwrap_err())
                .starts_with("\"MAV_CMD_X:1\": \"MAV_CMD_X\" is not a command")
        );
        assert!(refused(Faults::parse_ignore("MAV_CMD_X").unwrap_err()).starts_with("\"MAV_CMD_X\" is not a command"));
        assert!(Faults::parse_ignore("MAV_CMD_NAV_TAKEOF").is_err());
        assert!(Faults::parse_ignore("MAV_CMD_DO_CHANGE_SPEED").is_ok());
    }

    fn load_err(text: &str) -> String {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("faults.toml");
        std::fs::write(&path, text).unwrap();
        let e = Faults::load(&path).unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        e[path.display().to_string().len()..].to_string()
    }

    #[test]
    fn a_bad_faults_file_names_the_line_the_key_and_the_problem() {
        assert!(load_err("drop = \"x\"\n").starts_with(": line 1: drop: invalid type: string \"x\", expected f64"));
        assert_eq!(
            load_err("[[deny]]\ncommand = \"MAV_CMD_BOGUS\"\nresult = \"DENIED\"\n").split(" (").next().unwrap(),
            ": deny[0].command: \"MAV_CMD_BOGUS\" is not a command the mock answers"
        );
        assert!(load_err("[[ignore]]\ncommand = \"NAV_LAND\"\n").starts_with(": ignore[0].command: \"NAV_LAND\""));
        assert!(load_err("[[deny]]\ncommand = \"MAV_CMD_NAV_LAND\"\nresult = \"NO\"\n").contains("or IN_PROGRESS"));
        assert!(load_err("[[disarm]]\nat = 3.0\n").starts_with(": line 2: disarm[0].at: unknown field `at`"));
    }

    #[test]
    fn an_ignore_with_a_count_ignores_only_the_first_sends() {
        let once = Faults::parse_ignore("MAV_CMD_DO_REPOSITION:1").unwrap();
        assert_eq!(once.count, Some(1));
        assert_eq!(Faults::parse_ignore("MAV_CMD_DO_REPOSITION").unwrap().count, None);
        assert!(Faults::parse_ignore("MAV_CMD_DO_REPOSITION:x").is_err());
        let mut player = FaultPlayer::new(Faults { ignore: vec![once], ..Default::default() }, 1);
        assert_eq!(player.command("MAV_CMD_DO_REPOSITION"), Verdict::Ignore);
        assert_eq!(player.command("MAV_CMD_DO_REPOSITION"), Verdict::Execute);
    }

    #[test]
    fn the_player_denies_and_loses_only_as_often_as_scripted_and_fires_timed_faults_once() {
        let faults = Faults {
            deny: vec![Denial { command: "MAV_CMD_NAV_TAKEOFF".into(), result: "FAILED".into(), count: 2 }],
            ignore: vec![Ignore { command: "MAV_CMD_NAV_LAND".into(), count: None }],
            lose_ack: vec![LostAck { command: "MAV_CMD_DO_SET_MODE".into(), count: 1 }],
            mode_change: vec![ModeChange { at_s: 5.0, mode: "LOITER".into() }],
            gcs_hold: vec![At { at_s: 7.0 }],
            disarm: vec![At { at_s: 5.0 }],
            ..Default::default()
        };
        let mut player = FaultPlayer::new(faults, 1);
        let takeoff = "MAV_CMD_NAV_TAKEOFF";
        assert_eq!(player.command(takeoff), Verdict::Deny(MavResult::MAV_RESULT_FAILED));
        assert_eq!(player.command(takeoff), Verdict::Deny(MavResult::MAV_RESULT_FAILED));
        assert_eq!(player.command(takeoff), Verdict::Execute, "denied twice, then obeyed");
        assert_eq!(player.command("MAV_CMD_NAV_LAND"), Verdict::Ignore);
        assert_eq!(player.command("MAV_CMD_NAV_LAND"), Verdict::Ignore, "ignored for good");
        assert!(player.ack_lost("MAV_CMD_DO_SET_MODE"));
        assert!(!player.ack_lost("MAV_CMD_DO_SET_MODE"));
        assert!(!player.ack_lost(takeoff));
        assert!(player.due(None).is_empty(), "nothing before the first arming");
        assert!(player.due(Some(4.9)).is_empty());
        assert_eq!(player.due(Some(6.0)), vec![Scripted::ModeChange("LOITER".into()), Scripted::Disarm]);
        assert_eq!(player.due(Some(8.0)), vec![Scripted::GcsHold]);
        assert!(player.due(Some(100.0)).is_empty(), "each once");
    }

    #[test]
    fn packet_losses_are_seeded_and_near_the_fraction_asked() {
        let lossy = Faults { drop: 0.2, ..Default::default() };
        let draws = |seed| {
            let mut p = FaultPlayer::new(lossy.clone(), seed);
            (0..10_000).map(|_| p.drops()).collect::<Vec<bool>>()
        };
        assert_eq!(draws(3), draws(3));
        let lost = draws(3).iter().filter(|&&d| d).count();
        assert!((1800..2200).contains(&lost), "{lost} of 10000");
        let mut clean = FaultPlayer::new(Faults::default(), 3);
        assert!((0..1000).all(|_| !clean.drops()));
    }
}
