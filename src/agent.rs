//! The agent: one decision method, its persisted state and its mission log, flying missions one
//! after another through the mission executor.
//!
//! It owns what must survive a restart, and keeps the learned state and the mission log in step
//! as a database keeps a table and its write-ahead log ([`crate::state`]): a mission learned from
//! is recorded in the log first, then saved in the state; at start the two are reconciled, with
//! the mission number as the key. A mission that fails half-way is logged with its reason and the
//! method is rolled back to the state file (or to a fresh method if there is none yet), so only
//! missions flown to the end are ever learned from. Rolling back from the file rather than from a
//! copy kept in memory spares the daemon a second copy of a large learner (a DQN replay buffer).
//! Mission numbers strictly increase: an aborted or interrupted mission keeps its number.
//!
//! It also keeps the vehicle's flight-time calibration (docs/calibration.md), apart from the
//! method's state: each mission is flown with the calibration in force, and its measured legs are
//! added after it.

use std::path::Path;

use crate::battery::BatteryParams;
use crate::calibration::{Calibration, CalibrationParams, LegTime, Prediction};
use crate::custody::{Custody, CustodyFile};
use crate::decision::{DecisionError, DecisionMethod, Geometry, Method, MethodParams, MissionBrief};
use crate::flight::FlightModel;
use crate::logs::round;
use crate::mission::{self, BatteryPlan, FlightRecord, Flown, MissionError, MissionReport, Progress};
use crate::payload::Payload;
use crate::payload::sim::Truth;
use crate::plan::Route;
use crate::shutdown::Shutdown;
use crate::state::{DirLock, Loaded, MissionRecord, Outcome, StateError, StateStore, StoredState, unix_now};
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
    /// The vehicle was not asked to take off (the battery cannot fly the next point and back):
    /// nothing was flown, logged or lost.
    #[error("mission {mission} not flown: {reason}")]
    NotFlown { mission: u64, reason: String },
    /// The mission was flown, but its record could not be written (a full disk, say): nothing was
    /// learned from it, and the next start logs it.
    #[error("mission {mission} was flown but could not be recorded: {source}; nothing was learned from it")]
    Unrecorded { mission: u64, source: StateError },
    /// The mission's record was written but the disk did not confirm it (fsync failed): whether it
    /// is there is not known until the next start, which learns it from the log if it is, and
    /// logs it as interrupted if not.
    #[error(
        "mission {mission} was flown and its record written, but the disk did not confirm it: {source}; the next start learns it from the mission log if the record is there, and logs it as interrupted if not"
    )]
    Unconfirmed { mission: u64, source: StateError },
    /// Mission numbers would pass the limit a state may hold.
    #[error(
        "mission {mission} would pass the limit of {} missions a state directory holds: reset the learned state (move the plan's folder aside)",
        crate::mission::MAX_MISSION
    )]
    TooManyMissions { mission: u64 },
    /// The mission was learned from and logged, but the state could not be saved: the next start
    /// learns it again from the log.
    #[error(
        "mission {mission} was learned from and logged, but the learned state could not be saved: {source}; the next start learns it again from the mission log"
    )]
    Unsaved { mission: u64, source: StateError },
}

/// Feeds a mission's recorded outcomes through `method` as the mission loop did when it was flown:
/// the same calls in the same order, with the decisions and events of the record. The methods are
/// deterministic given their state and these calls, so this gives the state the mission left.
fn relearn(method: &mut dyn DecisionMethod, record: &MissionRecord, proc_t: f64) -> Result<(), DecisionError> {
    replay_points(method, record, proc_t)?;
    method.mission_end();
    Ok(())
}

/// The calls of [`relearn`] up to the last point, without `mission_end`: a mission begun.
fn replay_points(method: &mut dyn DecisionMethod, record: &MissionRecord, proc_t: f64) -> Result<(), DecisionError> {
    method.mission_begin(&MissionBrief { mission: record.mission, scale: record.scale })?;
    for (i, point) in record.points.iter().enumerate() {
        let Some(decided) = point.decision else { continue };
        let again = method.decide(i, proc_t);
        if again != decided {
            tracing::debug!(mission = record.mission, point = %point.id, ?decided, ?again, "relearning: decision differs");
        }
        if let Some(event) = point.event {
            method.feedback(i, decided, event);
        }
    }
    Ok(())
}

