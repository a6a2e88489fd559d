//! The agent's configuration file (TOML; `config/staygo.toml` documents every key).
//!
//! Every section and key is optional and defaults to the value in `config/staygo.toml`; unknown keys
//! are rejected, so a typo cannot silently fall back to a default. Command-line flags override the
//! file. Errors name the file, the line, the key and the problem on one line.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::battery::BatteryParams;
use crate::calibration::CalibrationParams;
use crate::check::{FieldError, Validate};
use crate::decision::{Method, MethodParams};
use crate::flight::FlightModel;
use crate::payload::command::PayloadConfig;
use crate::vehicle::mavlink::MavlinkConfig;
use crate::vehicle::sim::SimFlight;

/// The whole configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub agent: AgentConfig,
    pub flight: FlightModel,
    pub sim: SimConfig,
    pub mavlink: MavlinkConfig,
    pub payload: PayloadConfig,
    pub methods: MethodParams,
    pub calibration: CalibrationParams,
    pub battery: BatteryParams,
    pub log: LogConfig,
}

/// `[agent]`: what to fly and where to keep what is learned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// Decision method (docs/methods.md#the-methods).
    pub method: Method,
    /// Missions to fly in one run; 0 = until stopped.
    pub missions: u64,
    /// Where learned state and mission logs live.
    pub state_dir: PathBuf,
    /// The plan to fly (`--mission`): a plan file, or `autopilot` (the mission uploaded to the
    /// vehicle, docs/daemon.md#the-mission-from-the-autopilot).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mission: Option<PathBuf>,
}

impl AgentConfig {
    /// Missions to fly: `Some(n)`, or `None` for "until stopped".
    pub fn mission_count(&self) -> Option<u64> {
        (self.missions > 0).then_some(self.missions)
    }
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig { method: Method::Perceptron, missions: 1, state_dir: PathBuf::from("staygo-state"), mission: None }
    }
}

/// `[sim]`: the simulated payload's events.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Seed of the event draws.
    pub seed: u64,
    /// Event probability at every point, unless `prob_map` or `events` is set.
    pub event_prob: f64,
    /// JSON file with one probability per point of interest, in route order.
    pub prob_map: Option<PathBuf>,
    /// Event trace (CSV) to replay instead of drawing events.
    pub events: Option<PathBuf>,
    /// How the simulated vehicle flies, if not as `[flight]` (docs/calibration.md).
    pub vehicle: SimFlight,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig { seed: 1, event_prob: 0.3, prob_map: None, events: None, vehicle: SimFlight::default() }
    }
}

/// `[log]`: how logs are written to stderr.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// `text` for a terminal, `json` for journald and log collectors.
    pub format: LogFormat,
    /// A `tracing` filter: `info`, `debug`, `staygo_agent=debug,warn`, …; `RUST_LOG` overrides it.
    pub level: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig { format: LogFormat::Text, level: "info".into() }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

/// A configuration file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {location}{}{problem}", crate::field_prefix(.field))]
    Invalid { file: PathBuf, location: String, field: String, problem: String },
}

/// Where TOML text went wrong: `location` is `"line N: "` (or empty), `field` the key's path
/// (`"syntax"` when the text is not TOML at all).
#[derive(Debug)]
pub struct TomlProblem {
    pub location: String,
    pub field: String,
    pub problem: String,
}

/// Deserialises TOML text, saying on which line and at which key it went wrong, on one line.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, TomlProblem> {
    let line_of = |span: Option<std::ops::Range<usize>>| {
        span.map(|s| format!("line {}: ", text[..s.start.min(text.len())].matches('\n').count() + 1))
            .unwrap_or_default()
    };
    let de = toml::Deserializer::parse(text).map_err(|e| TomlProblem {
        location: line_of(e.span()),
        field: "syntax".into(),
        problem: crate::one_line(e.message().trim()),
    })?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = crate::field_path(e.path());
        let inner = e.into_inner();
        TomlProblem { location: line_of(inner.span()), field, problem: crate::one_line(inner.message().trim()) }
    })
}

