//! The mission protocol's download (docs/daemon.md#the-mission-from-the-autopilot): the mission
//! the operator uploaded from the ground station, read from the autopilot as a ground station
//! reads it.
//!
//! `MISSION_REQUEST_LIST` → `MISSION_COUNT`, then each item by `MISSION_REQUEST_INT` →
//! `MISSION_ITEM_INT`, then `MISSION_ACK`. A request left unanswered for [`ITEM_TIMEOUT`] is sent
//! again, up to [`RETRIES`] times, as the protocol's documentation says; an autopilot that answers
//! `MISSION_REQUEST_INT` with nothing at all is asked with the older `MISSION_REQUEST`, and
//! either answer (`MISSION_ITEM_INT`, `MISSION_ITEM`) is taken. A `MISSION_ACK` with an error
//! ends the download with its reason.

// MISSION_REQUEST and MISSION_ITEM are deprecated; they are used on purpose, for the autopilots
// that still speak them.
#![allow(deprecated)]

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    MISSION_ACK_DATA, MISSION_REQUEST_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA, MavMessage,
    MavMissionResult, MavMissionType,
};
use tokio::sync::broadcast;

use super::MavlinkVehicle;
use crate::plan_import::{AutopilotItem, ImportError, Imported};
use crate::vehicle::VehicleError;

/// Why the autopilot's mission cannot be flown.
#[derive(Debug, thiserror::Error)]
pub enum MissionReadError {
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    #[error(transparent)]
    Import(#[from] ImportError),
    #[error(
        "the autopilot holds no mission: upload one from the ground station (QGroundControl: Plan, Upload; Mission Planner: Write WPs)"
    )]
    Empty,
}

/// How long an answer may take before the request is sent again (the mission protocol's default).
pub const ITEM_TIMEOUT: Duration = Duration::from_millis(1500);
/// Resends of an unanswered request before the download is given up.
pub const RETRIES: u32 = 5;

/// Which request asks for an item.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ask {
    Int,
    /// The deprecated float form, for an autopilot that never answered the first.
    Float,
}

impl MavlinkVehicle {
    /// Whether the downloaded mission's item 0 is the vehicle's home (ArduPilot's is).
    pub fn mission_home_first(&self) -> bool {
        self.flavour.steps().mission_home_first()
    }

    /// The autopilot's mission as a plan named `name`, converted as `plan import` converts a
    /// `.waypoints` file ([`crate::plan_import::from_autopilot`]), with the notes on what it leaves out.
    pub async fn read_plan(&mut self, name: &str) -> Result<Imported, MissionReadError> {
        let items = self.download_mission().await?;
        let home_first = self.mission_home_first();
        if items.len() <= usize::from(home_first) {
            return Err(MissionReadError::Empty);
        }
        Ok(crate::plan_import::from_autopilot(&items, home_first, name)?)
    }

