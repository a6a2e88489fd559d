//! The decision-method seam (SPEC §5): at each point of interest, stay or go.
//!
//! Every method sees the mission through the same five calls — `mission_begin`, `decide`,
//! `feedback`, `mission_end` and save/load of its whole state — so the mission executor never knows
//! which one it flies with, and heavier learners (regression, DQN, A2C, PPO) can do their training
//! in `mission_end`, on the ground.

pub mod bayes;
pub mod fixed;
pub mod go_slow;
pub mod knowledgeable;
pub mod perceptron;
pub mod regression;
pub mod rl;
pub mod two_bit;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::flight::FlightModel;
use crate::geo::Enu;
use crate::plan::Route;

pub use perceptron::PerceptronParams;
pub use regression::RegressionParams;

/// What to do at a point of interest once processing has started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decision {
    /// Hover until processing ends; act on an event, then fly on.
    Stay,
    /// Fly on while processing runs; come back only if it reports an event.
    Go,
    /// Fly on at a slower cruise speed while processing runs, so that coming back costs less; speed
    /// up once processing finds nothing (see [`go_slow`]).
    #[serde(rename = "go-slow")]
    GoSlow(go_slow::SlowSpeed),
}

impl Decision {
    /// Whether the drone leaves the point before processing ends (a go at any speed).
    pub fn leaves(self) -> bool {
        !matches!(self, Decision::Stay)
    }
}

/// What every method knows of the mission: where the points are and the flight model, so it can
/// compute each point's `retT`.
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    pub flight: FlightModel,
    /// Position of each point of interest in the local frame.
    pub positions: Vec<Enu>,
    /// Length of the leg leaving each point of interest, metres.
    pub next_leg: Vec<f64>,
}

impl Geometry {
    pub fn from_route(route: &Route, flight: FlightModel) -> Self {
        Geometry {
            flight,
            positions: route.points.iter().map(|p| p.enu).collect(),
            next_leg: (0..route.points.len()).map(|i| route.leg_after(i)).collect(),
        }
    }

    /// Number of points of interest.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// `retT(i, procT)` of SPEC §3 for point of interest `i`.
    pub fn ret_t(&self, i: usize, proc_t: f64) -> f64 {
        self.flight.ret_t(self.next_leg[i], proc_t)
    }
}

/// The start of a mission, as a method sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissionBrief<'a> {
    /// Mission number, counted from 1 across runs.
    pub mission: u64,
    /// The true event probability of each point, in simulation only (for `knowledgeable`).
    pub true_probabilities: Option<&'a [f64]>,
}

/// Why a method cannot start, or cannot take a stored state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecisionError {
    #[error("unknown method {0:?}; choose one of {list}", list = METHODS.join(", "))]
    UnknownMethod(String),
    #[error("method {0} needs the true event probabilities, which only the simulator has (use --event-prob)")]
    NeedsTruth(&'static str),
    #[error("stored state does not fit: {0}")]
    Incompatible(String),
    /// The method's parameters do not allow it (the key and the problem).
    #[error("{0}")]
    Params(String),
    /// The learner holds a number that is not finite (it diverged): its state cannot be saved.
    #[error("the learner diverged: {0} is not a finite number")]
    NotFinite(String),
    /// The state could not be written as JSON (a bug, not bad input).
    #[error("the learned state cannot be written: {0}")]
    Unwritable(String),
}

/// A way of choosing stay or go (SPEC §5).
pub trait DecisionMethod: Send {
    /// The method's name, as on the command line.
    fn name(&self) -> &'static str;

    /// Whether it needs [`MissionBrief::true_probabilities`].
    fn needs_true_probabilities(&self) -> bool {
        false
    }