impl Config {
    /// Reads and validates a configuration file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::files::read_text(path, crate::files::limit::CONFIG)
            .map_err(|source| ConfigError::Io { file: path.into(), source })?;
        Self::parse(path, &text)
    }

    /// Parses and validates TOML text; `path` is only used in error messages.
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let invalid = |location: String, field: String, problem: String| ConfigError::Invalid {
            file: path.into(),
            location,
            field,
            problem,
        };
        let config: Config = parse_toml(text).map_err(|e| invalid(e.location, e.field, e.problem))?;
        config.validate().map_err(|e| invalid(String::new(), e.path(), e.problem().to_string()))?;
        Ok(config)
    }
}

/// Checks the values serde cannot, section by section; `Err`'s path starts at the section.
impl Validate for Config {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        crate::check::range::whole("missions", self.agent.missions, 0, 1_000_000, "").map_err(|e| e.within("agent"))?;
        self.flight.validate().map_err(|e| e.within("flight"))?;
        if !(0.0..=1.0).contains(&self.sim.event_prob) {
            let problem = format!("{} is not a probability (0..=1)", self.sim.event_prob);
            return Err(FieldError::new("event_prob", problem).within("sim"));
        }
        self.sim.vehicle.validate().map_err(|e| e.within("vehicle").within("sim"))?;
        self.calibration.validate().map_err(|e| e.within("calibration"))?;
        self.battery.validate().map_err(|e| e.within("battery"))?;
        // `MavlinkConfig::validate` still answers `(key, problem)`.
        self.mavlink.validate().map_err(|e| e.within("mavlink"))?;
        self.payload.validate().map_err(|e| e.within("payload"))?;
        // The go-slow speeds must fit the cruise speed only for the methods that fly them: lowering
        // the cruise speed must not break a configuration that never goes slowly.
        let slow_below = self.agent.method.goes_slowly().then_some(self.flight.cruise_speed);
        self.methods.validate_in(slow_below).map_err(|e| e.within("methods"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        Config::parse(Path::new("staygo.toml"), text).unwrap_err().to_string()
    }

    #[test]
    fn the_shipped_config_is_the_default_and_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/staygo.toml");
        let shipped = Config::load(&path).unwrap();
        assert_eq!(shipped, Config::default());
    }

    #[test]
    fn errors_name_file_line_key_and_problem() {
        let unknown = err("[agent]\nmethd = \"2bit\"\n");
        assert!(unknown.starts_with("staygo.toml: line 2: agent.methd: unknown field `methd`"), "{unknown}");
        let wrong_type = err("[flight]\ncruise_speed = \"fast\"\n");
        assert!(wrong_type.starts_with("staygo.toml: line 2: flight.cruise_speed: invalid type"), "{wrong_type}");
        assert_eq!(
            err("[flight]\nacceleration = -1.0\n"),
            "staygo.toml: flight.acceleration: -1 m/s² is out of range 0.1..=20 m/s²"
        );
        assert!(err("[agent]\nmethod = \"magic\"\n").contains("agent.method: unknown method \"magic\""));
        assert!(err("[sim]\nevent_prob = 1.5\n").contains("sim.event_prob: 1.5 is not a probability"));
        assert!(err("[methods.perceptron]\nhistory = 0\n").contains("methods.perceptron.history"));
        assert_eq!(
            err("[methods.dqn]\ntrain_freq = 0\n"),
            "staygo.toml: methods.dqn.train_freq: 0 is out of range 1..=1000000"
        );
        assert_eq!(
            err("[methods.ppo]\nlearning_rate = -0.1\n"),
            "staygo.toml: methods.ppo.learning_rate: -0.1 is out of range 1e-9..=1"
        );
        assert_eq!(
            err("[methods.a2c]\nnet_arch = []\n"),
            "staygo.toml: methods.a2c.net_arch: [] must be 1 to 8 hidden layers of 1..=1024 units"
        );
        // The values of the issue: a duration that would panic, a mission of 1e152 s, training of
        // days, a counter that wraps.
        assert_eq!(
            err("[mavlink]\nconnect_timeout_s = 1e308\n"),
            "staygo.toml: mavlink.connect_timeout_s: 1e308 s is out of range 1..=86400 s"
        );
        assert!(err("[flight]\nacceleration = 1e-300\n").contains("flight.acceleration: 1e-300 m/s² is out of range"));
        assert!(err("[methods.dqn]\nbuffer_size = 100000000000\n").contains("methods.dqn.buffer_size: 100000000000"));
        assert!(err("[methods.ppo]\ntimesteps = 1000000000000\n").contains("methods.ppo.timesteps: 1000000000000"));
        assert!(
            err("[methods.a2c]\nlearning_rate = 1e30\n").contains("methods.a2c.learning_rate: 1e30 is out of range")
        );
        assert_eq!(
            err(
                "[agent]\nmethod = \"bayes-slow\"\n[flight]\ncruise_speed = 3.0\n[methods.go_slow]\nspeeds = [1.0, 3.0]\n"
            ),
            "staygo.toml: methods.go_slow.speeds: 3 m/s must be at least 0.01 and below the cruise speed 3"
        );
        // The simulated vehicle's own flight constants are checked as [flight]'s, under their path.
        let slow = err("[sim.vehicle.flight]\ncruise_speed = 0.0\n");
        assert!(slow.starts_with("staygo.toml: sim.vehicle.flight.cruise_speed: 0 "), "{slow}");
        let typo = err("[sim.vehicle]\narrival_hold = 3.0\n");
        assert!(typo.starts_with("staygo.toml: line 2: sim.vehicle.arrival_hold: unknown field"), "{typo}");
        // Not flying slowly, the speeds need not fit a lower cruise speed.
        assert!(Config::parse(Path::new("staygo.toml"), "[flight]\ncruise_speed = 3.0\n").is_ok());
        assert!(err("[agent\n").starts_with("staygo.toml: line 1: syntax:"), "{}", err("[agent\n"));
        for e in [unknown, wrong_type, err("[agent\n")] {
            assert!(!e.contains('\n'), "{e}");
        }
    }

