//! The registry of decision methods: one enum, with each method's name (as the command line, the
//! config and the evaluation spell it), its properties, its parameters and its constructor. Adding
//! a method touches this file and the method's own module, nothing else.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::check::FieldError;
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MethodParams, bayes, fixed, go_slow, knowledgeable, perceptron,
    regression, regression_pooled, rl, two_bit,
};
use crate::payload::sim::Truth;

/// Every decision method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Method {
    Stay,
    Go,
    GoSlow,
    TwoBit,
    Regression,
    RegressionTuned,
    RegressionPooled,
    Perceptron,
    Bayes,
    BayesSlow,
    Dqn,
    A2c,
    Ppo,
    DqnFresh,
    DqnReload,
    A2cFresh,
    PpoFresh,
    DqnIndex,
    A2cIndex,
    PpoIndex,
    DqnFreshIndex,
    DqnReloadIndex,
    A2cFreshIndex,
    PpoFreshIndex,
    Knowledgeable,
    KnowledgeableSlow,
}

/// The reinforcement-learning algorithms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RlKind {
    Dqn,
    A2c,
    Ppo,
}

impl Method {
    /// Every method, in the order tables list them.
    pub const ALL: [Method; 26] = [
        Method::Stay,
        Method::Go,
        Method::GoSlow,
        Method::TwoBit,
        Method::Regression,
        Method::RegressionTuned,
        Method::RegressionPooled,
        Method::Perceptron,
        Method::Bayes,
        Method::BayesSlow,
        Method::Dqn,
        Method::A2c,
        Method::Ppo,
        Method::DqnFresh,
        Method::DqnReload,
        Method::A2cFresh,
        Method::PpoFresh,
        Method::DqnIndex,
        Method::A2cIndex,
        Method::PpoIndex,
        Method::DqnFreshIndex,
        Method::DqnReloadIndex,
        Method::A2cFreshIndex,
        Method::PpoFreshIndex,
        Method::Knowledgeable,
        Method::KnowledgeableSlow,
    ];

    /// The method every other is measured against in the evaluation.
    pub const REFERENCE: Method = Method::Knowledgeable;