/// The calibration file of before calibrations were kept per vehicle mixed the simulator's flights
/// with the autopilots' (issue 26, item 11): it is renamed aside, once, and no vehicle uses it.
fn set_unkeyed_calibration_aside(state_dir: &Path) {
    let old = state_dir.join(crate::state::UNKEYED_CALIBRATION);
    if old.is_file() {
        let to = old.with_extension("json.before-per-vehicle");
        match std::fs::rename(&old, &to) {
            Ok(()) => tracing::warn!(
                file = %old.display(), moved_to = %to.display(),
                "the flight-time calibration is kept per vehicle now; the old one, which mixed the simulator's flights with the vehicle's, is set aside and not used"
            ),
            Err(e) => {
                tracing::warn!(file = %old.display(), error = %e, "the old flight-time calibration could not be set aside")
            }
        }
    }
}

/// Builds a fresh decision method.
pub type MethodFactory = Box<dyn Fn() -> Result<Box<dyn DecisionMethod>, DecisionError> + Send>;

/// A decision method bound to its state directory.
pub struct Agent {
    route: Route,
    store: StateStore,
    method: Box<dyn DecisionMethod>,
    /// Missions learned from.
    missions_completed: u64,
    /// The number of the last mission learned from (0: none).
    last_learned: u64,
    /// The number the next mission gets.
    next_mission: u64,
    /// Builds the method afresh (for a fresh start and for rolling back).
    fresh: MethodFactory,
    /// The configured flight model, and the vehicle's calibration of it.
    flight: FlightModel,
    calibration: Calibration,
    calibration_params: CalibrationParams,
    /// `[battery]`, and the mission between two flights, if one is (docs/battery.md).
    battery: BatteryParams,
    progress: Option<Progress>,
    /// What the last mission flown to the end saved against staying everywhere, s (said at the
    /// next mission's start).
    last_saved: Option<f64>,
    /// Who has the vehicle, kept by the daemon (docs/daemon.md#never-abandoning-the-vehicle); the
    /// simulator's vehicle needs none.
    custody: Option<CustodyFile>,
    /// Held while the agent lives: one agent per state directory.
    _lock: DirLock,
}

impl Agent {
    /// Builds `method` for `route` (the reference, `knowledgeable`, needs the simulation's
    /// `truth`), locks `state_dir`, restores what the method learned before,
    /// and reconciles the state with the mission log (see [`crate::state`]). An unusable state file
    /// is moved aside (with a warning) and the method starts fresh.
    pub fn open(
        route: Route,
        flight: FlightModel,
        method: Method,
        params: &MethodParams,
        truth: Option<Truth>,
        state_dir: &Path,
    ) -> Result<Self, AgentError> {
        let geometry = Geometry::from_route(&route, flight);
        let params = params.clone();
        let fresh = move || match &truth {
            Some(truth) => method.build_with_truth(geometry.clone(), &params, truth.clone()),
            None => method.build(geometry.clone(), &params),
        };
        Self::open_with(route, flight, Box::new(fresh), state_dir)
    }

    /// [`Agent::open`] with any method: `fresh` builds it.
    pub fn open_with(
        route: Route,
        flight: FlightModel,
        fresh: MethodFactory,
        state_dir: &Path,
    ) -> Result<Self, AgentError> {
        let lock = DirLock::acquire(state_dir)?;
        Self::open_locked(lock, route, flight, fresh, state_dir, crate::state::SIMULATOR)
    }

    /// [`Agent::open_with`] on a state directory whose lock the caller already holds (the daemon
    /// takes it before it connects, to see to the vehicle first), with the calibration of the
    /// vehicle `vehicle` ([`crate::state::vehicle_key`]; the simulator's is
    /// [`crate::state::SIMULATOR`]).
    pub fn open_locked(
        lock: DirLock,
        route: Route,
        flight: FlightModel,
        fresh: MethodFactory,
        state_dir: &Path,
        vehicle: &str,
    ) -> Result<Self, AgentError> {
        let method = fresh()?;
        let store = StateStore::open(state_dir, &route, method.name(), vehicle)?;
        set_unkeyed_calibration_aside(state_dir);
        let calibration = store.load_calibration()?;
        tracing::info!(
            vehicle,
            file = %store.calibration_file().display(),
            flights = calibration.flights,
            legs = calibration.legs.len(),
            fly_backs = calibration.fly_backs.len(),
            take_offs = calibration.take_offs.len(),
            landings = calibration.landings.len(),
            drains = calibration.drains.0.len(),
            "the flight-time calibration of vehicle {vehicle}: {} legs, {} fly-backs measured",
            calibration.legs.len(),
            calibration.fly_backs.len()
        );
        let mut agent = Agent {
            route,
            store,
            method,
            missions_completed: 0,
            last_learned: 0,
            next_mission: 1,
            fresh,
            flight,
            calibration,
            calibration_params: CalibrationParams::default(),
            battery: BatteryParams::default(),
            progress: None,
            last_saved: None,
            custody: None,
            _lock: lock,
        };
        let trusted = agent.restore()?;
        let progress = agent.store.load_progress()?;
        if let (Some(p), Some(note)) = (&progress, agent.store.interrupted())
            && note == p.mission
            && agent.store.interrupted_flight() <= p.flights.len()
        {
            // That flight landed and its progress was kept; only its note was left behind.
            agent.store.landed()?;
        }
        agent.reconcile(trusted)?;
        if let Some(p) = progress {
            agent.resume(p)?;
        }
        agent.last_saved = crate::report::last_saved(agent.store.log_file(), &agent.route, agent.flight);
        Ok(agent)
    }

