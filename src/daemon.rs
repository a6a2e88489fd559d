//! The daemon (docs/daemon.md#between-missions, docs/daemon.md#safety-and-failure-behaviour): missions flown through a real (or mock) autopilot, one after another,
//! with the between-missions safety policy — a vehicle the agent may have left in the air is seen
//! down before anything else (docs/daemon.md#never-abandoning-the-vehicle), a mission never starts
//! from a vehicle that is armed or flying, a mission given up after a link loss is never resumed,
//! and with `--start mission-start` every mission waits for the ground station's start.
//! `staygo-agent --autopilot mavlink` is this function with the configuration, the command payload
//! and a printer for the summaries.

use std::path::Path;

use crate::agent::{Agent, AgentError};
use crate::config::Config;
use crate::custody::{Custody, CustodyFile};
use crate::mission::{Flown, MissionError, MissionReport};
use crate::payload::Payload;
use crate::plan::{PlanError, PlanFile};
use crate::recovery::{self, Outcome, RecoveryError};
use crate::shutdown::Shutdown;
use crate::state::{DirLock, StateError};
use crate::vehicle::mavlink::download::MissionReadError;
use crate::vehicle::mavlink::tlog::{Tlog, TlogSettings};
use crate::vehicle::mavlink::{MavlinkVehicle, StartTrigger};
use crate::vehicle::{Vehicle, VehicleError};

