//! Parameter sweeps behind documented defaults: the regression baseline's window, depth and
//! anomaly threshold over the study's scenarios, and what the third decision (go slowly) saves by
//! event probability. `staygo-agent sweep …` prints what these return.

use crate::decision::go_slow::{self, GoSlowParams, SlowSpeed};
use crate::decision::{Decision, Geometry, Method, MethodParams, RegressionParams, TunedRegressionParams};
use crate::eval::{EvalError, Experiment, metrics, scenarios, study_route};
use crate::flight::FlightModel;

/// The regression grid: window × depth × threshold (window 0: every mission since the last reset;
/// depth 0: unlimited; threshold 2.0: the anomaly detector never fires).
pub const REGRESSION_GRID: ([usize; 5], [usize; 5], [f64; 4]) =
    ([0, 5, 10, 20, 40], [0, 1, 2, 3, 5], [0.4, 0.5, 0.6, 2.0]);

/// Sweeps the regression baseline's parameters over the study's four scenarios (`runs` runs of
/// events drawn with `seed`: not the evaluation's, so the defaults are not tuned on the events they
/// are judged on) and ranks them by the mean, over the scenarios, of (max + median) increase.
/// Returns the table in Markdown.
pub fn regression(runs: usize, seed: u64, threads: usize) -> Result<String, EvalError> {
    let route = study_route();
    let flight = FlightModel::default();
    let geometry = Geometry::from_route(&route, flight);
    let rings = scenarios::rings(&geometry.positions);
    let chosen: Vec<_> = scenarios::STUDY.iter().filter_map(|n| scenarios::builtin(n, &rings, seed)).collect();
    let exp = Experiment {
        route,
        flight,
        vehicle: Default::default(),
        calibration: None,
        params: MethodParams::default(),
        scenarios: chosen,
        methods: vec![Method::RegressionTuned],
        runs,
        seed,
        threads,
        traces: None,
        resume: false,
        merge: false,
    };
    let inputs = exp.inputs(None)?;
    let reference = exp.fly(&inputs, &[Method::REFERENCE], &MethodParams::default(), None)?;
    let mut rows = Vec::new();
    let (windows, depths, thresholds) = REGRESSION_GRID;
    for window in windows {
        for max_depth in depths {
            for anomaly_threshold in thresholds {
                let params = MethodParams {
                    regression_tuned: TunedRegressionParams(RegressionParams { window, max_depth, anomaly_threshold }),
                    ..MethodParams::default()
                };
                let flown = exp.fly(&inputs, &[Method::RegressionTuned], &params, None)?;
                let figs: Vec<metrics::Figures> = (0..exp.scenarios.len())
                    .map(|s| {
                        let runs: Vec<&[_]> = flown[s][0].iter().map(Vec::as_slice).collect();
                        let refr: Vec<&[_]> = reference[s][0].iter().map(Vec::as_slice).collect();
                        metrics::figures(&metrics::series("regression-tuned", &runs, &refr))
                    })
                    .collect();
                let score =
                    figs.iter().map(|f| (f.max_increase + f.median_increase) / 2.0).sum::<f64>() / figs.len() as f64;
                rows.push((score, window, max_depth, anomaly_threshold, figs));
            }
        }
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut table = format!(
        "# Regression baseline sweep: {runs} runs, seed {seed}, study scenarios\n\n\
         Score: mean over the scenarios of (max + median) / 2 mission-time increase vs knowledgeable.\n\
         Window 0 = every mission since the last reset; depth 0 = unlimited (the last outcome);\n\
         threshold 2.0 = the anomaly detector never fires.\n\n\
         | rank | window | max_depth | anomaly_threshold | score | {} |\n|---|---|---|---|---|{}\n",
        exp.scenarios.iter().map(|s| format!("{} max / median", s.name)).collect::<Vec<_>>().join(" | "),
        "---|".repeat(exp.scenarios.len())
    );
    for (rank, (score, w, d, t, figs)) in rows.iter().enumerate() {
        let cells: Vec<String> = figs
            .iter()
            .map(|f| format!("{:.1} % / {:.1} %", 100.0 * f.max_increase, 100.0 * f.median_increase))
            .collect();
        table.push_str(&format!(
            "| {} | {w} | {d} | {t} | {:.2} % | {} |\n",
            rank + 1,
            100.0 * score,
            cells.join(" | ")
        ));
    }
    Ok(table)
}

/// The slow speeds a go-slow sweep tries: every multiple of `step` m/s below the cruise speed, or
/// (`None`) the configured ones. `Err` is the problem with `step`.
pub fn slow_speeds(flight: FlightModel, params: &GoSlowParams, step: Option<f64>) -> Result<Vec<SlowSpeed>, String> {
    match step {
        Some(step) if step.is_finite() && step >= 0.01 && step < flight.cruise_speed => {
            let n = (flight.cruise_speed / step).ceil() as usize;
            Ok(GoSlowParams { speeds: (1..n).map(|k| k as f64 * step).collect() }.slow_speeds(flight.cruise_speed))
        }
        Some(step) => Err(format!("{step} must be at least 0.01 and below the cruise speed {}", flight.cruise_speed)),
        None => Ok(params.slow_speeds(flight.cruise_speed)),
    }
}

/// By event probability (every `p_step`), the expected cost of stay, go and the best slow go on a
/// `leg` metres long with `proc_t` seconds of processing, and what the three-way choice saves over
/// the two-way one (docs/go-slow.md), as Markdown.
pub fn go_slow(flight: FlightModel, leg: f64, proc_t: f64, speeds: &[SlowSpeed], p_step: f64) -> String {
    let steps = (1.0 / p_step).round() as usize;
    let ps: Vec<f64> = (0..=steps).map(|k| (k as f64 * p_step).min(1.0)).collect();
    let rows = go_slow::sweep(flight, leg, proc_t, speeds, &ps);
    let mut out = format!(
        "# Go slowly: expected cost per point, {leg} m leg, procT {proc_t} s, cruise {} m/s, a = {} m/s², {} slow speeds\n\n",
        flight.cruise_speed,
        flight.acceleration,
        speeds.len()
    );
    out.push_str("| p | stay s | go s | best slow go | three-way | saves s |\n|---|---|---|---|---|---|\n");
    for r in &rows {
        let best = match r.best {
            Decision::Stay => "stay".to_string(),
            Decision::Go => "go".to_string(),
            Decision::GoSlow(v) => format!("go at {} m/s", v.m_s()),
        };
        out.push_str(&format!(
            "| {:.4} | {:.4} | {:.4} | {} m/s: {:.4} | {best} | {:.4} |\n",
            r.p,
            r.stay,
            r.go,
            r.slow.0.m_s(),
            r.slow.1,
            r.gain
        ));
    }
    let wins: Vec<_> = rows.iter().filter(|r| r.gain > 0.0).collect();
    match (wins.first(), wins.last(), wins.iter().max_by(|a, b| a.gain.total_cmp(&b.gain))) {
        (Some(lo), Some(hi), Some(top)) => out.push_str(&format!(
            "\nA slow go is the cheapest for p in [{:.4}, {:.4}]; at most {:.4} s saved per point (p = {:.4}, {:.3} % of the two-way cost).\n",
            lo.p,
            hi.p,
            top.gain,
            top.p,
            100.0 * top.gain / top.stay.min(top.go)
        )),
        _ => out.push_str("\nA slow go is never the cheapest at these probabilities.\n"),
    }
    out
}