    /// Called before take-off.
    fn mission_begin(&mut self, brief: &MissionBrief<'_>) -> Result<(), DecisionError>;

    /// Decides at point of interest `point`, processing being expected to take `proc_t` seconds.
    fn decide(&mut self, point: usize, proc_t: f64) -> Decision;

    /// The outcome at `point`: what was decided and whether processing found an event. Not called
    /// when processing failed: failures are never learned from.
    fn feedback(&mut self, point: usize, decision: Decision, event: bool);

    /// Called after landing; learning that needs the whole mission happens here.
    fn mission_end(&mut self);

    /// The event probability the method estimates at `point` this mission, if it has one (shown
    /// to the ground station beside the decision).
    fn estimate(&self, _point: usize) -> Option<f64> {
        None
    }

    /// The whole learned state, with its own schema version; refused if a number in it is not
    /// finite (a learner that diverged), since the file could not be read back.
    fn save(&self) -> Result<serde_json::Value, DecisionError>;

    /// Restores a state written by [`DecisionMethod::save`].
    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError>;
}

/// Every method name [`by_name`] knows.
pub const METHODS: &[&str] = &[
    "stay",
    "go",
    "go-slow",
    "2bit",
    "regression",
    "perceptron",
    "bayes",
    "bayes-slow",
    "dqn",
    "a2c",
    "ppo",
    "dqn-fresh",
    "a2c-fresh",
    "ppo-fresh",
    "knowledgeable",
    "knowledgeable-slow",
];

/// The methods that need the true event probabilities
/// ([`DecisionMethod::needs_true_probabilities`]), so fly only in the simulator.
pub const SIMULATION_ONLY: &[&str] = &["knowledgeable", "knowledgeable-slow"];

/// The methods that fly the third decision, with `[methods.go_slow]`'s speeds.
pub const SLOW_METHODS: &[&str] = &["go-slow", "bayes-slow", "knowledgeable-slow"];

/// Tunable parameters of the methods that have them (config `[methods.*]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MethodParams {
    /// Seed of the methods that draw random numbers (the RL agents); the evaluation sets one per run.
    pub seed: u64,
    pub perceptron: PerceptronParams,
    pub regression: RegressionParams,
    pub bayes: bayes::BayesParams,
    pub go_slow: go_slow::GoSlowParams,
    pub dqn: rl::dqn::DqnParams,
    pub a2c: rl::a2c::A2cParams,
    pub ppo: rl::ppo::PpoParams,
}

impl MethodParams {
    /// The parameters method `name` is built from, as text: what a kept run of it depends on
    /// besides the plan and the events (`experiment --resume`), so that changing one method's
    /// parameters does not discard the runs of the others.
    pub fn of(&self, name: &str) -> String {
        match name.strip_suffix("-fresh").unwrap_or(name) {
            "go-slow" | "knowledgeable-slow" => format!("{:?}", self.go_slow),
            "regression" => format!("{:?}", self.regression),
            "perceptron" => format!("{:?}", self.perceptron),
            "bayes" => format!("{:?}", self.bayes),
            "bayes-slow" => format!("{:?} {:?}", self.bayes, self.go_slow),
            "dqn" => format!("seed {} {:?}", self.seed, self.dqn),
            "a2c" => format!("seed {} {:?}", self.seed, self.a2c),
            "ppo" => format!("seed {} {:?}", self.seed, self.ppo),
            _ => String::new(),
        }
    }
}

/// The methods built without parameters.
#[cfg(test)]
const PARAMETERLESS: &[&str] = &["stay", "go", "2bit", "knowledgeable"];

/// Builds a fresh method by name.
pub fn by_name(
    name: &str,
    geometry: Geometry,
    params: &MethodParams,
) -> Result<Box<dyn DecisionMethod>, DecisionError> {
    Ok(match name {
        "stay" => Box::new(fixed::Fixed::new(Decision::Stay)),
        "go" => Box::new(fixed::Fixed::new(Decision::Go)),
        "go-slow" => {
            let slowest = slow_speeds(&geometry, params)?.last().copied();
            Box::new(fixed::Fixed::new(slowest.map_or(Decision::Go, Decision::GoSlow)))
        }
        "2bit" => Box::new(two_bit::TwoBit::new(geometry.len())),
        "regression" => Box::new(regression::Regression::new(geometry, params.regression)),
        "perceptron" => Box::new(perceptron::Perceptron::new(geometry, params.perceptron)),
        "bayes" => Box::new(bayes::Bayes::new(geometry, params.bayes)),
        "bayes-slow" => {
            let speeds = slow_speeds(&geometry, params)?;
            Box::new(bayes::Bayes::new(geometry, params.bayes).with_slow_speeds(speeds))
        }
        "knowledgeable" => Box::new(knowledgeable::Knowledgeable::new(geometry)),
        "knowledgeable-slow" => {
            let speeds = slow_speeds(&geometry, params)?;
            Box::new(knowledgeable::Knowledgeable::new(geometry).with_slow_speeds(speeds))
        }
        "dqn" => rl_method::<rl::dqn::Dqn>("dqn", geometry, params.dqn.clone(), params.dqn.mode, params.seed),
        "a2c" => rl_method::<rl::a2c::A2c>("a2c", geometry, params.a2c.clone(), params.a2c.mode, params.seed),
        "ppo" => rl_method::<rl::ppo::Ppo>("ppo", geometry, params.ppo.clone(), params.ppo.mode, params.seed),
        "dqn-fresh" => {
            rl_method::<rl::dqn::Dqn>("dqn-fresh", geometry, params.dqn.clone(), rl::Mode::Fresh, params.seed)
        }
        "a2c-fresh" => {
            rl_method::<rl::a2c::A2c>("a2c-fresh", geometry, params.a2c.clone(), rl::Mode::Fresh, params.seed)
        }
        "ppo-fresh" => {
            rl_method::<rl::ppo::Ppo>("ppo-fresh", geometry, params.ppo.clone(), rl::Mode::Fresh, params.seed)
        }
        other => return Err(DecisionError::UnknownMethod(other.to_string())),
    })
}

