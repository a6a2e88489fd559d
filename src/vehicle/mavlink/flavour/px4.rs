//! PX4: armed in the mode it stands in, AUTO.TAKEOFF to AUTO.LOITER by itself, repositions by
//! `MAV_CMD_DO_REPOSITION`, AMSL altitudes, commands for landing and returning.

use mavlink::dialects::ardupilotmega::{COMMAND_INT_DATA, MavCmd, MavFrame, MavModeFlag};

use super::{BeforeArming, Echo, Goto, GotoTarget, Order, Steps};
use crate::vehicle::{AbortAction, ModeKind};

pub const MAIN_POSCTL: u32 = 3;
pub const MAIN_AUTO: u32 = 4;
pub const SUB_TAKEOFF: u32 = 2;
pub const SUB_LOITER: u32 = 3;
pub const SUB_MISSION: u32 = 4;
pub const SUB_RTL: u32 = 5;
pub const SUB_LAND: u32 = 6;

/// PX4's custom mode: main mode in bits 16–23, sub-mode in bits 24–31.
pub const fn mode(main: u32, sub: u32) -> u32 {
    (main << 16) | (sub << 24)
}

pub const POSCTL: u32 = mode(MAIN_POSCTL, 0);
pub const TAKEOFF: u32 = mode(MAIN_AUTO, SUB_TAKEOFF);
pub const LOITER: u32 = mode(MAIN_AUTO, SUB_LOITER);
pub const MISSION: u32 = mode(MAIN_AUTO, SUB_MISSION);
pub const RTL: u32 = mode(MAIN_AUTO, SUB_RTL);
pub const LAND: u32 = mode(MAIN_AUTO, SUB_LAND);

/// Main and sub-mode of a custom mode.
pub const fn split(custom: u32) -> (u32, u32) {
    ((custom >> 16) & 0xff, (custom >> 24) & 0xff)
}

/// PX4's steps.
pub struct Px4;

/// "Use the current value".
const UNUSED: f32 = f32::NAN;

impl Steps for Px4 {
    fn unused(&self) -> f32 {
        UNUSED
    }

    fn modes(&self) -> &'static [(u32, &'static str)] {
        &[
            (POSCTL, "POSCTL"),
            (TAKEOFF, "AUTO.TAKEOFF"),
            (LOITER, "AUTO.LOITER"),
            (MISSION, "AUTO.MISSION"),
            (RTL, "AUTO.RTL"),
            (LAND, "AUTO.LAND"),
        ]
    }

    fn unknown_mode_name(&self, custom: u32) -> String {
        let (main, sub) = split(custom);
        format!("mode {main}.{sub}")
    }

    fn set_mode_params(&self, custom: u32) -> [f32; 7] {
        let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        let (main, sub) = split(custom);
        [base, main as f32, sub as f32, UNUSED, UNUSED, UNUSED, UNUSED]
    }

    /// No mode switch: PX4 arms in the mode it stands in and takes off from there.
    fn before_arming(&self, current: u32) -> BeforeArming {
        BeforeArming { enter: None, expected: vec![current, TAKEOFF, LOITER] }
    }

    /// AMSL: PX4's take-off altitude is absolute.
    fn takeoff_altitude(&self, home_amsl: f64, altitude: f64) -> f32 {
        (home_amsl + altitude) as f32
    }

    fn takeoff_is_amsl(&self) -> bool {
        true
    }

    /// PX4 stays in AUTO.TAKEOFF until the climb has fully settled, then holds in AUTO.LOITER.
    fn after_climb(&self) -> Option<Vec<u32>> {
        Some(vec![TAKEOFF, LOITER])
    }

    fn speed_again_after_first_target(&self) -> bool {
        false
    }

    fn takeoff_modes(&self) -> Option<(u32, u32)> {
        Some((TAKEOFF, LOITER))
    }

    fn goto(&self, to: GotoTarget<'_>) -> Goto {
        let wp = to.waypoint;
        Goto::Acked(COMMAND_INT_DATA {
            param1: to.speed as f32,
            // MAV_DO_REPOSITION_FLAGS_CHANGE_MODE: switch to hold-at-position if needed.
            param2: 1.0,
            param3: UNUSED,
            param4: UNUSED,
            x: (wp.lat * 1e7).round() as i32,
            y: (wp.lon * 1e7).round() as i32,
            z: (to.home_amsl + wp.alt) as f32,
            command: MavCmd::MAV_CMD_DO_REPOSITION,
            target_system: to.autopilot.0,
            target_component: to.autopilot.1,
            // PX4 (main, 2026) refuses any other frame for a COMMAND_INT with
            // UNSUPPORTED_MAV_FRAME, MAV_FRAME_GLOBAL (which the dialect now prefers) included.
            #[allow(deprecated)]
            frame: MavFrame::MAV_FRAME_GLOBAL_INT,
            current: 0,
            autocontinue: 0,
        })
    }

    /// PX4 keeps a reposition's numbers as they came: its target's latitude and longitude are the
    /// command's to a unit of 1e-7° (its conversions truncate), the altitude the same float. A
    /// ground station's Hold is a reposition to the vehicle's stop point at its current altitude,
    /// which a hovering vehicle never holds exactly (docs/daemon.md#per-autopilot).
    fn target_is_ours(&self, sent: &Goto, echo: &Echo) -> bool {
        match sent {
            Goto::Acked(c) => {
                (echo.lat_int - c.x).abs() <= 2 && (echo.lon_int - c.y).abs() <= 2 && (echo.alt - c.z).abs() <= 0.005
            }
            Goto::Echoed(_) => true,
        }
    }

    fn land(&self) -> Order {
        Order::Command { step: "land", command: MavCmd::MAV_CMD_NAV_LAND, params: [UNUSED; 7], enters: Some(LAND) }
    }

    fn abort(&self, action: AbortAction) -> Order {
        let command = |step, command, mode| Order::Command { step, command, params: [UNUSED; 7], enters: Some(mode) };
        match action {
            AbortAction::Hold => Order::SetMode { step: "hold", mode: LOITER },
            AbortAction::Rtl => command("return to launch", MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, RTL),
            AbortAction::Land => command("land", MavCmd::MAV_CMD_NAV_LAND, LAND),
        }
    }

    fn hold_mode(&self) -> u32 {
        LOITER
    }

    /// PX4's Hold is AUTO.LOITER, the mode of the agent's own repositions: a hold the agent commands
    /// is its own mode too.
    fn mode_kind(&self, custom: u32) -> ModeKind {
        match custom {
            LOITER | TAKEOFF => ModeKind::Own,
            RTL => ModeKind::Returning,
            LAND => ModeKind::Landing,
            _ => ModeKind::Other,
        }
    }

    /// `RTL_RETURN_ALT`, m above home (PX4's default 60 m).
    fn rtl_altitude_param(&self) -> (&'static str, f64, f64) {
        ("RTL_RETURN_ALT", 1.0, 60.0)
    }

    fn silent_refusal(&self) -> Option<&'static str> {
        Some("PX4 gives its reasons as events: see the ground station")
    }

    fn mission_home_first(&self) -> bool {
        false
    }
}