    /// The name users give it.
    pub fn name(self) -> &'static str {
        match self {
            Method::Stay => "stay",
            Method::Go => "go",
            Method::GoSlow => "go-slow",
            Method::TwoBit => "2bit",
            Method::Regression => "regression",
            Method::RegressionTuned => "regression-tuned",
            Method::RegressionPooled => "regression-pooled",
            Method::Perceptron => "perceptron",
            Method::Bayes => "bayes",
            Method::BayesSlow => "bayes-slow",
            Method::Dqn => "dqn",
            Method::A2c => "a2c",
            Method::Ppo => "ppo",
            Method::DqnFresh => "dqn-fresh",
            Method::DqnReload => "dqn-reload",
            Method::A2cFresh => "a2c-fresh",
            Method::PpoFresh => "ppo-fresh",
            Method::DqnIndex => "dqn-index",
            Method::A2cIndex => "a2c-index",
            Method::PpoIndex => "ppo-index",
            Method::DqnFreshIndex => "dqn-fresh-index",
            Method::DqnReloadIndex => "dqn-reload-index",
            Method::A2cFreshIndex => "a2c-fresh-index",
            Method::PpoFreshIndex => "ppo-fresh-index",
            Method::Knowledgeable => "knowledgeable",
            Method::KnowledgeableSlow => "knowledgeable-slow",
        }
    }

    /// Every name, comma-separated, for error messages and help.
    pub fn names() -> String {
        Method::ALL.map(Method::name).join(", ")
    }

    /// Whether it must be told the true event probabilities: then it flies only in simulation.
    pub fn needs_truth(self) -> bool {
        matches!(self, Method::Knowledgeable | Method::KnowledgeableSlow)
    }

    /// Whether it flies the third decision, a slower go, at `[methods.go_slow]`'s speeds.
    pub fn goes_slowly(self) -> bool {
        matches!(self, Method::GoSlow | Method::BayesSlow | Method::KnowledgeableSlow)
    }

    /// The RL algorithm behind it and how it is re-trained, for the RL agents.
    pub fn rl(self) -> Option<(RlKind, Option<rl::Mode>)> {
        match self {
            Method::Dqn => Some((RlKind::Dqn, None)),
            Method::A2c => Some((RlKind::A2c, None)),
            Method::Ppo => Some((RlKind::Ppo, None)),
            Method::DqnFresh => Some((RlKind::Dqn, Some(rl::Mode::Fresh))),
            Method::DqnReload => Some((RlKind::Dqn, Some(rl::Mode::Reload))),
            Method::A2cFresh => Some((RlKind::A2c, Some(rl::Mode::Fresh))),
            Method::PpoFresh => Some((RlKind::Ppo, Some(rl::Mode::Fresh))),
            Method::DqnIndex => Some((RlKind::Dqn, None)),
            Method::A2cIndex => Some((RlKind::A2c, None)),
            Method::PpoIndex => Some((RlKind::Ppo, None)),
            Method::DqnFreshIndex => Some((RlKind::Dqn, Some(rl::Mode::Fresh))),
            Method::DqnReloadIndex => Some((RlKind::Dqn, Some(rl::Mode::Reload))),
            Method::A2cFreshIndex => Some((RlKind::A2c, Some(rl::Mode::Fresh))),
            Method::PpoFreshIndex => Some((RlKind::Ppo, Some(rl::Mode::Fresh))),
            _ => None,
        }
    }

    /// The observation its name fixes: `index` for the `-index` names, `None` (the config's
    /// `observation`) for the others.
    pub fn observation(self) -> Option<rl::Observation> {
        // The name is the one place that says it.
        self.name().ends_with("-index").then_some(rl::Observation::Index)
    }

    /// `p` with what its name fixes applied (the observation of an `-index` name).
    fn own_params(self, p: &MethodParams) -> std::borrow::Cow<'_, MethodParams> {
        let Some(observation) = self.observation() else { return std::borrow::Cow::Borrowed(p) };
        let mut own = p.clone();
        own.dqn.observation = observation;
        own.a2c.observation = observation;
        own.ppo.observation = observation;
        std::borrow::Cow::Owned(own)
    }

    /// The parameters it is built from, as data: what a kept run of it depends on besides the
    /// plan and the events (`experiment --resume`), so that changing one method's parameters does
    /// not discard the runs of the others. `null` for the methods without parameters.
    pub fn parameters(self, p: &MethodParams) -> serde_json::Value {
        fn value<T: Serialize>(v: &T) -> serde_json::Value {
            serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
        }
        let p = &*self.own_params(p);
        match self {
            Method::Stay | Method::Go | Method::TwoBit | Method::Knowledgeable => serde_json::Value::Null,
            Method::GoSlow | Method::KnowledgeableSlow => value(&p.go_slow),
            Method::Regression => value(&p.regression),
            Method::RegressionTuned => value(&p.regression_tuned),
            Method::RegressionPooled => value(&p.regression_pooled),
            Method::Perceptron => value(&p.perceptron),
            Method::Bayes => value(&p.bayes),
            Method::BayesSlow => serde_json::json!({"bayes": value(&p.bayes), "go_slow": value(&p.go_slow)}),
            // With what the name fixes applied: an `-index` name's parameters say `index`.
            _ => match self.rl() {
                Some((RlKind::Dqn, _)) => serde_json::json!({"seed": p.seed, "dqn": value(&p.dqn)}),
                Some((RlKind::A2c, _)) => serde_json::json!({"seed": p.seed, "a2c": value(&p.a2c)}),
                Some((RlKind::Ppo, _)) => serde_json::json!({"seed": p.seed, "ppo": value(&p.ppo)}),
                None => serde_json::Value::Null,
            },
        }
    }

    /// A rough cost of one mission of it, in seconds of one core of this machine with every core
    /// busy: the RL agents' re-training dominates everything else by orders of magnitude
    /// (docs/rl-kernels.md). Measured on the 2-core Xeon of docs/results.md: `dqn-reload` flew
    /// about 2.5 s a mission with both cores training, against `bench train`'s 1.61 s on an
    /// otherwise idle machine; A2C and PPO are `bench train`'s 0.25 and 0.093 s times that 1.55.
    /// The shards of an experiment are dealt by these costs, so every shard must be one build.
    pub fn cost_per_mission(self, p: &MethodParams) -> f64 {
        match self.rl() {
            Some((RlKind::Dqn, _)) => 2.5e-5 * p.dqn.timesteps as f64,
            Some((RlKind::A2c, _)) => 0.39e-5 * p.a2c.timesteps as f64,
            Some((RlKind::Ppo, _)) => 1.45e-5 * p.ppo.timesteps as f64,
            None => 1e-4,
        }
    }

    /// Parameters for timing a sample of it (`experiment`'s estimate): the RL agents re-trained
    /// for a short stretch, whole rollouts for the on-policy ones, and how many times longer a
    /// real re-training is. The other methods are timed as they are (factor 1).
    pub fn timing_sample(self, p: &MethodParams) -> (MethodParams, f64) {
        /// Timesteps of a sample's re-training, at most.
        const SAMPLE: u64 = 2_000;
        let mut sample = p.clone();
        let factor = match self.rl() {
            Some((RlKind::Dqn, _)) => {
                // At least the warm-up and some updates past it.
                let steps = p.dqn.timesteps.min(SAMPLE.max(p.dqn.learning_starts + 1_000));
                sample.dqn.timesteps = steps;
                p.dqn.timesteps as f64 / steps as f64
            }
            Some((RlKind::A2c, _)) => {
                let rollout = p.a2c.n_steps as u64;
                let rollouts = p.a2c.timesteps.div_ceil(rollout);
                let taken = rollouts.min(SAMPLE.div_ceil(rollout)).max(1);
                sample.a2c.timesteps = taken * rollout;
                rollouts as f64 / taken as f64
            }
            Some((RlKind::Ppo, _)) => {
                let rollout = p.ppo.n_steps as u64;
                let rollouts = p.ppo.timesteps.div_ceil(rollout);
                let taken = rollouts.min(SAMPLE.div_ceil(rollout)).max(1);
                sample.ppo.timesteps = taken * rollout;
                rollouts as f64 / taken as f64
            }
            None => 1.0,
        };
        (sample, factor)
    }

    /// Builds it, fresh. The methods that need the truth are refused: see [`Method::build_with_truth`].
    pub fn build(self, geometry: Geometry, params: &MethodParams) -> Result<Box<dyn DecisionMethod>, DecisionError> {
        self.construct(geometry, params, None)
    }

    /// Builds it, fresh, telling the reference the truth (ignored by every other method).
    pub fn build_with_truth(
        self,
        geometry: Geometry,
        params: &MethodParams,
        truth: Truth,
    ) -> Result<Box<dyn DecisionMethod>, DecisionError> {
        self.construct(geometry, params, Some(truth))
    }

    fn construct(
        self,
        geometry: Geometry,
        params: &MethodParams,
        truth: Option<Truth>,
    ) -> Result<Box<dyn DecisionMethod>, DecisionError> {
        let truth = || truth.clone().ok_or(DecisionError::NeedsTruth(self.name()));
        let params = &*self.own_params(params);
        Ok(match self {
            Method::Stay => Box::new(fixed::Fixed::new(Decision::Stay)),
            Method::Go => Box::new(fixed::Fixed::new(Decision::Go)),
            Method::GoSlow => {
                let slowest = slow_speeds(&geometry, params)?.last().copied();
                Box::new(fixed::Fixed::new(slowest.map_or(Decision::Go, Decision::GoSlow)))
            }
            Method::TwoBit => Box::new(two_bit::TwoBit::new(geometry.len())),
            Method::Regression => Box::new(regression::Regression::new(self.name(), geometry, params.regression)),
            Method::RegressionTuned => {
                Box::new(regression::Regression::new(self.name(), geometry, params.regression_tuned.0))
            }
            Method::RegressionPooled => {
                Box::new(regression_pooled::PooledRegression::new(geometry, params.regression_pooled))
            }
            Method::Perceptron => Box::new(perceptron::Perceptron::new(geometry, params.perceptron)),
            Method::Bayes => Box::new(bayes::Bayes::new(geometry, params.bayes)),
            Method::BayesSlow => {
                let speeds = slow_speeds(&geometry, params)?;
                Box::new(bayes::Bayes::new(geometry, params.bayes).with_slow_speeds(speeds))
            }
            Method::Knowledgeable => Box::new(knowledgeable::Knowledgeable::new(geometry, truth()?)),
            Method::KnowledgeableSlow => {
                let speeds = slow_speeds(&geometry, params)?;
                Box::new(knowledgeable::Knowledgeable::new(geometry, truth()?).with_slow_speeds(speeds))
            }
            Method::Dqn
            | Method::DqnFresh
            | Method::DqnReload
            | Method::DqnIndex
            | Method::DqnFreshIndex
            | Method::DqnReloadIndex => {
                let mode = self.rl().and_then(|(_, m)| m).unwrap_or(params.dqn.mode);
                Box::new(rl::RlMethod::<rl::dqn::Dqn>::new(
                    self.name(),
                    geometry,
                    params.dqn.clone(),
                    mode,
                    params.seed,
                ))
            }
            Method::A2c | Method::A2cFresh | Method::A2cIndex | Method::A2cFreshIndex => {
                let mode = self.rl().and_then(|(_, m)| m).unwrap_or(params.a2c.mode);
                Box::new(rl::RlMethod::<rl::a2c::A2c>::new(
                    self.name(),
                    geometry,
                    params.a2c.clone(),
                    mode,
                    params.seed,
                ))
            }
            Method::Ppo | Method::PpoFresh | Method::PpoIndex | Method::PpoFreshIndex => {
                let mode = self.rl().and_then(|(_, m)| m).unwrap_or(params.ppo.mode);
                Box::new(rl::RlMethod::<rl::ppo::Ppo>::new(
                    self.name(),
                    geometry,
                    params.ppo.clone(),
                    mode,
                    params.seed,
                ))
            }
        })
    }
}