/// The configured slow speeds below the flight model's cruise speed; refuses a method that would have
/// none.
fn slow_speeds(geometry: &Geometry, params: &MethodParams) -> Result<Vec<go_slow::SlowSpeed>, DecisionError> {
    let cruise = geometry.flight.cruise_speed;
    let speeds = params.go_slow.slow_speeds(cruise);
    if speeds.is_empty() {
        return Err(DecisionError::Params(format!(
            "methods.go_slow.speeds: none of {:?} m/s is below the cruise speed {cruise} m/s",
            params.go_slow.speeds
        )));
    }
    Ok(speeds)
}

fn rl_method<A: rl::Agent + 'static>(
    name: &'static str,
    geometry: Geometry,
    params: A::Params,
    mode: rl::Mode,
    seed: u64,
) -> Box<dyn DecisionMethod>
where
    A::Params: rl::Common + 'static,
{
    Box::new(rl::RlMethod::<A>::new(name, geometry, params, mode, seed))
}

/// A method's state on disk: `{"version": N, …its fields…}`.
#[derive(Serialize, Deserialize)]
struct Versioned<T> {
    version: u32,
    #[serde(flatten)]
    state: T,
}

/// Serialises `state` with its schema `version`, refusing a state with a number that is not finite.
pub(crate) fn save_versioned<T: Serialize>(version: u32, state: &T) -> Result<serde_json::Value, DecisionError> {
    if let Some(at) = crate::check::first_non_finite(state) {
        return Err(DecisionError::NotFinite(at));
    }
    serde_json::to_value(Versioned { version, state }).map_err(|e| DecisionError::Unwritable(e.to_string()))
}

/// Reads a state written by [`save_versioned`], refusing any other version.
pub(crate) fn load_versioned<T: DeserializeOwned>(version: u32, value: serde_json::Value) -> Result<T, DecisionError> {
    let found = value.get("version").and_then(serde_json::Value::as_u64);
    if found != Some(u64::from(version)) {
        return Err(DecisionError::Incompatible(format!(
            "state version {}, this build reads version {version}",
            found.map_or("missing".to_string(), |v| v.to_string())
        )));
    }
    serde_json::from_value::<Versioned<T>>(value)
        .map(|v| v.state)
        .map_err(|e| DecisionError::Incompatible(e.to_string()))
}