    /// Downloads the autopilot's mission, items in order (ArduPilot's item 0 is its home).
    pub async fn download_mission(&mut self) -> Result<Vec<AutopilotItem>, VehicleError> {
        let mut heard = self.link.subscribe();
        let (system, component) = self.autopilot;
        let fail = |why: String| VehicleError::Link(format!("reading the mission from the autopilot: {why}"));
        let list = MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: system,
            target_component: component,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        });
        let count = self
            .ask(&list, &mut heard, |m| match m {
                MavMessage::MISSION_COUNT(c) if c.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION => {
                    Some(c.count)
                }
                _ => None,
            })
            .await
            .map_err(|why| fail(format!("{why} to MISSION_REQUEST_LIST")))?;
        let mut items = Vec::with_capacity(usize::from(count));
        let mut ask = Ask::Int;
        for seq in 0..count {
            let item = loop {
                let request = match ask {
                    Ask::Int => MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                        seq,
                        target_system: system,
                        target_component: component,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    }),
                    Ask::Float => MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                        seq,
                        target_system: system,
                        target_component: component,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    }),
                };
                match self.ask(&request, &mut heard, |m| item_of(m, seq)).await {
                    Ok(item) => break item,
                    // Nothing ever answered the _INT request: try the old one before giving up.
                    Err(Silence::NoAnswer(_)) if ask == Ask::Int && items.is_empty() => {
                        tracing::info!("no answer to MISSION_REQUEST_INT; asking with MISSION_REQUEST");
                        ask = Ask::Float;
                    }
                    Err(why) => return Err(fail(format!("{why} for item {seq} of {count}"))),
                }
            };
            items.push(item);
        }
        let ack = MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: system,
            target_component: component,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: 0,
        });
        self.link.send(&ack).await.map_err(|e| fail(e.to_string()))?;
        tracing::debug!(count, "mission read from the autopilot");
        Ok(items)
    }

    /// Sends `request` until the autopilot answers with a message `answer` takes, resending it
    /// after each [`ITEM_TIMEOUT`] of silence, [`RETRIES`] times.
    async fn ask<T>(
        &self,
        request: &MavMessage,
        heard: &mut broadcast::Receiver<(mavlink::MavHeader, MavMessage)>,
        answer: impl Fn(&MavMessage) -> Option<T>,
    ) -> Result<T, Silence> {
        let (system, component) = self.autopilot;
        for _ in 0..=RETRIES {
            self.link.send(request).await.map_err(|e| Silence::Link(e.to_string()))?;
            let deadline = tokio::time::Instant::now() + ITEM_TIMEOUT;
            loop {
                let (header, message) = match tokio::time::timeout_at(deadline, heard.recv()).await {
                    Err(_) => break,
                    Ok(Ok(m)) => m,
                    Ok(Err(broadcast::error::RecvError::Lagged(_))) => continue,
                    Ok(Err(broadcast::error::RecvError::Closed)) => return Err(Silence::Link("link closed".into())),
                };
                if header.system_id != u32::from(system) || header.component_id != component {
                    continue;
                }
                if let MavMessage::MISSION_ACK(ack) = &message
                    && ack.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION
                    && ack.mavtype != MavMissionResult::MAV_MISSION_ACCEPTED
                {
                    return Err(Silence::Refused(ack.mavtype));
                }
                if let Some(value) = answer(&message) {
                    return Ok(value);
                }
            }
        }
        Err(Silence::NoAnswer(RETRIES + 1))
    }
}

/// Why a request got no answer.
#[derive(Debug)]
enum Silence {
    NoAnswer(u32),
    Refused(MavMissionResult),
    Link(String),
}

impl std::fmt::Display for Silence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Silence::NoAnswer(sends) => write!(f, "no answer after {sends} requests"),
            Silence::Refused(result) => write!(f, "refused ({result:?})"),
            Silence::Link(why) => write!(f, "{why}"),
        }
    }
}

/// Item `seq` of the mission, if `message` is it (in either form).
fn item_of(message: &MavMessage, seq: u16) -> Option<AutopilotItem> {
    let mission = MavMissionType::MAV_MISSION_TYPE_MISSION;
    let (frame, command, param1, lat, lon, alt) = match message {
        MavMessage::MISSION_ITEM_INT(i) if i.seq == seq && i.mission_type == mission => {
            (i.frame, i.command, i.param1, f64::from(i.x) * 1e-7, f64::from(i.y) * 1e-7, i.z)
        }
        MavMessage::MISSION_ITEM(i) if i.seq == seq && i.mission_type == mission => {
            (i.frame, i.command, i.param1, f64::from(i.x), f64::from(i.y), i.z)
        }
        _ => return None,
    };
    Some(AutopilotItem {
        seq,
        frame: frame as u32,
        command: command as u32,
        param1: f64::from(param1),
        lat,
        lon,
        alt: f64::from(alt),
    })
}