/// The configured slow speeds below the flight model's cruise speed; refuses a method that would
/// have none.
fn slow_speeds(geometry: &Geometry, params: &MethodParams) -> Result<Vec<go_slow::SlowSpeed>, DecisionError> {
    let cruise = geometry.flight.cruise_speed;
    let speeds = params.go_slow.slow_speeds(cruise);
    if speeds.is_empty() {
        let problem = format!("none of {:?} m/s is below the cruise speed {cruise} m/s", params.go_slow.speeds);
        return Err(DecisionError::Params(FieldError::new("speeds", problem).within("go_slow").within("methods")));
    }
    Ok(speeds)
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = DecisionError;

    fn from_str(s: &str) -> Result<Method, DecisionError> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| DecisionError::UnknownMethod(s.to_string()))
    }
}

impl TryFrom<String> for Method {
    type Error = DecisionError;

    fn try_from(s: String) -> Result<Method, DecisionError> {
        s.parse()
    }
}

impl From<Method> for String {
    fn from(m: Method) -> String {
        m.name().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::line;
    use std::sync::Arc;

    #[test]
    fn names_round_trip_through_text_and_serde() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>().unwrap(), m);
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
            assert_eq!(serde_json::from_str::<Method>(&json).unwrap(), m);
        }
        assert_eq!(
            "oracle".parse::<Method>().unwrap_err().to_string(),
            format!("unknown method \"oracle\"; choose one of {}", Method::names())
        );
        assert!(serde_json::from_str::<Method>("\"oracle\"").unwrap_err().to_string().contains("unknown method"));
        let typo = "dqn-frseh".parse::<Method>().unwrap_err().to_string();
        assert!(
            typo.starts_with("unknown method \"dqn-frseh\" (did you mean \"dqn-fresh\"?); choose one of"),
            "{typo}"
        );
    }

    #[test]
    fn every_method_builds_with_its_name_and_only_the_reference_needs_the_truth() {
        let g = line(3, 50.0);
        let truth: Truth = Arc::new(|_| Some(vec![0.5; 3]));
        for m in Method::ALL {
            let built = m.build_with_truth(g.clone(), &MethodParams::default(), truth.clone()).unwrap();
            assert_eq!(built.name(), m.name());
            assert_eq!(m.build(g.clone(), &MethodParams::default()).is_err(), m.needs_truth(), "{m}");
        }
    }

    #[test]
    fn each_method_keys_its_runs_on_its_own_parameters() {
        let base = MethodParams::default();
        for m in Method::ALL {
            let parameterless = matches!(m, Method::Stay | Method::Go | Method::TwoBit | Method::Knowledgeable);
            assert_eq!(m.parameters(&base).is_null(), parameterless, "{m}");
        }
        let bayes = MethodParams { bayes: bayes::BayesParams { shift_sd: 3.0, ..base.bayes }, ..base.clone() };
        assert_ne!(Method::Bayes.parameters(&bayes), Method::Bayes.parameters(&base));
        assert_ne!(Method::BayesSlow.parameters(&bayes), Method::BayesSlow.parameters(&base));
        assert_eq!(Method::Dqn.parameters(&bayes), Method::Dqn.parameters(&base));
        let seeded = MethodParams { seed: 9, ..base.clone() };
        assert_ne!(Method::PpoFresh.parameters(&seeded), Method::PpoFresh.parameters(&base));
        assert_eq!(Method::Perceptron.parameters(&seeded), Method::Perceptron.parameters(&base));
    }

    /// An `-index` name is its plain name seeing the point as a number: its key says so, its
    /// learned state is refused by the plain name in words, and the config's `observation` is
    /// what the plain names use.
    #[test]
    fn the_index_names_fix_the_observation() {
        use crate::decision::test_support::fly;
        let base = MethodParams::default();
        for m in Method::ALL.into_iter().filter(|m| m.observation().is_some()) {
            let plain: Method = m.name().trim_end_matches("-index").parse().unwrap();
            assert_eq!(plain.rl(), m.rl(), "{m}");
            assert_eq!(plain.observation(), None);
            let key = m.parameters(&base).to_string();
            assert!(key.contains(r#""observation":"index""#), "{m}: {key}");
            assert!(!plain.parameters(&base).to_string().contains("observation"), "{plain}");
        }
        let small = MethodParams {
            dqn: rl::dqn::DqnParams { timesteps: 300, learning_starts: 50, ..base.dqn.clone() },
            ..base.clone()
        };
        let mut index = Method::DqnIndex.build(line(4, 50.0), &small).unwrap();
        fly(&mut *index, 1, &[true, false, false, true]);
        let state = index.save().unwrap();
        let mut one_hot = Method::Dqn.build(line(4, 50.0), &small).unwrap();
        let err = one_hot.load(state.clone()).unwrap_err().to_string();
        assert!(
            err.contains(
                "q network: index (k + 2) over 4 points, 1 → 64 → 64 → 2 (relu), expected one-hot over 4 points"
            ),
            "{err}"
        );
        // The config's observation makes the plain name an index one.
        let configured = MethodParams {
            dqn: rl::dqn::DqnParams { observation: rl::Observation::Index, ..small.dqn.clone() },
            ..small.clone()
        };
        let mut plain_index = Method::Dqn.build(line(4, 50.0), &configured).unwrap();
        plain_index.load(state).unwrap();
    }

    /// A timing sample re-trains for a short stretch, in whole rollouts, and says how many times
    /// longer the real re-training is; the other methods are timed as they are.
    #[test]
    fn a_timing_sample_is_a_short_retraining_scaled_up() {
        let p = MethodParams::default();
        let (s, k) = Method::DqnReload.timing_sample(&p);
        assert_eq!((s.dqn.timesteps, k), (2_000, 50.0));
        // PPO: 10 000 timesteps are 5 rollouts of 2 048; the sample is one.
        let (s, k) = Method::PpoFreshIndex.timing_sample(&p);
        assert_eq!((s.ppo.timesteps, k), (2_048, 5.0));
        let (s, k) = Method::A2c.timing_sample(&p);
        assert_eq!((s.a2c.timesteps, k), (2_000, 50.0));
        // A re-training shorter than a sample is timed whole.
        let short = MethodParams { dqn: rl::dqn::DqnParams { timesteps: 300, ..p.dqn.clone() }, ..p.clone() };
        assert_eq!(Method::Dqn.timing_sample(&short).0.dqn.timesteps, 300);
        assert_eq!(Method::Dqn.timing_sample(&short).1, 1.0);
        let (s, k) = Method::Bayes.timing_sample(&p);
        assert_eq!((s.bayes, k), (p.bayes, 1.0));
    }

    #[test]
    fn the_slow_methods_are_those_that_need_a_speed_below_the_cruise_speed() {
        let mut g = line(3, 50.0);
        g.flight.cruise_speed = 0.9;
        let truth: Truth = Arc::new(|_| Some(vec![0.5; 3]));
        for m in Method::ALL {
            let built = m.build_with_truth(g.clone(), &MethodParams::default(), truth.clone());
            assert_eq!(built.is_err(), m.goes_slowly(), "{m}");
        }
    }
}
