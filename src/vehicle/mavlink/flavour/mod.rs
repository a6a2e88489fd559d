//! What differs between PX4 and ArduPilot Copter, kept in one place (docs/daemon.md#per-autopilot).
//!
//! [`Steps`] has one method per step of a mission where the two autopilots want different things:
//! the flight-mode numbers and names, how unused command parameters are filled, what to do before
//! arming, the take-off altitude, how to go somewhere and how that is confirmed, how to land and how
//! to abort. [`px4`] and [`ardupilot`] implement it; [`Flavour::steps`] is the only place that
//! chooses between them. The vehicle ([`super::MavlinkVehicle`]) carries the steps out and is the
//! same for both.

pub mod ardupilot;
pub mod px4;

use mavlink::dialects::ardupilotmega::{COMMAND_INT_DATA, MavAutopilot, MavCmd, SET_POSITION_TARGET_GLOBAL_INT_DATA};
use serde::{Deserialize, Serialize};

pub use ardupilot as copter;

use super::telemetry::Echo;
use crate::plan::Waypoint;
use crate::vehicle::{AbortAction, ModeKind};

/// The autopilot family, told apart by the heartbeat's `autopilot` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    Px4,
    #[value(name = "ardupilot")]
    #[serde(rename = "ardupilot")]
    ArduPilot,
}

/// Something the vehicle is told to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Order {
    /// Switch to a flight mode (`MAV_CMD_DO_SET_MODE`).
    SetMode { step: &'static str, mode: u32 },
    /// A `COMMAND_LONG`; `enters` is the mode the autopilot switches to by itself on it, which is
    /// then no takeover.
    Command { step: &'static str, command: MavCmd, params: [f32; 7], enters: Option<u32> },
}

/// How to send the vehicle to a waypoint, and how the autopilot confirms it.
#[derive(Debug, Clone, PartialEq)]
pub enum Goto {
    /// A position target, which has no ACK: confirmed by the autopilot's echo of it in
    /// `POSITION_TARGET_GLOBAL_INT` (ArduPilot's GUIDED).
    Echoed(SET_POSITION_TARGET_GLOBAL_INT_DATA),
    /// A command the autopilot acknowledges (PX4's `MAV_CMD_DO_REPOSITION`).
    Acked(COMMAND_INT_DATA),
}

/// Where a [`Goto`] goes: the waypoint, the home's altitude AMSL, the cruise speed, and the
/// autopilot's system and component.
#[derive(Debug, Clone, Copy)]
pub struct GotoTarget<'a> {
    pub waypoint: &'a Waypoint,
    pub home_amsl: f64,
    pub speed: f64,
    pub autopilot: (u8, u8),
}

/// Before arming: the mode to switch to and wait for, if any, and the modes the vehicle may then
/// be in without anyone else having taken over.
#[derive(Debug, Clone, PartialEq)]
pub struct BeforeArming {
    pub enter: Option<u32>,
    pub expected: Vec<u32>,
}

/// One autopilot family's way through a mission.
pub trait Steps: Sync {
    /// What unused command parameters are filled with.
    fn unused(&self) -> f32;

