//! The decision-method seam (docs/methods.md#the-method-interface): at each point of interest, stay or go.
//!
//! Every method sees the mission through the same five calls — `mission_begin`, `decide`,
//! `feedback`, `mission_end` and save/load of its whole state — so the mission executor never knows
//! which one it flies with, and heavier learners (regression, DQN, A2C, PPO) can do their training
//! in `mission_end`, on the ground.

pub mod bayes;
pub mod fixed;
pub mod go_slow;
pub mod knowledgeable;
pub mod method;
pub mod perceptron;
pub mod regression;
pub mod regression_pooled;
pub mod rl;
pub mod two_bit;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::calibration::TimeScale;
use crate::check::{FieldError, Validate};
use crate::flight::FlightModel;
use crate::geo::Enu;
use crate::plan::Route;

pub use method::Method;
pub use perceptron::PerceptronParams;
pub use regression::{RegressionParams, TunedRegressionParams};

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
    /// The calibration in force this mission ([`MissionBrief::scale`]), on the model's times.
    pub scale: TimeScale,
    /// Position of each point of interest in the local frame.
    pub positions: Vec<Enu>,
    /// Length of the leg leaving each point of interest, metres.
    pub next_leg: Vec<f64>,
}

impl Geometry {
    pub fn from_route(route: &Route, flight: FlightModel) -> Self {
        Geometry {
            flight,
            scale: TimeScale::default(),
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

    /// `retT(i, procT)` of docs/methods.md#the-flight-model for point of interest `i`, calibrated
    /// (docs/calibration.md).
    pub fn ret_t(&self, i: usize, proc_t: f64) -> f64 {
        self.scale.ret * self.flight.ret_t(self.next_leg[i], proc_t)
    }

    /// The rest-to-rest time of the leg leaving point of interest `i`, calibrated.
    pub fn leg_t(&self, i: usize) -> f64 {
        self.scale.leg * self.flight.rest_to_rest_t(self.next_leg[i])
    }

    /// Takes the calibration a mission starts with: every method that weighs flight times calls this
    /// in its `mission_begin`.
    pub fn begin(&mut self, brief: &MissionBrief) {
        self.scale = brief.scale;
    }
}

/// The start of a mission, as a method sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissionBrief {
    /// Mission number, counted from 1 across runs.
    pub mission: u64,
    /// How much longer than the flight model the vehicle flies (docs/calibration.md); the identity
    /// when uncalibrated.
    pub scale: TimeScale,
}

impl MissionBrief {
    /// Mission `mission` with the bare flight model.
    pub fn new(mission: u64) -> Self {
        MissionBrief { mission, scale: TimeScale::default() }
    }
}

/// Why a method cannot start, or cannot take a stored state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecisionError {
    #[error(
        "unknown method {0:?}{hint}; choose one of {list}",
        hint = crate::check::did_you_mean(.0, Method::ALL.iter().map(|m| m.name())),
        list = Method::names()
    )]
    UnknownMethod(String),
    #[error("method {0} needs the true event probabilities, which only the simulator has (use --event-prob)")]
    NeedsTruth(&'static str),
    #[error("stored state does not fit: {0}")]
    Incompatible(String),
    /// The method's parameters do not allow it.
    #[error("{0}")]
    Params(FieldError),
    /// The learner holds a number that is not finite (it diverged): its state cannot be saved.
    #[error("the learner diverged: {0} is not a finite number")]
    NotFinite(String),
    /// The state could not be written as JSON (a bug, not bad input).
    #[error("the learned state cannot be written: {0}")]
    Unwritable(String),
}

/// A way of choosing stay or go (docs/methods.md#the-method-interface).
pub trait DecisionMethod: Send {
    /// The method's name, as on the command line.
    fn name(&self) -> &'static str;

