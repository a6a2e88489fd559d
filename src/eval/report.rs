//! The evaluation's outputs: the study-style table (`table.md`), every figure of it in
//! `summary.json`, and one CSV per scenario with the per-mission averages.
//!
//! Nothing here depends on the machine or the number of threads (no timings, no paths), so the same
//! seed gives byte-identical files.

use std::fmt::Write as _;

use serde::Serialize;

use crate::calibration::CalibrationParams;
use crate::eval::metrics::{Figures, Series};
use crate::vehicle::sim::SimFlight;

/// One scenario's results, every method.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioResult {
    pub scenario: String,
    pub description: String,
    pub missions: usize,
    pub series: Vec<Series>,
    pub figures: Vec<(String, Figures)>,
}

/// Everything `summary.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub seed: u64,
    /// The traces folder the events were replayed from (`--traces`): then `seed` drew nothing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replayed: Option<String>,
    /// How the simulated vehicle flew, when not as the flight model (`[sim.vehicle]`).
    #[serde(skip_serializing_if = "SimFlight::is_model")]
    pub vehicle: SimFlight,
    /// The calibration the decisions used (`--calibrate`), if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationParams>,
    pub runs: usize,
    pub plan: String,
    pub methods: Vec<String>,
    pub scenarios: Vec<ScenarioSummary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScenarioSummary {
    pub scenario: String,
    pub missions: usize,
    pub results: Vec<MethodFigures>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MethodFigures {
    pub method: String,
    #[serde(flatten)]
    pub figures: Figures,
}

pub fn summary(seed: u64, runs: usize, plan: &str, methods: &[String], results: &[ScenarioResult]) -> Summary {
    Summary {
        seed,
        replayed: None,
        vehicle: SimFlight::default(),
        calibration: None,
        runs,
        plan: plan.to_string(),
        methods: methods.to_vec(),
        scenarios: results
            .iter()
            .map(|r| ScenarioSummary {
                scenario: r.scenario.clone(),
                missions: r.missions,
                results: r.figures.iter().map(|(m, f)| MethodFigures { method: m.clone(), figures: *f }).collect(),
            })
            .collect(),
    }
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

/// A Markdown table: one row per method, one column per scenario, `cell` of each figure.
fn method_table(summary: &Summary, cell: impl Fn(&Figures) -> String) -> String {
    let mut out = String::from("| method |");
    for s in &summary.scenarios {
        let _ = write!(out, " {} |", s.scenario);
    }
    out.push_str("\n|---|");
    out.push_str(&"---|".repeat(summary.scenarios.len()));
    out.push('\n');
    for method in &summary.methods {
        let _ = write!(out, "| {method} |");
        for s in &summary.scenarios {
            match s.results.iter().find(|r| &r.method == method) {
                // Missions 2..N of a one-mission scenario are none: no figure, not a 0.
                Some(_) if s.missions < 2 => out.push_str(" n/a |"),
                Some(r) => {
                    let _ = write!(out, " {} |", cell(&r.figures));
                }
                None => out.push_str(" – |"),
            }
        }
        out.push('\n');
    }
    out
}

/// Methods × scenarios, "max / median" time increase vs knowledgeable, like the study's table, then
/// the mean opposite decisions.
pub fn table(summary: &Summary) -> String {
    let events = match &summary.replayed {
        Some(dir) => format!("events replayed from {dir}"),
        None => format!("seed {}", summary.seed),
    };
    let mut flown = String::new();
    if !summary.vehicle.is_model() {
        flown.push_str(" The simulated vehicle flies otherwise than the flight model ([sim.vehicle]).");
    }
    if summary.calibration.is_some() {
        flown.push_str(" Decisions use the flight model calibrated by flying (--calibrate).");
    }
    let mut out = format!(
        "# Mission-time increase vs knowledgeable: max / median over missions 2..N\n\n\
         {} runs per scenario, {events}, plan {}.{flown}\n\n{}\n\
         Mean opposite decisions per mission (of the points), missions 2..N:\n\n{}\n\
         Uniform missions: the same decision at every point, and in brackets those where knowledgeable's \
         decisions differed between points (a constant, not a learner), missions 2..N:\n\n{}",
        summary.runs,
        summary.plan,
        method_table(summary, |f| format!("{} / {}", pct(f.max_increase), pct(f.median_increase))),
        method_table(summary, |f| format!("{:.1}", f.mean_opposite)),
        method_table(summary, |f| format!("{:.0} % ({:.0} %)", 100.0 * f.uniform, 100.0 * f.uniform_alone)),
    );
    if !flown.is_empty() {
        // knowledgeable weighs the times it assumes, so the increases compare methods within this
        // setup only; the mission time itself compares setups.
        let _ = write!(
            out,
            "\nMean mission time, s, missions 2..N:\n\n{}",
            method_table(summary, |f| format!("{:.1}", f.mean_time_s))
        );
    }
    out
}

/// Per mission: each method's mean opposite decisions and mean increase.
pub fn csv(result: &ScenarioResult) -> String {
    let mut out = String::from("mission");
    for s in &result.series {
        // The increase in percent, as in the table: a bare fraction beside a table in % misleads.
        let _ = write!(out, ",{m}_opposite,{m}_increase_pct", m = s.method);
    }
    out.push('\n');
    for k in 0..result.missions {
        let _ = write!(out, "{}", k + 1);
        for s in &result.series {
            let _ = write!(out, ",{:.4},{:.4}", s.opposite[k], 100.0 * s.increase[k]);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A summary of one scenario of `missions` missions, where `methods` were asked for and only
    /// the first has figures.
    fn one_scenario(missions: usize, methods: &[&str], figures: Figures) -> Summary {
        Summary {
            seed: 1,
            replayed: None,
            vehicle: SimFlight::default(),
            calibration: None,
            runs: 20,
            plan: "grid9x9".into(),
            methods: methods.iter().map(|m| m.to_string()).collect(),
            scenarios: vec![ScenarioSummary {
                scenario: "A-fast".into(),
                missions,
                results: vec![MethodFigures { method: methods[0].into(), figures }],
            }],
        }
    }

    #[test]
    fn the_table_has_a_row_per_method_and_a_column_per_scenario() {
        let f = Figures {
            max_increase: 0.123,
            median_increase: 0.0456,
            mean_increase: 0.05,
            mean_opposite: 3.25,
            mean_time_s: 2500.0,
            uniform: 0.25,
            uniform_alone: 0.1,
        };
        let t = table(&one_scenario(41, &["2bit", "go"], f));
        assert!(t.contains("| method | A-fast |"), "{t}");
        assert!(t.contains("| 2bit | 12.3 % / 4.6 % |"), "{t}");
        assert!(t.contains("| go | – |"), "{t}");
        assert!(t.contains("| 2bit | 3.2 |") || t.contains("| 2bit | 3.3 |"), "{t}");
        assert!(t.contains("Uniform missions") && t.contains("| 2bit | 25 % (10 %) |"), "{t}");
        // The study's setup: no mission times (the increase compares within it).
        assert!(!t.contains("Mean mission time") && !t.contains("calibrated"), "{t}");
        // Another setup says so, and adds the mean mission time, which compares across setups.
        let mut other = one_scenario(41, &["2bit", "go"], f);
        other.calibration = Some(CalibrationParams::default());
        other.vehicle = SimFlight { arrival_hold_s: 3.0, ..SimFlight::default() };
        let t = table(&other);
        assert!(t.contains("flies otherwise than the flight model") && t.contains("calibrated by flying"), "{t}");
        assert!(t.contains("Mean mission time, s, missions 2..N:") && t.contains("| 2bit | 2500.0 |"), "{t}");
    }

    #[test]
    fn a_one_mission_scenario_has_no_figures_to_show() {
        let f = Figures {
            max_increase: 0.0,
            median_increase: 0.0,
            mean_increase: 0.0,
            mean_opposite: 0.0,
            mean_time_s: 0.0,
            uniform: 0.0,
            uniform_alone: 0.0,
        };
        let t = table(&one_scenario(1, &["go"], f));
        assert!(t.contains("| go | n/a |") && !t.contains("0.0 %"), "{t}");
    }

    #[test]
    fn the_csv_says_its_units() {
        let series = crate::eval::metrics::Series {
            method: "go".into(),
            opposite: vec![2.0],
            increase: vec![0.0525],
            time_s: vec![1000.0],
            uniform: vec![1.0],
            uniform_alone: vec![0.0],
        };
        let r = ScenarioResult {
            scenario: "s".into(),
            description: String::new(),
            missions: 1,
            series: vec![series],
            figures: Vec::new(),
        };
        assert_eq!(csv(&r), "mission,go_opposite,go_increase_pct\n1,2.0000,5.2500\n");
    }
}