    /// Loads the state file into the method; says whether the state is one the log's records may
    /// be learned into (restored, or none yet), rather than one set aside.
    fn restore(&mut self) -> Result<bool, AgentError> {
        let store = &self.store;
        match store.load()? {
            Loaded::Fresh => {
                tracing::info!(state = %store.state_file().display(), "no learned state yet: starting fresh");
                Ok(true)
            }
            Loaded::MovedAside { to, reason } => {
                tracing::warn!(
                    state = %store.state_file().display(), moved_to = %to.display(), %reason,
                    "unusable learned state moved aside: starting fresh (mission numbers go on from the log)"
                );
                Ok(false)
            }
            Loaded::State(stored) => match self.method.load(stored.learner) {
                Ok(()) => {
                    self.missions_completed = stored.missions_completed;
                    self.last_learned = stored.last_mission;
                    tracing::info!(
                        state = %store.state_file().display(), missions_completed = stored.missions_completed,
                        last_mission = stored.last_mission, "restored learned state"
                    );
                    Ok(true)
                }
                Err(e) => {
                    let Loaded::MovedAside { to, .. } = store.move_aside(&e.to_string())? else {
                        unreachable!("move_aside always reports where it moved the file")
                    };
                    self.roll_back()?;
                    self.last_learned = stored.last_mission;
                    tracing::warn!(
                        moved_to = %to.display(), reason = %e,
                        "learned state does not fit: starting fresh (mission numbers go on)"
                    );
                    Ok(false)
                }
            },
        }
    }

    /// Repairs what a crash left between the log and the state, and says what it found: a record
    /// cut short, a mission logged but not saved, a mission in flight never recorded.
    fn reconcile(&mut self, trusted: bool) -> Result<(), AgentError> {
        let tail = self.store.reconcile_log()?;
        if tail.removed_bytes > 0 {
            tracing::warn!(
                log = %self.store.log_file().display(), bytes = tail.removed_bytes,
                "the mission log ended in a record cut short (the agent stopped while writing it): removed"
            );
        }
        let mut logged = tail.last_mission.unwrap_or(0);
        if let Some(record) = tail.last_learned.filter(|r| r.mission > self.last_learned) {
            if trusted && record.state_before == self.last_learned {
                self.learn_again(&record)?;
            } else {
                tracing::warn!(
                    mission = record.mission,
                    state_has = self.last_learned,
                    "the mission log says mission {} was learned from, but the learned state, set aside or from \
                     another run, does not hold it: what it learned is lost",
                    record.mission
                );
            }
        }
        if let Some(note) = self.store.interrupted() {
            let after = logged.max(self.last_learned);
            if note == 0 || note > after {
                let mission = if note == 0 { after + 1 } else { note };
                let reason = self.store.unrecorded_reason().unwrap_or_else(|| {
                    "interrupted: the agent stopped during this mission (killed, crashed or lost power) and never \
                     recorded it; found at the next start"
                        .to_string()
                });
                tracing::warn!(
                    mission,
                    last_learned = self.last_learned,
                    "the last run stopped during mission {mission} without recording it: nothing was learned from it; \
                     logged as interrupted ({reason})"
                );
                let outcome = Outcome::Interrupted;
                self.store.append_log(&self.record(mission, outcome, None, Some(reason)))?;
                logged = mission;
            } else {
                tracing::info!(mission = note, "the last run stopped after recording mission {note}: nothing was lost");
            }
            self.store.landed()?;
        }
        self.next_mission = logged.max(self.last_learned) + 1;
        Ok(())
    }

