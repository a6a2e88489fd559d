//! The agent: one decision method, its persisted state and its mission log, flying missions one
//! after another through the mission executor.
//!
//! It owns what must survive a restart. The state file always holds the method as it was after the
//! last completed mission; a mission that fails half-way is logged with its reason and the method is
//! rolled back to that file (or to a fresh method if there is none yet), so only missions flown to
//! the end are ever learned from or persisted. Rolling back from the file rather than from a copy
//! kept in memory spares the daemon a second copy of a large learner (a DQN replay buffer).

use std::path::Path;

use serde::Serialize;

use crate::decision::{self, DecisionError, DecisionMethod, Geometry, MethodParams};
use crate::flight::FlightModel;
use crate::mission::{self, MissionError, MissionReport};
use crate::payload::Payload;
use crate::plan::Route;
use crate::shutdown::Shutdown;
use crate::state::{Loaded, StateError, StateStore};
use crate::vehicle::{AbortAction, Vehicle, VehicleError};

/// Why the agent could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    State(#[from] StateError),
    #[error("method: {0}")]
    Method(#[from] DecisionError),
    #[error("mission {mission} aborted: {source}")]
    Aborted { mission: u64, source: MissionError },
}

/// One line of the mission log.
#[derive(Debug, Serialize)]
struct LogRecord<'a> {
    #[serde(flatten)]
    report: Option<&'a MissionReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    mission: Option<u64>,
    plan: &'a str,
    plan_fingerprint: String,
    /// Wall-clock end of the mission, seconds since the Unix epoch.
    finished_unix_s: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    aborted: Option<String>,
}

/// Where mission numbers go on when the learned state is set aside: after the highest mission
/// the log or the state knew, so no number repeats.
fn numbering_goes_on(store: &StateStore, known: u64) -> u64 {
    store.last_logged_mission().unwrap_or(0).max(known)
}

/// A decision method bound to its state directory.
pub struct Agent {
    route: Route,
    store: StateStore,
    method: Box<dyn DecisionMethod>,
    missions_completed: u64,
    /// How to build the method afresh: its name, geometry and parameters.
    fresh: (String, Geometry, MethodParams),
}

impl Agent {
    /// Builds `method_name` for `route` and restores what it learned before from `state_dir`. An
    /// unusable state file is moved aside (with a warning) and the method starts fresh.
    pub fn open(
        route: Route,
        flight: FlightModel,
        method_name: &str,
        params: &MethodParams,
        state_dir: &Path,
    ) -> Result<Self, AgentError> {
        let geometry = Geometry::from_route(&route, flight);
        let mut method = decision::by_name(method_name, geometry.clone(), params)?;
        let store = StateStore::open(state_dir, &route, method_name)?;
        let mut missions_completed = 0;
        match store.load()? {
            Loaded::Fresh => {
                tracing::info!(state = %store.state_file().display(), "no learned state yet: starting fresh")
            }
            Loaded::MovedAside { to, reason } => {
                missions_completed = numbering_goes_on(&store, 0);
                tracing::warn!(
                    state = %store.state_file().display(), moved_to = %to.display(), %reason,
                    next_mission = missions_completed + 1,
                    "unusable learned state moved aside: starting fresh (mission numbers go on from the log)"
                )
            }
            Loaded::State(stored) => match method.load(stored.learner) {
                Ok(()) => {
                    missions_completed = stored.missions_completed;
                    tracing::info!(
                        state = %store.state_file().display(), missions_completed,
                        "restored learned state"
                    );
                }
                Err(e) => {
                    let Loaded::MovedAside { to, .. } = store.move_aside(&e.to_string())? else {
                        unreachable!("move_aside always reports where it moved the file")
                    };
                    missions_completed = numbering_goes_on(&store, stored.missions_completed);
                    tracing::warn!(
                        moved_to = %to.display(), reason = %e, next_mission = missions_completed + 1,
                        "learned state does not fit: starting fresh (mission numbers go on)"
                    );
                }
            },
        }
        let fresh = (method_name.to_string(), geometry, params.clone());
        let mut agent = Agent { route, store, method, missions_completed, fresh };
        agent.report_interrupted()?;
        Ok(agent)
    }