/// Refuses per-point state whose length is not the plan's number of points.
pub(crate) fn check_points(what: &str, found: usize, expected: usize) -> Result<(), DecisionError> {
    if found == expected {
        Ok(())
    } else {
        Err(DecisionError::Incompatible(format!("{what} has {found} points, the plan has {expected}")))
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::*;

    /// A straight line of `n` points `spacing` metres apart, the last leg (to home) as long.
    pub fn line(n: usize, spacing: f64) -> Geometry {
        Geometry {
            flight: FlightModel::default(),
            positions: (0..n).map(|i| Enu::new(i as f64 * spacing, 0.0, 20.0)).collect(),
            next_leg: vec![spacing; n],
        }
    }

    /// Flies one mission of outcomes through `method` and returns its decisions.
    pub fn fly(method: &mut dyn DecisionMethod, mission: u64, events: &[bool]) -> Vec<Decision> {
        method.mission_begin(&MissionBrief { mission, true_probabilities: None }).unwrap();
        let decisions = events
            .iter()
            .enumerate()
            .map(|(i, &e)| {
                let d = method.decide(i, 10.0);
                method.feedback(i, d, e);
                d
            })
            .collect();
        method.mission_end();
        decisions
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_listed_name_builds_and_unknown_names_are_refused() {
        let g = test_support::line(3, 50.0);
        for name in METHODS {
            let m = by_name(name, g.clone(), &MethodParams::default()).unwrap();
            assert_eq!(&m.name(), name);
        }
        let err = by_name("oracle", g, &MethodParams::default()).err().unwrap();
        assert_eq!(
            err.to_string(),
            "unknown method \"oracle\"; choose one of stay, go, go-slow, 2bit, regression, perceptron, bayes, bayes-slow, dqn, a2c, ppo, dqn-fresh, a2c-fresh, ppo-fresh, knowledgeable, knowledgeable-slow"
        );
    }

    /// Parameters that keep the RL agents' training short.
    pub(crate) fn quick() -> MethodParams {
        let mut p = MethodParams::default();
        p.dqn.timesteps = 400;
        p.a2c.timesteps = 200;
        p.ppo.timesteps = 100;
        p.ppo.n_steps = 64;
        p.ppo.n_epochs = 2;
        p
    }

    #[test]
    fn simulation_only_names_the_methods_that_need_the_true_probabilities() {
        let g = test_support::line(4, 50.0);
        for name in METHODS {
            let m = by_name(name, g.clone(), &quick()).unwrap();
            assert_eq!(m.needs_true_probabilities(), SIMULATION_ONLY.contains(name), "{name}");
        }
    }

    #[test]
    fn every_method_restores_its_own_state_and_refuses_another_version() {
        let g = test_support::line(4, 50.0);
        for name in METHODS {
            let mut a = by_name(name, g.clone(), &quick()).unwrap();
            if !a.needs_true_probabilities() {
                test_support::fly(a.as_mut(), 1, &[true, false, true, false]);
            }
            let saved = a.save().unwrap();
            let mut b = by_name(name, g.clone(), &quick()).unwrap();
            b.load(saved.clone()).unwrap();
            assert_eq!(b.save().unwrap(), saved, "{name}");
            let mut wrong = saved.clone();
            wrong["version"] = serde_json::json!(999);
            assert!(matches!(b.load(wrong), Err(DecisionError::Incompatible(_))), "{name}");
        }
    }

    /// Every method with parameters names them for its kept runs' key, and only its own.
    #[test]
    fn each_method_keys_its_runs_on_its_own_parameters() {
        let base = MethodParams::default();
        for name in METHODS {
            assert_eq!(base.of(name).is_empty(), PARAMETERLESS.contains(name), "{name}");
        }
        let bayes = MethodParams { bayes: bayes::BayesParams { shift_sd: 3.0, ..base.bayes }, ..base.clone() };
        assert_ne!(bayes.of("bayes"), base.of("bayes"));
        assert_ne!(bayes.of("bayes-slow"), base.of("bayes-slow"));
        assert_eq!(bayes.of("dqn"), base.of("dqn"));
        let seeded = MethodParams { seed: 9, ..base.clone() };
        assert_ne!(seeded.of("ppo-fresh"), base.of("ppo-fresh"));
        assert_eq!(seeded.of("perceptron"), base.of("perceptron"));
    }

    #[test]
    fn the_slow_methods_need_a_speed_below_the_cruise_speed() {
        let mut g = test_support::line(3, 50.0);
        g.flight.cruise_speed = 0.9;
        for name in SLOW_METHODS {
            let err = by_name(name, g.clone(), &MethodParams::default()).err().unwrap();
            assert_eq!(
                err.to_string(),
                "methods.go_slow.speeds: none of [1.0, 1.5, 2.0, 2.5, 3.0, 3.5] m/s is below the cruise speed 0.9 m/s"
            );
        }
        g.flight.cruise_speed = 2.2;
        let mut m = by_name("go-slow", g, &MethodParams::default()).unwrap();
        assert_eq!(
            test_support::fly(m.as_mut(), 1, &[false]),
            [Decision::GoSlow(go_slow::SlowSpeed::from_m_s(1.0).unwrap())]
        );
    }

    #[test]
    fn ret_t_uses_the_leg_after_the_point() {
        let g = test_support::line(2, 50.0);
        assert!((g.ret_t(0, 10.0) - 13.2).abs() < 1e-9);
    }
}