    /// Takes up a mission a previous run left between two flights: the method sees its points
    /// again (the same calls as when they were flown), and the next flight continues it. A mission
    /// the log has closed meanwhile (interrupted in the air, say) is not taken up.
    fn resume(&mut self, progress: Progress) -> Result<(), AgentError> {
        if let Err(problem) = progress.check(&self.route) {
            tracing::warn!(
                progress = %self.store.progress_file().display(), %problem,
                "the progress of a mission between flights does not fit the plan: that mission is given up"
            );
            self.store.remove_progress()?;
            return Ok(());
        }
        if progress.mission < self.next_mission {
            tracing::warn!(
                mission = progress.mission,
                "the mission left between flights was given up (its flight was interrupted): not continued"
            );
            self.store.remove_progress()?;
            return Ok(());
        }
        let record = MissionRecord {
            points: progress.points.clone(),
            scale: progress.scale,
            ..self.record(progress.mission, Outcome::Learned, None, None)
        };
        replay_points(self.method.as_mut(), &record, self.route.timing.proc_t)?;
        tracing::info!(
            mission = progress.mission,
            flights = progress.flights.len(),
            next_point = %self.route.points[progress.points.len()].id,
            "a mission is between flights: the next start continues it"
        );
        self.next_mission = progress.mission + 1;
        self.progress = Some(progress);
        Ok(())
    }

    /// Learns the mission `record` logged, which the state does not hold yet (the agent stopped
    /// between recording it and saving the state), and saves the state.
    fn learn_again(&mut self, record: &MissionRecord) -> Result<(), AgentError> {
        relearn(self.method.as_mut(), record, self.route.timing.proc_t)?;
        let state = self.envelope(self.missions_completed + 1, record.mission)?;
        self.store.save(&state)?;
        self.missions_completed += 1;
        self.last_learned = record.mission;
        tracing::warn!(
            mission = record.mission,
            "mission {} was learned from and logged, but the agent stopped before saving the learned state: \
             learned it again from its record in the mission log",
            record.mission
        );
        Ok(())
    }

    /// The state file's contents for the method as it is now.
    fn envelope(&self, missions_completed: u64, last_mission: u64) -> Result<StoredState, DecisionError> {
        Ok(self.store.envelope(missions_completed, last_mission, self.method.save()?))
    }

    /// Gives the state directory's lock back, for an agent of another plan in the same
    /// directory (`--mission autopilot`, when the mission uploaded changes).
    pub fn into_lock(self) -> DirLock {
        self._lock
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
        self.next_mission
    }

    /// Missions learned from, across runs.
    pub fn missions_completed(&self) -> u64 {
        self.missions_completed
    }

    /// How the calibration is used (`[calibration]`); on, with the defaults, unless told.
    pub fn calibrate_with(&mut self, params: CalibrationParams) {
        self.calibration_params = params;
    }

    /// Keeps the vehicle's custody in `file` around every flight: flying from before arming, handed
    /// over or being brought down when a flight fails, cleared once landed.
    pub fn keep_custody(&mut self, file: CustodyFile) {
        self.custody = Some(file);
    }

    /// The battery's reserve and prior drain (`[battery]`); the defaults unless told.
    pub fn battery_with(&mut self, params: BatteryParams) {
        self.battery = params;
    }

