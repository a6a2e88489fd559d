//! ArduPilot Copter: the GUIDED mode for the whole mission, position targets confirmed by their
//! echo, flight modes for landing and aborting.

use mavlink::dialects::ardupilotmega::{
    MavFrame, MavModeFlag, PositionTargetTypemask, SET_POSITION_TARGET_GLOBAL_INT_DATA,
};

use super::{BeforeArming, Echo, Goto, GotoTarget, Order, Steps};
use crate::vehicle::{AbortAction, ModeKind};

pub const STABILIZE: u32 = 0;
pub const AUTO: u32 = 3;
pub const GUIDED: u32 = 4;
pub const LOITER: u32 = 5;
pub const RTL: u32 = 6;
pub const LAND: u32 = 9;
pub const BRAKE: u32 = 17;
pub const SMART_RTL: u32 = 21;

/// `SET_POSITION_TARGET_GLOBAL_INT` type mask: position only (ignore velocity, acceleration, yaw).
const POSITION_ONLY: u16 = 0x0DF8;

/// ArduPilot Copter's steps.
pub struct ArduCopter;

/// How far from the agent's target ArduCopter's own must be to count as sent elsewhere, m.
const ELSEWHERE_M: f64 = 5.0;

impl Steps for ArduCopter {
    fn unused(&self) -> f32 {
        0.0
    }

    fn modes(&self) -> &'static [(u32, &'static str)] {
        &[
            (STABILIZE, "STABILIZE"),
            (AUTO, "AUTO"),
            (GUIDED, "GUIDED"),
            (LOITER, "LOITER"),
            (RTL, "RTL"),
            (LAND, "LAND"),
            (BRAKE, "BRAKE"),
            (SMART_RTL, "SMART_RTL"),
        ]
    }

    fn set_mode_params(&self, custom: u32) -> [f32; 7] {
        let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        [base, custom as f32, 0.0, 0.0, 0.0, 0.0, 0.0]
    }

    /// GUIDED first: ArduCopter takes off and flies to targets only in it.
    fn before_arming(&self, _current: u32) -> BeforeArming {
        BeforeArming { enter: Some(GUIDED), expected: vec![GUIDED] }
    }

    /// Above home: ArduCopter's take-off altitude is relative.
    fn takeoff_altitude(&self, _home_amsl: f64, altitude: f64) -> f32 {
        altitude as f32
    }

    fn takeoff_is_amsl(&self) -> bool {
        false
    }

    fn after_climb(&self) -> Option<Vec<u32>> {
        None
    }

    /// The first position target leaves GUIDED's take-off sub-mode for the waypoint one, which
    /// starts again from WPNAV_SPEED (seen on SITL: 10 m/s legs for a 4 m/s cruise speed).
    fn speed_again_after_first_target(&self) -> bool {
        true
    }

    fn takeoff_modes(&self) -> Option<(u32, u32)> {
        None
    }

    fn goto(&self, to: GotoTarget<'_>) -> Goto {
        let wp = to.waypoint;
        Goto::Echoed(SET_POSITION_TARGET_GLOBAL_INT_DATA {
            time_boot_ms: 0,
            lat_int: (wp.lat * 1e7).round() as i32,
            lon_int: (wp.lon * 1e7).round() as i32,
            alt: wp.alt as f32,
            type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_ONLY),
            target_system: to.autopilot.0,
            target_component: to.autopilot.1,
            coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            ..Default::default()
        })
    }

    /// ArduCopter's Hold from a ground station is a mode switch (LOITER or BRAKE), seen as one; a
    /// target moved by more than a few metres is somebody's "go here".
    fn target_is_ours(&self, sent: &Goto, echo: &Echo) -> bool {
        match sent {
            Goto::Echoed(p) => {
                let frame = crate::geo::LocalFrame::new(f64::from(p.lat_int) * 1e-7, f64::from(p.lon_int) * 1e-7);
                frame.to_enu(echo.lat(), echo.lon(), 0.0).norm() <= ELSEWHERE_M
            }
            Goto::Acked(_) => true,
        }
    }

    fn land(&self) -> Order {
        Order::SetMode { step: "set LAND", mode: LAND }
    }

    fn abort(&self, action: AbortAction) -> Order {
        match action {
            AbortAction::Hold => Order::SetMode { step: "hold", mode: LOITER },
            AbortAction::Rtl => Order::SetMode { step: "return to launch", mode: RTL },
            AbortAction::Land => Order::SetMode { step: "land", mode: LAND },
        }
    }

    fn hold_mode(&self) -> u32 {
        LOITER
    }

    fn mode_kind(&self, custom: u32) -> ModeKind {
        match custom {
            GUIDED => ModeKind::Own,
            RTL | SMART_RTL => ModeKind::Returning,
            LAND => ModeKind::Landing,
            LOITER | BRAKE => ModeKind::Holding,
            _ => ModeKind::Other,
        }
    }

    /// `RTL_ALT`, cm above home (ArduCopter's default 1500).
    fn rtl_altitude_param(&self) -> (&'static str, f64, f64) {
        ("RTL_ALT", 0.01, 15.0)
    }

    fn silent_refusal(&self) -> Option<&'static str> {
        None
    }

    fn mission_home_first(&self) -> bool {
        // Item 0 of ArduPilot's mission is home, which a ground station shows but nobody flies.
        true
    }
}
