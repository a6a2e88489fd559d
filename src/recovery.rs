//! Never abandoning the vehicle (docs/daemon.md#never-abandoning-the-vehicle): the daemon's policy,
//! at every start and after every mission given up, for a vehicle the agent may have left in the
//! air.
//!
//! From the custody file and what the vehicle says ([`custody::verdict`]) it brings the vehicle
//! down (the abort action and its fall-backs), sees a return through to the disarm, or leaves the
//! vehicle to whoever flies it. The custody is written before every command and cleared only once
//! the vehicle is disarmed: killed at any step, the next start takes over where this one stopped.

use crate::custody::{self, Custody, CustodyFile, Found, Verdict};
use crate::shutdown::Shutdown;
use crate::state::StateError;
use crate::vehicle::mavlink::{MavlinkVehicle, Watched};
use crate::vehicle::{AbortAction, ModeKind, Vehicle, VehicleError};

/// How long to wait for the vehicle's home before a return is watched without it, s (wall clock).
const HOME_WAIT_S: f64 = 10.0;

/// What became of the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Disarmed on the ground; what the agent had to do to get it there, if anything.
    OnGround { brought_down: Option<String> },
    /// Somebody else flies it (a pilot, a failsafe that took it over): left alone.
    LeftAlone(String),
    /// Armed, and never the agent's.
    NotOurs(String),
    /// The autopilot's own failsafe brings it down and it is taking longer than the flight model
    /// says: watched, never commanded; the custody stays for the next start.
    StillComingDown(String),
    /// The link went down before the vehicle did: the custody stays for the next start.
    LinkDown(String),
}