/// Why the daemon stopped short of the missions it was asked to fly.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error("--method {0}: only the simulator knows the true event probabilities")]
    SimulationOnly(&'static str),
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error(transparent)]
    State(#[from] StateError),
    #[error(transparent)]
    Recovery(#[from] RecoveryError),
    #[error("stopped by {signal} {when}")]
    Stopped { signal: &'static str, when: String },
    /// The vehicle needed seeing to (brought down, or somebody else's); no new mission by itself.
    #[error(
        "{what}; not starting a new mission by itself (start again once the vehicle is checked, or use --start mission-start)"
    )]
    Recovered { what: String },
    #[error("not starting mission {mission}: {why}")]
    NotReady { mission: u64, why: String },
    /// The payload cannot run: found before anything was flown.
    #[error("{0}")]
    Payload(String),
    /// A mission was given up and there is nobody to say "go" again.
    #[error("mission {mission} aborted: {reason}")]
    Aborted { mission: u64, reason: String },
    /// The mission on the autopilot (`--mission autopilot`) cannot be read or flown.
    #[error(transparent)]
    Mission(#[from] MissionReadError),
}

/// Flies `config.agent.missions` missions (0: until stopped) of the plan in `plan_path` (read once
/// the vehicle is seen to: a vehicle left in the air is brought down even if the plan is broken) through
/// the autopilot `config.mavlink` names, with `payload`, calling `on_mission` with each mission's
/// report. Returns normally when the missions are flown or `shutdown` is requested.
pub async fn run<P: Payload>(
    config: &Config,
    plan_path: &Path,
    mut payload: P,
    shutdown: &mut Shutdown,
    mut on_mission: impl FnMut(&MissionReport),
) -> Result<(), DaemonError> {
    let method = config.agent.method;
    if method.needs_truth() {
        return Err(DaemonError::SimulationOnly(method.name()));
    }
    let mavlink = config.mavlink.clone();
    let stopped = |signal, when: &str| DaemonError::Stopped { signal, when: when.to_string() };
    // The state directory first: one agent per vehicle's files, and the vehicle's custody in them.
    let state_dir = &config.agent.state_dir;
    let lock = DirLock::acquire(state_dir)?;
    let custody = CustodyFile::at(state_dir);
    for killed in payload.take_over(state_dir) {
        tracing::warn!("killed {killed}: a payload command the last run left running");
    }
    let tlog = telemetry_log(config, state_dir);
    tlog.begin("start");
    let mut vehicle = tokio::select! {
        v = MavlinkVehicle::connect_recorded(mavlink.clone(), config.flight, tlog.clone()) => v?,
        signal = shutdown.wait() => return Err(stopped(signal, "before the autopilot was found")),
    };
    // Connected: systemd may count the service as started, and from now on restarts it if it
    // stops answering. Before the recovery, which may take the vehicle's whole way home: a start
    // timeout must not kill the agent that is bringing it down.
    crate::notify::say("READY=1");
    // Fed from this runtime, which runs the mission loop: a hung runtime stops feeding it.
    let _watchdog = crate::notify::watchdog_every().map(|every| {
        let feeding = tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                crate::notify::say("WATCHDOG=1");
            }
        });
        AbortOnDrop(feeding)
    });
    // Before anything else (the plan's home, the learned state, the payload): a vehicle this agent,
    // or an earlier run of it, may have left in the air. Nothing that is wrong on the ground may
    // stop this.
    let found = recovery::see_down(&mut vehicle, &custody, mavlink.abort_action, shutdown, "found at start").await?;
    // Fail on the ground: a payload that cannot run is found before anything is flown.
    for found in payload.ready(None).map_err(|e| DaemonError::Payload(e.to_string()))? {
        tracing::info!("{found}");
    }
    // The plan too is read only now: a plan file broken meanwhile must not keep the vehicle up.
    let from_autopilot = crate::plan::from_autopilot(plan_path);
    let plan = match from_autopilot {
        true => autopilot_plan(&mut vehicle, shutdown).await?,
        false => crate::plan::load(plan_path)?,
    };
    let route = route_of(&plan, &mut vehicle, shutdown, plan_path).await?;
    let key = crate::state::vehicle_key(vehicle.flavour().key(), vehicle.system_id(), vehicle.uid());
    let open = |lock, route: crate::plan::Route, payload: &mut P| -> Result<Agent, DaemonError> {
        let geometry = crate::decision::Geometry::from_route(&route, config.flight);
        let params = config.methods.clone();
        let fresh = Box::new(move || method.build(geometry.clone(), &params));
        let mut agent = Agent::open_locked(lock, route, config.flight, fresh, state_dir, &key)?;
        agent.calibrate_with(config.calibration);
        agent.battery_with(config.battery);
        agent.keep_custody(custody.clone());
        payload.outputs_for(&agent.store().plan_folder_name(), method.name());
        Ok(agent)
    };
    let mut agent = open(lock, route, &mut payload)?;
    // Now that an interrupted mission is logged (reconciled at open): stop if the vehicle needed
    // seeing to, rather than fly again by ourselves.
    if let Some(what) = found.eventful() {
        if mavlink.start == StartTrigger::Now {
            return Err(DaemonError::Recovered { what });
        }
        tracing::warn!("{what}; waiting for the ground station's start");
    }
    let mut flown = 0;
    let mut first = true;
    while config.agent.mission_count().is_none_or(|n| flown < n) {
        let first_iteration = std::mem::take(&mut first);
        if mavlink.start == StartTrigger::MissionStart && !first_iteration {
            tlog.begin("wait");
        }
        if mavlink.start == StartTrigger::Now
            && let Some(why) = vehicle.look().await.refusal()
        {
            return Err(DaemonError::NotReady { mission: agent.next_mission(), why });
        }
        if mavlink.start == StartTrigger::MissionStart {
            tokio::select! {
                started = vehicle.wait_mission_start() => started?,
                signal = shutdown.wait() => {
                    tracing::info!(signal, "stopping between missions");
                    return Ok(());
                }
            }
        }
        // Before every mission, never during one: the operator may have uploaded another. The
        // first mission of `--start now` follows the read at start at once: not read twice.
        if from_autopilot && !(first_iteration && mavlink.start == StartTrigger::Now) {
            match autopilot_plan(&mut vehicle, shutdown).await {
                Ok(plan) if plan.fingerprint() == agent.route().fingerprint => {}
                Ok(plan) => {
                    let route = route_of(&plan, &mut vehicle, shutdown, plan_path).await?;
                    let was = agent.route().points.len();
                    let progress = agent.progress().map(|p| p.mission);
                    agent = open(agent.into_lock(), route, &mut payload)?;
                    let folder = agent.store().plan_folder_name();
                    tracing::warn!(
                        "the autopilot's mission changed ({} points, was {was}): a new plan, learned apart in {folder}",
                        agent.route().points.len()
                    );
                    if let Some(mission) = progress {
                        tracing::warn!(
                            mission,
                            "mission {mission} was flown in part before a battery swap; its plan is no longer on the autopilot, so it is not continued"
                        );
                    }
                    vehicle.report(&format!("staygo: new mission: {} points", agent.route().points.len())).await;
                }
                Err(e) if mavlink.start == StartTrigger::Now => return Err(e),
                Err(e) => {
                    tracing::error!(error = %e, "not flying: the autopilot's mission cannot be used; waiting for the next mission start");
                    vehicle.report("staygo: not flying: mission unreadable").await;
                    continue;
                }
            }
        }
        let next = agent.progress().is_none().then(|| agent.next_mission());
        tlog.begin(&format!("mission-{}", agent.progress().map_or_else(|| agent.next_mission(), |p| p.mission)));
        if let Err(e) = payload.ready(next) {
            // Found between missions (a program removed, a full disk): nothing is flown.
            if mavlink.start == StartTrigger::Now {
                return Err(DaemonError::NotReady { mission: agent.next_mission(), why: e.to_string() });
            }
            tracing::error!(mission = agent.next_mission(), error = %e, "not flying: the payload cannot run; waiting for the next mission start");
            vehicle.report("staygo: not flying: payload cannot run").await;
            continue;
        }
        match agent.fly(&mut vehicle, &mut payload, mavlink.abort_action, shutdown).await {
            Ok(Flown::Done(report)) => on_mission(&report),
            Ok(Flown::Landed(progress)) => {
                // Not a mission flown: the next start continues this one after a battery swap.
                if mavlink.start == StartTrigger::Now {
                    tracing::warn!(
                        mission = progress.mission,
                        "landed for the battery; swap it and start the agent again to continue the mission"
                    );
                    return Ok(());
                }
                tracing::warn!(
                    mission = progress.mission,
                    "landed for the battery; waiting for the next mission start"
                );
                continue;
            }
            Err(AgentError::NotFlown { mission, reason }) if mavlink.start == StartTrigger::MissionStart => {
                tracing::warn!(mission, %reason, "waiting for the next mission start");
                // The pilot pressed start: say why nothing flies.
                vehicle.report(&format!("staygo: not flying: {reason}")).await;
                continue;
            }
            Err(AgentError::Aborted { mission, source }) => {
                if let Some(signal) = shutdown.requested() {
                    tracing::info!(mission, signal, "mission given up on request; exiting");
                    return Ok(());
                }
                let mut reason = source.to_string();
                let link_lost = matches!(source, MissionError::Vehicle(VehicleError::LinkLost { .. }));
                let back = if link_lost {
                    let back = tokio::select! {
                        back = vehicle.wait_link_back() => back,
                        signal = shutdown.wait() => {
                            let when = format!("while waiting for the link after mission {mission} aborted: {reason}");
                            return Err(stopped(signal, &when));
                        }
                    };
                    let news = back
                        .clone()
                        .unwrap_or_else(|| format!("the link is still down after {:.0} s", mavlink.link_wait_s));
                    tracing::warn!(mission, "{news}; the mission is not resumed");
                    reason = format!("{reason}; {news}; not resumed");
                    back
                } else {
                    None
                };
                // The vehicle is seen down: the abort action commanded is watched to the disarm
                // (with its fall-backs if it stalls), and a vehicle the lost link left hovering in
                // the agent's own mode is brought down. A takeover is left to whoever took it.
                let mut taken_over = matches!(source, MissionError::Vehicle(VehicleError::Overridden(_)));
                if back.is_some()
                    && let Some(why) = vehicle.sent_elsewhere_meanwhile()
                {
                    tracing::warn!(mission, "{why}: while the link was down; left to whoever did it");
                    custody.set(&Custody::HandedOver { why })?;
                    taken_over = true;
                }
                if !taken_over && (!link_lost || back.is_some()) {
                    let why = format!("mission {mission}: {reason}");
                    let outcome =
                        recovery::see_down(&mut vehicle, &custody, mavlink.abort_action, shutdown, &why).await?;
                    match outcome {
                        Outcome::OnGround { .. } => tracing::info!(mission, "the vehicle is down and disarmed"),
                        other => {
                            let what = other.eventful().unwrap_or_default();
                            reason = format!("{reason}; {what}");
                        }
                    }
                }
                // Never resume blindly: without a ground station to say "go", stop here.
                let last = config.agent.mission_count().is_some_and(|n| flown + 1 >= n);
                if mavlink.start == StartTrigger::Now || last {
                    return Err(DaemonError::Aborted { mission, reason });
                }
                tracing::warn!(mission, %reason, "waiting for the next mission start");
            }
            Err(e) => return Err(e.into()),
        }
        flown += 1;
    }
    Ok(())
}