    /// The modes the agent knows by name, with the name users see in their ground station.
    fn modes(&self) -> &'static [(u32, &'static str)];

    /// The name of a mode not in [`Steps::modes`].
    fn unknown_mode_name(&self, custom: u32) -> String {
        format!("mode {custom}")
    }

    /// `MAV_CMD_DO_SET_MODE`'s parameters for `custom`.
    fn set_mode_params(&self, custom: u32) -> [f32; 7];

    /// What to do before arming, the vehicle being in `current`.
    fn before_arming(&self, current: u32) -> BeforeArming;

    /// `MAV_CMD_NAV_TAKEOFF`'s altitude (param 7) for `altitude` m above a home `home_amsl` m AMSL.
    fn takeoff_altitude(&self, home_amsl: f64, altitude: f64) -> f32;

    /// Whether that altitude is AMSL (else above home).
    fn takeoff_is_amsl(&self) -> bool;

    /// The modes expected once the climb is done, if they change then.
    fn after_climb(&self) -> Option<Vec<u32>>;

    /// Whether the cruise speed must be sent again once the first target is confirmed.
    fn speed_again_after_first_target(&self) -> bool;

    /// The climbing mode and the one the autopilot holds in at the top of the climb, if it
    /// switches by itself: that mode well below the top is somebody's Hold.
    fn takeoff_modes(&self) -> Option<(u32, u32)>;

    /// How to go to a waypoint.
    fn goto(&self, to: GotoTarget<'_>) -> Goto;

    /// Whether the autopilot's target `echo` is the one `sent` asked for: if not, somebody else
    /// sent the vehicle somewhere (docs/daemon.md#safety-and-failure-behaviour).
    fn target_is_ours(&self, sent: &Goto, echo: &Echo) -> bool;

    /// How to land at the end of a mission.
    fn land(&self) -> Order;

    /// How to carry out an abort action.
    fn abort(&self, action: AbortAction) -> Order;

    /// The mode to hold position in.
    fn hold_mode(&self) -> u32;

    /// What `custom` means for custody (docs/daemon.md#never-abandoning-the-vehicle): the agent's
    /// own mode (a vehicle armed in it with nobody flying it is abandoned), returning, landing,
    /// holding, or somebody else's.
    fn mode_kind(&self, custom: u32) -> ModeKind;

    /// The autopilot's parameter holding the altitude its return to launch climbs to (if lower),
    /// the factor to metres, and its default, m.
    fn rtl_altitude_param(&self) -> (&'static str, f64, f64);

    /// What to say when a command is refused with no STATUSTEXT to explain it.
    fn silent_refusal(&self) -> Option<&'static str>;

    /// Whether the mission's item 0 is the vehicle's home (ArduPilot) rather than its first item.
    fn mission_home_first(&self) -> bool;
}

impl Flavour {
    /// This family's steps: the one place that chooses between PX4 and ArduPilot.
    pub fn steps(self) -> &'static dyn Steps {
        match self {
            Flavour::Px4 => &px4::Px4,
            Flavour::ArduPilot => &ardupilot::ArduCopter,
        }
    }

    pub fn from_autopilot(autopilot: MavAutopilot) -> Option<Flavour> {
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Flavour::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Flavour::ArduPilot),
            _ => None,
        }
    }

    pub fn autopilot(self) -> MavAutopilot {
        match self {
            Flavour::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            Flavour::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        }
    }

    /// The family's name as its users write it.
    pub fn name(self) -> &'static str {
        match self {
            Flavour::Px4 => "PX4",
            Flavour::ArduPilot => "ArduPilot",
        }
    }

    /// The family in a file name: `px4`, `ardupilot`.
    pub fn key(self) -> &'static str {
        match self {
            Flavour::Px4 => "px4",
            Flavour::ArduPilot => "ardupilot",
        }
    }

    /// Unused command parameters: NaN for PX4 ("use the current value"), 0 for ArduPilot.
    pub fn unused(self) -> f32 {
        self.steps().unused()
    }

    /// The mode to hold position in.
    pub fn hold_mode(self) -> u32 {
        self.steps().hold_mode()
    }

    /// The mode name users see in their ground station.
    pub fn mode_name(self, custom: u32) -> String {
        let steps = self.steps();
        match steps.modes().iter().find(|(m, _)| *m == custom) {
            Some((_, name)) => (*name).to_string(),
            None => steps.unknown_mode_name(custom),
        }
    }

    /// Parses a mode name as [`Flavour::mode_name`] prints it (case-insensitive).
    pub fn parse_mode(self, name: &str) -> Option<u32> {
        self.steps().modes().iter().find(|(_, n)| n.eq_ignore_ascii_case(name)).map(|(m, _)| *m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_have_names_both_ways() {
        assert_eq!(px4::LOITER, 0x0304_0000);
        assert_eq!(px4::split(px4::LAND), (4, 6));
        assert_eq!(Flavour::Px4.mode_name(px4::TAKEOFF), "AUTO.TAKEOFF");
        assert_eq!(Flavour::Px4.mode_name(px4::mode(4, 9)), "mode 4.9");
        assert_eq!(Flavour::Px4.parse_mode("auto.loiter"), Some(px4::LOITER));
        assert_eq!(Flavour::ArduPilot.parse_mode("GUIDED"), Some(4));
        assert_eq!(Flavour::ArduPilot.mode_name(99), "mode 99");
        assert_eq!(Flavour::ArduPilot.parse_mode("FLIP"), None);
        for flavour in [Flavour::Px4, Flavour::ArduPilot] {
            for &(mode, name) in flavour.steps().modes() {
                assert_eq!(flavour.parse_mode(name), Some(mode), "{flavour:?} {name}");
            }
        }
        assert!(Flavour::Px4.unused().is_nan());
        assert_eq!(Flavour::ArduPilot.unused(), 0.0);
    }
}