    /// The ranges `config/staygo.toml` documents ("Range A..=B" above a key) are the ranges the
    /// code checks: both ends are accepted, just outside either end is refused, naming the key.
    #[test]
    fn every_numeric_key_has_its_documented_range() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/staygo.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let (mut section, mut range, mut checked) = (String::new(), None::<String>, 0);
        for line in text.lines() {
            if let Some(s) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                section = s.to_string();
            } else if let Some(r) = line.strip_prefix("# Range ") {
                range = Some(r.trim_end_matches('.').to_string());
            } else if let Some((key, value)) = line.split_once(" = ") {
                let numeric = value.parse::<f64>().is_ok();
                let documented = range.take();
                if !numeric {
                    continue;
                }
                let range = documented.unwrap_or_else(|| panic!("{section}.{key} = {value}: no documented range"));
                if range.starts_with("any whole number") {
                    continue;
                }
                let bounds = range.split_whitespace().next().unwrap();
                let (lo, hi) = bounds.split_once("..=").unwrap_or_else(|| panic!("{section}.{key}: {range}"));
                let integer = !value.contains(['.', 'e']);
                let (outside_lo, outside_hi) = if integer {
                    let (lo, hi): (i128, i128) = (lo.parse().unwrap(), hi.parse().unwrap());
                    ((lo - 1).to_string(), (hi + 1).to_string())
                } else {
                    let (lo, hi): (f64, f64) = (lo.parse().unwrap(), hi.parse().unwrap());
                    (format!("{:e}", lo - lo.abs() * 1e-3 - 1e-15), format!("{:e}", hi + hi.abs() * 1e-3 + 1e-15))
                };
                let with = |v: &str| {
                    let v = if integer || v.contains(['.', 'e']) { v.to_string() } else { format!("{v}.0") };
                    Config::parse(Path::new("staygo.toml"), &format!("[{section}]\n{key} = {v}\n"))
                };
                for inside in [lo, hi] {
                    assert!(
                        with(inside).is_ok(),
                        "{section}.{key} = {inside}: {:?}",
                        with(inside).err().map(|e| e.to_string())
                    );
                }
                for outside in [outside_lo, outside_hi] {
                    let e = with(&outside).map(|_| ()).unwrap_err().to_string();
                    assert!(e.contains(&format!("{section}.{key}")), "{section}.{key} = {outside}: {e}");
                    assert!(!e.contains('\n'), "{e}");
                }
                checked += 1;
            }
        }
        assert!(checked >= 78, "only {checked} ranges checked");
    }

    #[test]
    fn sections_may_be_partial() {
        let c = Config::parse(Path::new("c"), "[flight]\ncruise_speed = 5.0\n").unwrap();
        assert_eq!(c.flight.cruise_speed, 5.0);
        assert_eq!(c.flight.acceleration, 2.5);
        assert_eq!(c.agent, AgentConfig::default());
    }
}