/// The mission on the autopilot, as a plan (`--mission autopilot`), its notes said.
async fn autopilot_plan(vehicle: &mut MavlinkVehicle, shutdown: &mut Shutdown) -> Result<PlanFile, DaemonError> {
    let imported = tokio::select! {
        read = vehicle.read_plan(crate::plan::FROM_AUTOPILOT) => read?,
        signal = shutdown.wait() => {
            return Err(DaemonError::Stopped { signal, when: "while reading the autopilot's mission".into() });
        }
    };
    for note in &imported.notes {
        tracing::info!("{}: {note}", crate::plan_import::AUTOPILOT_SOURCE);
    }
    tracing::info!(
        points = imported.plan.points.len(),
        fingerprint = format!("{:016x}", imported.plan.fingerprint()),
        "the mission read from the autopilot: {} points",
        imported.plan.points.len()
    );
    Ok(imported.plan)
}

/// The route of `plan`, from the vehicle's home when the plan has none.
async fn route_of(
    plan: &PlanFile,
    vehicle: &mut MavlinkVehicle,
    shutdown: &mut Shutdown,
    plan_path: &Path,
) -> Result<crate::plan::Route, DaemonError> {
    let home = match plan.home {
        Some(_) => None,
        None => Some(tokio::select! {
            home = vehicle.wait_home() => home?,
            signal = shutdown.wait() => {
                return Err(DaemonError::Stopped { signal, when: "while waiting for the vehicle's home".into() });
            }
        }),
    };
    let file = match crate::plan::from_autopilot(plan_path) {
        true => std::path::PathBuf::from(crate::plan_import::AUTOPILOT_SOURCE),
        false => plan_path.to_path_buf(),
    };
    plan.route(home).map_err(|error| PlanError::Invalid { file, error }.into())
}

/// The telemetry log `mavlink.tlog` asks for, in `<state-dir>/tlog/`; off if not asked for, or
/// if its folder cannot be made (said: the log must never keep a vehicle from being seen to).
fn telemetry_log(config: &Config, state_dir: &Path) -> std::sync::Arc<Tlog> {
    if !config.mavlink.tlog {
        return Tlog::off();
    }
    let settings = TlogSettings {
        dir: state_dir.join("tlog"),
        max_bytes: config.mavlink.tlog_max_mb.saturating_mul(1_000_000),
        keep: usize::try_from(config.mavlink.tlog_keep).unwrap_or(usize::MAX),
        label: config.agent.method.name().to_string(),
    };
    Tlog::open(settings.clone()).unwrap_or_else(|e| {
        tracing::error!(
            "{}: cannot make the telemetry log's folder: {e}; flying without a telemetry log",
            settings.dir.display()
        );
        Tlog::off()
    })
}

/// A task that ends with the scope that started it.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
