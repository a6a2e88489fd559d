//! `MAV_CMD_MISSION_START` from the ground station: answered at once, whoever sends it, and
//! accepted only from the configured ground station while the agent waits for a start.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use mavlink::dialects::ardupilotmega::{COMMAND_ACK_DATA, MavCmd, MavMessage, MavResult};
use tokio::sync::watch;

use super::link::Link;
use super::{COMPANION_COMPONENT, Telemetry};

/// Mission starts from the ground station, answered at any time so the ground station always
/// hears back: accepted only while the agent waits for one.
pub(super) struct StartGate {
    pub(super) waiting: AtomicBool,
    pub(super) accepted_tx: tokio::sync::mpsc::Sender<()>,
    pub(super) accepted: tokio::sync::Mutex<tokio::sync::mpsc::Receiver<()>>,
}

/// Marks the agent as waiting for a start while it lives.
pub(super) struct StartGuard<'a>(&'a StartGate);

impl<'a> StartGuard<'a> {
    pub(super) fn open(gate: &'a StartGate) -> Self {
        gate.waiting.store(true, Ordering::SeqCst);
        StartGuard(gate)
    }
}

impl Drop for StartGuard<'_> {
    fn drop(&mut self) {
        self.0.waiting.store(false, Ordering::SeqCst);
    }
}

/// Answers every `MAV_CMD_MISSION_START` addressed to the companion: DENIED from anyone but
/// `gcs`, TEMPORARILY_REJECTED while the vehicle is armed (after a link loss or a takeover it is
/// the pilot's) or while the agent is busy (connecting, flying), ACCEPTED while it waits.
pub(super) async fn answer_mission_starts(
    link: Arc<Link>,
    telemetry: watch::Receiver<Telemetry>,
    gate: Arc<StartGate>,
    gcs: u8,
) {
    let mut messages = link.subscribe();
    loop {
        let (header, msg) = match messages.recv().await {
            Ok(m) => m,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
            Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
        };
        let MavMessage::COMMAND_LONG(cmd) = msg else { continue };
        let us = link.system_id();
        let for_us = (cmd.target_system == us || cmd.target_system == 0)
            && (cmd.target_component == COMPANION_COMPONENT || cmd.target_component == 0);
        if cmd.command != MavCmd::MAV_CMD_MISSION_START || !for_us {
            continue;
        }
        let from_gcs = header.system_id == u32::from(gcs);
        let armed = telemetry.borrow().armed;
        let result = if !from_gcs {
            tracing::warn!(from = header.system_id, gcs, "mission start from an unknown system refused");
            MavResult::MAV_RESULT_DENIED
        } else if armed {
            tracing::warn!("mission start refused: the vehicle is armed; land and disarm first");
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        } else if gate.waiting.swap(false, Ordering::SeqCst) {
            tracing::info!(gcs, "mission start received");
            let _ = gate.accepted_tx.try_send(());
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            tracing::info!("mission start refused: not ready for one (connecting, or a mission is being flown)");
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        };
        // Addressed to the sender, as the autopilots address theirs (MAVLink 2 extension fields).
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: cmd.command,
            result,
            target_system: header.system_id as u8,
            target_component: header.component_id,
            ..Default::default()
        });
        if let Err(e) = link.send(&ack).await {
            tracing::warn!(error = %e, "mission start not acknowledged");
        }
    }
}