    /// The mission between two flights, if one is: the next [`Agent::fly`] continues it.
    pub fn progress(&self) -> Option<&Progress> {
        self.progress.as_ref()
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// What the next mission's decisions assume of the flight times.
    pub fn prediction(&self) -> Prediction {
        Prediction { flight: self.flight, scale: self.calibration.scale(&self.calibration_params) }
    }

    /// Adds a flown mission's legs to the calibration and saves it. A calibration that cannot be
    /// saved is only a warning: the mission is recorded all the same, and the legs are in its record.
    fn calibrate_from(&mut self, mission: u64, legs: &[LegTime], flight: Option<&FlightRecord>) {
        self.calibration.add(legs, &self.calibration_params);
        if let Some(f) = flight
            && let (Some(start), Some(end), Some(span)) = (f.battery_start_pct, f.battery_end_pct, f.battery_span_s)
        {
            // A sample describes its own flight: never a span longer than it.
            if span <= f.time_s + 1.0 {
                self.calibration.drains.add(start, end, span, &self.battery);
            } else {
                tracing::warn!(
                    span_s = round(span, 1),
                    flight_s = round(f.time_s, 1),
                    "a battery span longer than its flight: not learned from"
                );
            }
        }
        if let Err(e) = self.store.save_calibration(&self.calibration) {
            tracing::warn!(error = %e, "the flight-time calibration could not be saved");
        }
        let scale = self.calibration.scale(&self.calibration_params);
        tracing::info!(
            mission,
            drain_pct_s = round(self.calibration.drains.estimate(&self.battery), 4),
            leg_factor = round(scale.leg, 3),
            fly_back_factor = round(scale.ret, 3),
            legs = self.calibration.legs.len(),
            fly_backs = self.calibration.fly_backs.len(),
            "flight times calibrated"
        );
    }

    /// Flies the next mission, then records it in the log and, if it was learned from, saves the
    /// learned state.
    ///
    /// A mission that fails, or that `shutdown` interrupts, is logged with its reason and leaves the
    /// learned state as it was; the vehicle is then told `abort` (hold, RTL or land) — unless the
    /// failure was that somebody else took control or the link is gone, when the agent stops
    /// commanding altogether (docs/state.md#crash-safety-the-write-ahead-log).
    pub async fn fly<V: Vehicle, P: Payload>(
        &mut self,
        vehicle: &mut V,
        payload: &mut P,
        abort: AbortAction,
        shutdown: &mut Shutdown,
    ) -> Result<Flown, AgentError> {
        let resumed = self.progress.take();
        let mission = resumed.as_ref().map_or(self.next_mission, |p| p.mission);
        if mission > crate::mission::MAX_MISSION {
            self.progress = resumed;
            return Err(AgentError::TooManyMissions { mission });
        }
        let flight = resumed.as_ref().map_or(1, |p| p.flights.len() + 1);
        // Every flight of a mission decides with the calibration it started with.
        let prediction = match &resumed {
            Some(p) => Prediction { flight: self.flight, scale: p.scale },
            None => self.prediction(),
        };
        let battery = self.battery.enabled.then(|| BatteryPlan {
            reserve_pct: self.battery.reserve_pct,
            drain_pct_s: self.calibration.drains.estimate(&self.battery),
        });
        let from = resumed.as_ref().map_or(0, |p| p.points.len());
        if let Err(reason) = mission::take_off_check(&self.route, &prediction, battery, vehicle.battery(), from) {
            // Nothing was flown: the mission waits, as it was, for a battery that can.
            self.progress = resumed;
            tracing::error!(mission, flight, %reason, "not taking off");
            return Err(AgentError::NotFlown { mission, reason: format!("battery: {reason}") });
        }
        if let Some(custody) = &self.custody {
            // Before arming: whatever crashes from now on, the next start looks for the vehicle.
            custody.set(&Custody::Flying { mission, flight })?;
        }
        self.store.taking_off_for(mission, flight)?;
        // The number is used from now on, whatever becomes of the mission.
        self.next_mission = self.next_mission.max(mission + 1);
        if resumed.is_none() {
            // For the ground station: which plan, which mission, and what the last one saved.
            let last = self.last_saved.map(|s| format!(", last {}", crate::report::saved_words(s))).unwrap_or_default();
            vehicle.report(&format!("staygo: {} mission {mission}{last}", self.route.name)).await;
        }
        let progress = resumed.unwrap_or_else(|| Progress::new(mission, prediction.scale));
        let timed_before = progress.legs.len();
        tracing::info!(
            mission,
            flight,
            from_point = progress.points.len(),
            method = self.method.name(),
            leg_factor = round(prediction.scale.leg, 3),
            fly_back_factor = round(prediction.scale.ret, 3),
            battery_pct = vehicle.battery().map(|b| round(b, 1)),
            drain_pct_s = battery.map(|b| round(b.drain_pct_s, 4)),
            "mission starting"
        );
        let flown = tokio::select! {
            result = mission::fly_flight(&self.route, &prediction, battery, vehicle, payload, self.method.as_mut(), progress) => result,
            signal = shutdown.wait() => Err(MissionError::Stopped(signal)),
        };
        if flown.is_ok() {
            // Landed and disarmed.
            self.set_custody(None);
        }
        match flown {
            Ok(Flown::Landed(progress)) => {
                self.calibrate_from(mission, &progress.legs[timed_before..], progress.flights.last());
                self.store.save_progress(&progress)?;
                self.store.landed()?;
                tracing::warn!(
                    mission,
                    flight,
                    points_done = progress.points.len(),
                    next_point = %self.route.points[progress.points.len()].id,
                    battery_pct = progress.flights.last().and_then(|f| f.battery_end_pct).map(|b| round(b, 1)),
                    "landed for the battery: the next start continues the mission at the next point"
                );
                self.progress = Some(progress.clone());
                Ok(Flown::Landed(progress))
            }
            Ok(Flown::Done(report)) => {
                self.calibrate_from(mission, &report.legs[timed_before..], report.flights.last());
                self.learn_from(&report)?;
                let scaled = Prediction { flight: self.flight, scale: report.scale };
                self.last_saved = crate::report::staying_s(&self.route, &scaled, &report.points)
                    .map(|staying| staying - report.mission_time_s);
                self.store.remove_progress()?;
                crate::resources::release_free_memory();
                let usage = crate::resources::usage().map(|u| u.reported());
                tracing::info!(
                    mission,
                    peak_rss_mb = usage.map(|u| u.0),
                    rss_mb = usage.and_then(|u| u.1),
                    cpu_s = usage.map(|u| round(u.2, 2)),
                    time_s = round(report.mission_time_s, 1),
                    stays = report.stays(),
                    goes = report.goes(),
                    slow_goes = report.slow_goes(),
                    events = report.events(),
                    returns = report.returns(),
                    flights = report.flights.len(),
                    "mission complete"
                );
                Ok(Flown::Done(report))
            }
            Err(source) => {
                self.roll_back()?;
                self.store.remove_progress()?;
                tracing::error!(mission, reason = %source, "mission aborted; nothing learned from it");
                let hands_off = matches!(
                    source,
                    MissionError::Vehicle(VehicleError::Overridden(_) | VehicleError::LinkLost { .. })
                );
                let action = if hands_off { None } else { Some(abort) };
                match (&source, action) {
                    (MissionError::Vehicle(VehicleError::Overridden(why)), _) => {
                        self.set_custody(Some(Custody::HandedOver { why: why.clone() }));
                    }
                    // Flying, as far as anyone knows: the next start looks.
                    (_, None) => {}
                    (_, Some(action)) => self.set_custody(Some(Custody::BringingDown {
                        action,
                        why: format!("mission {mission}: {source}"),
                    })),
                }
                if let Some(action) = action
                    && let Err(e) = vehicle.abort(action).await
                {
                    tracing::error!(%action, error = %e, "abort action failed");
                }
                vehicle.report(&format!("staygo: mission {mission} aborted: {source}")).await;
                let reason = format!("{source}{}", action.map(|a| format!(" (abort action: {a})")).unwrap_or_default());
                let record = self.record(mission, Outcome::Aborted, None, Some(reason));
                self.record_or_note(record).map_err(|source| AgentError::Unrecorded { mission, source })?;
                self.store.landed()?;
                Err(AgentError::Aborted { mission, source })
            }
        }
    }

    /// Records the vehicle's custody, if kept (`None`: on the ground). A failure to write it never
    /// stops the agent from commanding the vehicle: it is said, and the next start goes by the
    /// vehicle's own state.
    fn set_custody(&self, custody: Option<Custody>) {
        let Some(file) = &self.custody else { return };
        let done = match &custody {
            Some(c) => file.set(c),
            None => file.clear(),
        };
        if let Err(e) = done {
            tracing::error!(error = %e, custody = ?custody, "the vehicle's custody could not be recorded");
        }
    }

    /// A mission flown to the end: record it in the log (the write-ahead record), then save the
    /// state; or, if the learner diverged, keep the last good state and record why.
    fn learn_from(&mut self, report: &MissionReport) -> Result<(), AgentError> {
        let mission = report.mission;
        match self.envelope(self.missions_completed + 1, mission) {
            Ok(state) => {
                let record = self.record(mission, Outcome::Learned, Some(report), None);
                if let Err(source) = self.record_or_note(record) {
                    self.roll_back()?;
                    return Err(match &source {
                        StateError::Io { action: "cannot fsync", .. } => AgentError::Unconfirmed { mission, source },
                        _ => AgentError::Unrecorded { mission, source },
                    });
                }
                self.store.save(&state).map_err(|source| AgentError::Unsaved { mission, source })?;
                self.missions_completed += 1;
                self.last_learned = mission;
            }
            Err(e) => {
                self.roll_back()?;
                let reason = format!("{e}: not saved; the learned state of mission {} is kept", self.last_learned);
                tracing::error!(mission, %reason, "the learner diverged: nothing learned from this mission");
                let record = self.record(mission, Outcome::NotLearned, Some(report), Some(reason));
                self.record_or_note(record).map_err(|source| AgentError::Unrecorded { mission, source })?;
            }
        }
        self.store.landed()?;
        Ok(())
    }

    /// Appends `record` to the log; if it cannot be (a full disk), notes why in the in-flight note,
    /// so that the next start can say so when it logs the mission.
    fn record_or_note(&self, record: MissionRecord) -> Result<(), StateError> {
        self.store.append_log(&record).inspect_err(|e| self.store.note_unrecorded(&e.to_string()))
    }

    /// Puts the method back as it was after the last mission learned from: as saved, or fresh if
    /// nothing was saved yet.
    fn roll_back(&mut self) -> Result<(), AgentError> {
        self.method = (self.fresh)()?;
        if let Loaded::State(stored) = self.store.load()? {
            self.method.load(stored.learner)?;
        }
        Ok(())
    }

    fn record(
        &self,
        mission: u64,
        outcome: Outcome,
        report: Option<&MissionReport>,
        reason: Option<String>,
    ) -> MissionRecord {
        MissionRecord {
            mission,
            method: self.method.name().to_string(),
            outcome,
            learned: outcome == Outcome::Learned,
            state_before: self.last_learned,
            mission_time_s: report.map(|r| r.mission_time_s),
            predicted_time_s: report.and_then(|r| r.predicted_time_s),
            scale: report.map(|r| r.scale).unwrap_or_default(),
            points: report.map(|r| r.points.clone()).unwrap_or_default(),
            legs: report.map(|r| r.legs.clone()).unwrap_or_default(),
            flights: report.map(|r| r.flights.clone()).filter(|f| f.len() > 1).unwrap_or_default(),
            reason,
            plan: self.route.name.clone(),
            plan_fingerprint: self.route.fingerprint_hex(),
            finished_unix_s: unix_now(),
        }
    }
}

/// Replays the learned missions of a mission log into a fresh `method`, in order: what the state
/// must then hold (tests check state ≡ log with it).
pub fn replay_log(method: &mut dyn DecisionMethod, log: &str, proc_t: f64) -> Result<u64, DecisionError> {
    let mut learned = 0;
    for line in log.lines() {
        let Ok(record) = serde_json::from_str::<MissionRecord>(line) else { continue };
        if record.outcome == Outcome::Learned {
            relearn(method, &record, proc_t)?;
            learned += 1;
        }
    }
    Ok(learned)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::VirtualClock;
    use crate::decision::{Decision, save_versioned};
    use crate::payload::sim::{EventSource, SimPayload};
    use crate::vehicle::sim::SimVehicle;

    /// A learner whose estimate blows up to NaN in mission 2 (a DQN with a huge rate).
    #[derive(serde::Serialize, serde::Deserialize)]
    struct Diverging {
        estimate: f64,
        missions: u64,
    }

    impl DecisionMethod for Diverging {
        fn name(&self) -> &'static str {
            "diverging"
        }
        fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
            self.missions = brief.mission;
            Ok(())
        }
        fn decide(&mut self, _: usize, _: f64) -> Decision {
            Decision::Stay
        }
        fn feedback(&mut self, _: usize, _: Decision, _: bool) {}
        fn mission_end(&mut self) {
            self.estimate = if self.missions == 2 { f64::NAN } else { self.estimate + 1.0 };
        }
        fn save(&self) -> Result<serde_json::Value, DecisionError> {
            save_versioned(1, self)
        }
        fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
            *self = crate::decision::load_versioned(1, state)?;
            Ok(())
        }
    }

    fn route() -> Route {
        let text = r#"{"name": "t", "home": {"lat": 52.0, "lon": 5.0}, "altitude": 20,
            "points": [{"lat": 52.0005, "lon": 5.0}, {"lat": 52.001, "lon": 5.0}]}"#;
        crate::plan::parse(Path::new("p"), text).unwrap().route(None).unwrap()
    }

    fn diverging() -> MethodFactory {
        Box::new(|| Ok(Box::new(Diverging { estimate: 0.0, missions: 0 })))
    }

    fn fly_one(agent: &mut Agent) -> MissionReport {
        fly_one_as(agent, &crate::vehicle::sim::SimFlight::default())
    }

    fn fly_one_as(agent: &mut Agent, sim: &crate::vehicle::sim::SimFlight) -> MissionReport {
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone()).flying_as(sim);
        let source = EventSource::Probabilities { p: vec![0.5; 2], seed: 1 };
        let mut payload = SimPayload::new(clock, agent.route().timing, source);
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        match runtime.block_on(agent.fly(&mut vehicle, &mut payload, AbortAction::Rtl, &mut Shutdown::never())).unwrap()
        {
            Flown::Done(report) => report,
            Flown::Landed(p) => panic!("landed for the battery: {p:?}"),
        }
    }

    #[test]
    fn a_diverged_learner_is_never_saved_and_the_last_good_state_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let mut agent = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        fly_one(&mut agent);
        let good = std::fs::read_to_string(agent.store().state_file()).unwrap();
        fly_one(&mut agent);
        assert_eq!(std::fs::read_to_string(agent.store().state_file()).unwrap(), good, "the NaN state was saved");
        assert_eq!(agent.missions_completed(), 1);
        let log = std::fs::read_to_string(agent.store().log_file()).unwrap();
        let second: MissionRecord = serde_json::from_str(log.lines().nth(1).unwrap()).unwrap();
        assert_eq!((second.mission, second.outcome, second.learned), (2, Outcome::NotLearned, false));
        let reason = second.reason.unwrap();
        assert!(reason.contains("the learner diverged: estimate is not a finite number"), "{reason}");
        assert!(reason.contains("the learned state of mission 1 is kept"), "{reason}");
        // The method was rolled back: the next mission learns from the good state, and the state
        // reads back at the next start.
        fly_one(&mut agent);
        assert_eq!(agent.missions_completed(), 2);
        drop(agent);
        let reopened = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        assert_eq!((reopened.missions_completed(), reopened.next_mission()), (2, 4));
    }

    /// Mission numbers stop at the limit a state holds: the mission past it is refused, nothing is
    /// written, and the state is not set aside (issue 26, item 15: the agent wrote past its own
    /// limit, then refused its own state).
    #[test]
    fn no_mission_is_numbered_past_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let mut agent = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        fly_one(&mut agent);
        let state = agent.store().state_file().to_path_buf();
        let mut stored: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
        stored["last_mission"] = crate::mission::MAX_MISSION.into();
        std::fs::write(&state, stored.to_string()).unwrap();
        drop(agent);
        let mut agent = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        assert_eq!(agent.next_mission(), crate::mission::MAX_MISSION + 1);
        let log = std::fs::read_to_string(agent.store().log_file()).unwrap();
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
        let mut payload =
            SimPayload::new(clock, agent.route().timing, EventSource::Probabilities { p: vec![0.5; 2], seed: 1 });
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let flown = runtime.block_on(agent.fly(&mut vehicle, &mut payload, AbortAction::Rtl, &mut Shutdown::never()));
        let e = flown.unwrap_err().to_string();
        assert!(e.contains("would pass the limit of 1000000000 missions"), "{e}");
        assert_eq!(std::fs::read_to_string(agent.store().log_file()).unwrap(), log, "nothing logged");
        drop(agent);
        let reopened = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        assert_eq!(reopened.missions_completed(), 1, "the state is kept, not set aside");
    }

    /// The calibration belongs to the vehicle: a mission of one method calibrates the next
    /// method's decisions, and it reads back after a restart.
    #[test]
    fn the_calibration_outlives_a_change_of_method() {
        let dir = tempfile::tempdir().unwrap();
        let slow = FlightModel { cruise_speed: 2.0, ..FlightModel::default() };
        let sim = crate::vehicle::sim::SimFlight { flight: Some(slow), arrival_hold_s: 2.0, battery_s: 0.0 };
        let params = CalibrationParams { min_samples: 2, ..CalibrationParams::default() };
        let mut agent = Agent::open_with(route(), FlightModel::default(), diverging(), dir.path()).unwrap();
        agent.calibrate_with(params);
        assert_eq!(agent.prediction().scale, Default::default());
        // It stays at both points: the take-off, home → 1 → 2 → home, the landing.
        let report = fly_one_as(&mut agent, &sim);
        assert_eq!(report.legs.len(), 5);
        let scale = agent.prediction().scale;
        assert!(scale.leg > 1.5 && scale.ret == 1.0 && scale.take_off == 1.0, "{scale:?}");
        drop(agent);
        let two_bit = Box::new(|| {
            Method::TwoBit.build(Geometry::from_route(&route(), FlightModel::default()), &MethodParams::default())
        });
        let mut other = Agent::open_with(route(), FlightModel::default(), two_bit, dir.path()).unwrap();
        other.calibrate_with(params);
        assert_eq!(other.prediction().scale, scale);
        assert_eq!(other.calibration().flights, 1);
        let report = fly_one_as(&mut other, &sim);
        assert_eq!(report.scale, scale, "the second method flew with the first one's calibration");
        other.calibrate_with(CalibrationParams { enabled: false, ..params });
        assert_eq!(other.prediction().scale, Default::default(), "off: the bare model");
    }
}
