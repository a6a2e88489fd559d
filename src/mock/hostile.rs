//! Hostile traffic, the `junk` and `second_autopilot` faults: what a shared radio link can carry
//! besides our vehicle.

use mavlink::dialects::ardupilotmega::{
    COMMAND_ACK_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag,
    MavResult, MavSeverity, MavState, MavType, STATUSTEXT_DATA,
};
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader};

use crate::vehicle::mavlink::link::Link;

/// The other system of the hostile traffic.
pub const OTHER_SYSTEM: u8 = 42;

/// Another multicopter's autopilot: a heartbeat like the vehicle's (`ours`), disarmed, from
/// [`OTHER_SYSTEM`].
pub async fn second_autopilot(link: &Link, ours: &HEARTBEAT_DATA) {
    let mut other = ours.clone();
    other.base_mode.remove(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
    other.system_status = MavState::MAV_STATE_STANDBY;
    let _ = link.send_as(OTHER_SYSTEM, 1, &MavMessage::HEARTBEAT(other)).await;
}

/// Heartbeats that are no multicopter's autopilot, plausible messages from another system and from
/// another component of the vehicle (`us`, flying `ours`), a frame with a broken checksum and one
/// with a message id no dialect has.
pub async fn junk(link: &Link, us: u8, ours: &HEARTBEAT_DATA) {
    let autopilot = ours.autopilot;
    let heartbeat = |mavtype, autopilot| {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype,
            autopilot,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_CRITICAL,
            mavlink_version: 3,
        })
    };
    let far = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        lat: 100_000_000,
        lon: 100_000_000,
        relative_alt: 500_000,
        ..Default::default()
    });
    let mut plausible = vec![
        // A ground station, a fixed-wing autopilot of another system, a camera of ours.
        (OTHER_SYSTEM, 1, heartbeat(MavType::MAV_TYPE_GCS, MavAutopilot::MAV_AUTOPILOT_INVALID)),
        (OTHER_SYSTEM + 1, 1, heartbeat(MavType::MAV_TYPE_FIXED_WING, autopilot)),
        (us, 100, heartbeat(MavType::MAV_TYPE_CAMERA, autopilot)),
        // Another component of our own vehicle, looking like its autopilot.
        (us, 2, heartbeat(MavType::MAV_TYPE_QUADROTOR, autopilot)),
        (OTHER_SYSTEM, 1, far.clone()),
        (us, 2, far),
        (
            OTHER_SYSTEM,
            1,
            MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity: MavSeverity::MAV_SEVERITY_EMERGENCY,
                text: "junk from another system".into(),
                ..Default::default()
            }),
        ),
    ];
    for command in [MavCmd::MAV_CMD_NAV_TAKEOFF, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavCmd::MAV_CMD_DO_CHANGE_SPEED]
    {
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result: MavResult::MAV_RESULT_DENIED,
            ..Default::default()
        });
        plausible.push((OTHER_SYSTEM, 1, ack));
    }
    for (sys, comp, msg) in &plausible {
        let _ = link.send_as(*sys, *comp, msg).await;
    }
    let header = MavHeader { system_id: u32::from(us), component_id: 1, sequence: 0 };
    let ours = MavMessage::HEARTBEAT(ours.clone());
    let mut broken = MAVLinkV2MessageRaw::new();
    broken.serialize_message(header, &ours);
    let len = broken.raw_bytes().len();
    broken.as_mut_slice()[len - 1] ^= 0x5a;
    let mut unknown = MAVLinkV2MessageRaw::new();
    unknown.serialize_message(header, &ours);
    // Message id 0x00_ff_fe.
    unknown.as_mut_slice()[7] = 0xfe;
    unknown.as_mut_slice()[8] = 0xff;
    for raw in [broken, unknown] {
        let _ = link.send_raw(&MAVLinkMessageRaw::V2(raw)).await;
    }
}