    /// Called before take-off.
    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError>;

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

/// Tunable parameters of the methods that have them (config `[methods.*]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MethodParams {
    /// Seed of the methods that draw random numbers (the RL agents); the evaluation sets one per run.
    pub seed: u64,
    pub perceptron: PerceptronParams,
    pub regression: RegressionParams,
    pub regression_tuned: TunedRegressionParams,
    /// `[methods.regression_pooled]`: one tree over (point, mission); the predecessor's defaults.
    pub regression_pooled: RegressionParams,
    pub bayes: bayes::BayesParams,
    pub go_slow: go_slow::GoSlowParams,
    pub dqn: rl::dqn::DqnParams,
    pub a2c: rl::a2c::A2cParams,
    pub ppo: rl::ppo::PpoParams,
}

/// Every method's parameters; the go-slow speeds only when the context gives the cruise speed
/// they must stay below (the method flown goes slowly).
impl Validate for MethodParams {
    type Context = Option<f64>;

    fn validate_in(&self, slow_below: Option<f64>) -> Result<(), FieldError> {
        self.perceptron.validate().map_err(|e| e.within("perceptron"))?;
        self.regression.validate().map_err(|e| e.within("regression"))?;
        self.regression_tuned.0.validate().map_err(|e| e.within("regression_tuned"))?;
        self.regression_pooled.validate().map_err(|e| e.within("regression_pooled"))?;
        self.bayes.validate().map_err(|e| e.within("bayes"))?;
        self.dqn.validate().map_err(|e| e.within("dqn"))?;
        self.a2c.validate().map_err(|e| e.within("a2c"))?;
        self.ppo.validate().map_err(|e| e.within("ppo"))?;
        match slow_below {
            Some(cruise_speed) => self.go_slow.validate_in(cruise_speed).map_err(|e| e.within("go_slow")),
            None => Ok(()),
        }
    }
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
            scale: TimeScale::default(),
            positions: (0..n).map(|i| Enu::new(i as f64 * spacing, 0.0, 20.0)).collect(),
            next_leg: vec![spacing; n],
        }
    }

    /// Flies one mission of outcomes through `method` and returns its decisions.
    pub fn fly(method: &mut dyn DecisionMethod, mission: u64, events: &[bool]) -> Vec<Decision> {
        method.mission_begin(&MissionBrief::new(mission)).unwrap();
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
    fn every_method_restores_its_own_state_and_refuses_another_version() {
        let g = test_support::line(4, 50.0);
        let truth: crate::payload::sim::Truth = std::sync::Arc::new(|_| Some(vec![0.3, 0.6, 0.3, 0.6]));
        for m in Method::ALL {
            let mut a = m.build_with_truth(g.clone(), &quick(), truth.clone()).unwrap();
            test_support::fly(a.as_mut(), 1, &[true, false, true, false]);
            let saved = a.save().unwrap();
            let mut b = m.build_with_truth(g.clone(), &quick(), truth.clone()).unwrap();
            b.load(saved.clone()).unwrap();
            assert_eq!(b.save().unwrap(), saved, "{m}");
            let mut wrong = saved.clone();
            wrong["version"] = serde_json::json!(999);
            assert!(matches!(b.load(wrong), Err(DecisionError::Incompatible(_))), "{m}");
        }
    }

    #[test]
    fn the_slow_methods_need_a_speed_below_the_cruise_speed() {
        let mut g = test_support::line(3, 50.0);
        g.flight.cruise_speed = 0.9;
        for m in [Method::GoSlow, Method::BayesSlow] {
            let err = m.build(g.clone(), &MethodParams::default()).err().unwrap();
            assert_eq!(
                err.to_string(),
                "methods.go_slow.speeds: none of [1.0, 1.5, 2.0, 2.5, 3.0, 3.5] m/s is below the cruise speed 0.9 m/s"
            );
        }
        g.flight.cruise_speed = 2.2;
        let mut m = Method::GoSlow.build(g, &MethodParams::default()).unwrap();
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
