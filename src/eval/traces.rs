//! Event traces of the evaluation (docs/results.md#the-evaluations-setup): for each scenario and run, the events are drawn once,
//! offline, from the scenario's probabilities, stored, and replayed to every method, so every method
//! meets exactly the same events.
//!
//! Files: `<dir>/<scenario>/run-NN.csv` in the [`EventTrace`] format (one row per mission).

use std::path::{Path, PathBuf};

use crate::eval::scenarios::Scenario;
use crate::payload::sim::draw_events;
use crate::plan::fnv1a64;
use crate::seed::mission_seed;
use crate::trace::EventTrace;

/// Draws run `run`'s events for `scenario` from `seed`: the same seed gives the same events on
/// every machine and whatever the number of threads.
pub fn draw(scenario: &Scenario, seed: u64, run: usize) -> Vec<Vec<bool>> {
    let run_seed = mission_seed(seed ^ fnv1a64(scenario.name.as_bytes()), run as u64 + 1);
    scenario.missions.iter().enumerate().map(|(k, p)| draw_events(p, run_seed, k as u64 + 1)).collect()
}

/// Where run `run` of `scenario` is stored under `dir`.
pub fn path(dir: &Path, scenario: &str, run: usize) -> PathBuf {
    dir.join(scenario).join(format!("run-{:02}.csv", run + 1))
}

/// Stores a run's events.
pub fn write(dir: &Path, scenario: &str, run: usize, ids: &[String], events: &[Vec<bool>]) -> std::io::Result<()> {
    let file = path(dir, scenario, run);
    if let Some(parent) = file.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let trace = EventTrace { points: ids.to_vec(), missions: events.to_vec() };
    std::fs::write(file, trace.to_csv())
}

/// Reads a stored run, checking it fits the scenario and the plan.
pub fn load(dir: &Path, scenario: &Scenario, run: usize, ids: &[String]) -> Result<Vec<Vec<bool>>, String> {
    let file = path(dir, &scenario.name, run);
    let trace = EventTrace::load(&file).map_err(|e| e.to_string())?;
    if trace.points != ids {
        return Err(format!("{}: line 1: the points are not the plan's", file.display()));
    }
    if trace.missions.len() != scenario.missions.len() {
        return Err(format!(
            "{}: {} missions, scenario {} has {}",
            file.display(),
            trace.missions.len(),
            scenario.name,
            scenario.missions.len()
        ));
    }
    Ok(trace.missions)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        Scenario { name: "s".into(), description: String::new(), missions: vec![vec![0.5; 200]; 3] }
    }

    #[test]
    fn draws_are_per_run_and_reproducible() {
        let s = scenario();
        assert_eq!(draw(&s, 1, 0), draw(&s, 1, 0));
        assert_ne!(draw(&s, 1, 0), draw(&s, 1, 1));
        assert_ne!(draw(&s, 1, 0), draw(&s, 2, 0));
        assert_ne!(draw(&s, 1, 0)[0], draw(&s, 1, 0)[1]);
    }

    #[test]
    fn stored_runs_replay() {
        let s = scenario();
        let dir = tempfile::tempdir().unwrap();
        let ids: Vec<String> = (0..200).map(|i| format!("p{i}")).collect();
        let events = draw(&s, 9, 4);
        write(dir.path(), "s", 4, &ids, &events).unwrap();
        assert_eq!(load(dir.path(), &s, 4, &ids).unwrap(), events);
        assert!(load(dir.path(), &s, 5, &ids).is_err());
        assert!(load(dir.path(), &s, 4, &ids[1..]).is_err());
    }
}