impl Outcome {
    /// Whether anything was left for the agent to do (a mission is then not started by itself).
    pub fn eventful(&self) -> Option<String> {
        match self {
            Outcome::OnGround { brought_down } => brought_down.clone(),
            Outcome::LeftAlone(w) | Outcome::NotOurs(w) | Outcome::StillComingDown(w) | Outcome::LinkDown(w) => {
                Some(w.clone())
            }
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecoveryError {
    #[error(transparent)]
    State(#[from] StateError),
    #[error("stopped by {0} while bringing the vehicle down (the next start goes on with it)")]
    Stopped(&'static str),
}

/// The command that goes on from a stalled `commanded` one: a return that does not come home
/// lands, a landing that does not come down holds, and a hold tries the abort action again.
fn after_stall(commanded: AbortAction, configured: AbortAction) -> AbortAction {
    match commanded {
        AbortAction::Rtl => AbortAction::Land,
        AbortAction::Land => AbortAction::Hold,
        AbortAction::Hold => configured,
    }
}

/// Sees the vehicle down, or leaves it to whoever flies it (see the module's comment). `action` is
/// the configured abort action; `why` says what happened, for the custody file.
pub async fn see_down(
    vehicle: &mut MavlinkVehicle,
    custody: &CustodyFile,
    action: AbortAction,
    shutdown: &mut Shutdown,
    why: &str,
) -> Result<Outcome, RecoveryError> {
    let mut did: Option<String> = None;
    // What to command next, after a stall of the last command.
    let mut next: Option<AbortAction> = None;
    loop {
        let seen = vehicle.look().await;
        let found = custody.read();
        if let Found::Unreadable(problem) = &found {
            tracing::warn!(%problem, "the custody file cannot be read: taking the vehicle as possibly abandoned");
        }
        let mut verdict = custody::verdict(&found, seen.facts());
        if next.is_some() && verdict == (Verdict::Returning { ours: true }) {
            verdict = Verdict::Abandoned;
        }
        let commanded = match verdict {
            Verdict::OnGround => {
                if did.is_some() {
                    tracing::warn!(vehicle = %seen.words(), "the vehicle is down and disarmed");
                    vehicle.report("staygo: vehicle down and disarmed").await;
                } else if !matches!(found, Found::Nothing) {
                    tracing::info!(vehicle = %seen.words(), "the vehicle is disarmed: nothing left to bring down");
                }
                if !matches!(found, Found::Nothing) {
                    custody.clear()?;
                }
                return Ok(Outcome::OnGround { brought_down: did });
            }
            Verdict::LeaveAlone(reason) => {
                if !matches!(found, Found::Custody(Custody::HandedOver { .. })) {
                    custody.set(&Custody::HandedOver { why: reason.clone() })?;
                }
                let words = format!("the vehicle is {}: {reason}; left to whoever flies it", seen.words());
                tracing::warn!("{words}");
                return Ok(Outcome::LeftAlone(words));
            }
            Verdict::NotOurs => return Ok(Outcome::NotOurs(format!("the vehicle is {}", seen.words()))),
            Verdict::Abandoned => {
                let a = next.take().unwrap_or(action);
                custody.set(&Custody::BringingDown { action, why: why.to_string() })?;
                if did.is_none() {
                    tracing::warn!(
                        vehicle = %seen.words(), %action, found = ?found,
                        "the vehicle is {} with nobody flying it ({why}): abandoned; bringing it down with {action}",
                        seen.words()
                    );
                    vehicle.report(&format!("staygo: vehicle left in the air: {action}")).await;
                    did = Some(format!("the vehicle was {}: abandoned", seen.words()));
                }
                vehicle.wait_for_home(HOME_WAIT_S).await;
                vehicle.take_charge();
                match vehicle.bring_down(a).await {
                    Ok(taken) => {
                        crate::state::crash_point("recovery.commanded");
                        did = did.map(|d| format!("{d}; brought down with {taken}"));
                        Some(taken)
                    }
                    Err(VehicleError::Refused { why, .. }) => {
                        tracing::error!(reason = %why, "nothing the agent commands brings the vehicle down; trying again");
                        Some(AbortAction::Hold)
                    }
                    Err(VehicleError::Overridden(reason)) => {
                        custody.set(&Custody::HandedOver { why: reason })?;
                        continue;
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "bringing the vehicle down failed");
                        None
                    }
                }
            }
            Verdict::Returning { ours } => {
                if did.is_none() {
                    let whose = if ours { "the agent's" } else { "the autopilot's" };
                    tracing::warn!(vehicle = %seen.words(), "the vehicle is coming down ({whose} command): seeing it to the ground");
                    did = Some(format!("the vehicle was {}: seen down", seen.words()));
                }
                vehicle.wait_for_home(HOME_WAIT_S).await;
                if ours {
                    vehicle.take_charge();
                    Some(if seen.kind == ModeKind::Landing { AbortAction::Land } else { AbortAction::Rtl })
                } else {
                    None
                }
            }
        };
        let watched = tokio::select! {
            w = vehicle.watch_down(commanded) => w,
            signal = shutdown.wait() => return Err(RecoveryError::Stopped(signal)),
        };
        match watched {
            Watched::Down => {}
            Watched::TakenOver(reason) => {
                tracing::warn!(%reason, "somebody else took the vehicle while the agent brought it down");
                custody.set(&Custody::HandedOver { why: reason })?;
            }
            Watched::Stalled { secs } => match commanded {
                Some(c) => {
                    let then = after_stall(c, action);
                    if c != AbortAction::Hold {
                        tracing::error!(commanded = %c, secs = secs.round(), "the vehicle is not coming down: {then} next");
                        vehicle.report(&format!("staygo: {c} stalled; trying {then}")).await;
                    }
                    next = Some(then);
                }
                None => {
                    let words = format!(
                        "the vehicle is still coming down by the autopilot's own failsafe after {secs:.0} s: {}",
                        vehicle.look().await.words()
                    );
                    tracing::warn!("{words}; not commanded");
                    return Ok(Outcome::StillComingDown(words));
                }
            },
            Watched::LinkLost => match vehicle.wait_link_back().await {
                Some(news) => tracing::warn!("{news}; going on bringing the vehicle down"),
                None => {
                    let words =
                        "the link to the autopilot is down: whether the vehicle is down is not known".to_string();
                    tracing::error!("{words}; the next start looks again");
                    return Ok(Outcome::LinkDown(words));
                }
            },
        }
    }
}