    /// A previous run that was killed mid-mission left its in-flight note: say so, and log that
    /// mission as interrupted. Its learned state is untouched by construction (it is only written
    /// after a mission completes).
    fn report_interrupted(&mut self) -> Result<(), AgentError> {
        let Some(mission) = self.store.interrupted() else { return Ok(()) };
        if mission > self.missions_completed {
            tracing::warn!(
                mission,
                missions_completed = self.missions_completed,
                "the last run stopped during mission {mission} without finishing it (killed or crashed): \
                 nothing was learned from it; the learned state is as after mission {}",
                self.missions_completed
            );
            let reason = "interrupted: the agent stopped without finishing this mission (found at the next start)";
            self.store.append_log(&self.log_record(None, mission, Some(reason.to_string())))?;
        }
        self.store.landed()?;
        Ok(())
    }

    pub fn route(&self) -> &Route {
        &self.route
    }

    pub fn method(&self) -> &dyn DecisionMethod {
        self.method.as_ref()
    }

    pub fn store(&self) -> &StateStore {
        &self.store
    }

    /// The number the next mission will have (missions are counted from 1 across runs).
    pub fn next_mission(&self) -> u64 {
        self.missions_completed + 1
    }

    /// Flies the next mission, then persists the learned state and logs the mission.
    ///
    /// A mission that fails, or that `shutdown` interrupts, is logged with its reason and leaves the
    /// learned state as it was; the vehicle is then told `abort` (hold, RTL or land) — unless the
    /// failure was that somebody else took control or the link is gone, when the agent stops
    /// commanding altogether (SPEC §9).
    pub async fn fly<V: Vehicle, P: Payload>(
        &mut self,
        vehicle: &mut V,
        payload: &mut P,
        abort: AbortAction,
        shutdown: &mut Shutdown,
    ) -> Result<MissionReport, AgentError> {
        let mission = self.next_mission();
        self.store.taking_off(mission)?;
        tracing::info!(mission, method = self.method.name(), "mission starting");
        let flown = tokio::select! {
            result = mission::fly_mission(&self.route, vehicle, payload, self.method.as_mut(), mission) => result,
            signal = shutdown.wait() => Err(MissionError::Stopped(signal)),
        };
        match flown {
            Ok(report) => {
                self.missions_completed = mission;
                let state = self.store.envelope(self.missions_completed, self.method.save());
                self.store.save(&state)?;
                self.store.append_log(&self.log_record(Some(&report), mission, None))?;
                self.store.landed()?;
                crate::resources::release_free_memory();
                let usage = crate::resources::usage().map(|u| u.reported());
                tracing::info!(
                    mission,
                    peak_rss_mb = usage.map(|u| u.0),
                    rss_mb = usage.and_then(|u| u.1),
                    cpu_s = usage.map(|u| u.2),
                    time_s = report.mission_time_s,
                    stays = report.stays(),
                    goes = report.goes(),
                    slow_goes = report.slow_goes(),
                    events = report.events(),
                    returns = report.returns(),
                    "mission complete"
                );
                Ok(report)
            }
            Err(source) => {
                self.roll_back()?;
                tracing::error!(mission, reason = %source, "mission aborted; nothing learned from it");
                let hands_off = matches!(
                    source,
                    MissionError::Vehicle(VehicleError::Overridden(_) | VehicleError::LinkLost { .. })
                );
                let action = if hands_off { None } else { Some(abort) };
                if let Some(action) = action
                    && let Err(e) = vehicle.abort(action).await
                {
                    tracing::error!(%action, error = %e, "abort action failed");
                }
                let reason = format!("{source}{}", action.map(|a| format!(" (abort action: {a})")).unwrap_or_default());
                self.store.append_log(&self.log_record(None, mission, Some(reason)))?;
                self.store.landed()?;
                Err(AgentError::Aborted { mission, source })
            }
        }
    }

    /// Puts the method back as it was after the last completed mission: as saved, or fresh if
    /// nothing was saved yet.
    fn roll_back(&mut self) -> Result<(), AgentError> {
        let (name, geometry, params) = &self.fresh;
        self.method = decision::by_name(name, geometry.clone(), params)?;
        if let Loaded::State(stored) = self.store.load()? {
            self.method.load(stored.learner)?;
        }
        Ok(())
    }

    fn log_record<'a>(
        &'a self,
        report: Option<&'a MissionReport>,
        mission: u64,
        aborted: Option<String>,
    ) -> LogRecord<'a> {
        LogRecord {
            mission: report.is_none().then_some(mission),
            report,
            plan: &self.route.name,
            plan_fingerprint: self.route.fingerprint_hex(),
            finished_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            aborted,
        }
    }
}
