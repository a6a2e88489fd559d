//! What differs between PX4 and ArduPilot Copter, kept in one place (SPEC §8): flight-mode numbers,
//! how unused command parameters are filled, and how each autopilot is told to go somewhere.

use mavlink::dialects::ardupilotmega::MavAutopilot;
use serde::{Deserialize, Serialize};

/// The autopilot family, told apart by the heartbeat's `autopilot` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    Px4,
    #[value(name = "ardupilot")]
    #[serde(rename = "ardupilot")]
    ArduPilot,
}

/// ArduCopter custom modes.
pub mod copter {
    pub const STABILIZE: u32 = 0;
    pub const AUTO: u32 = 3;
    pub const GUIDED: u32 = 4;
    pub const LOITER: u32 = 5;
    pub const RTL: u32 = 6;
    pub const LAND: u32 = 9;
    pub const BRAKE: u32 = 17;
}

/// PX4 custom modes: main mode in bits 16–23, sub-mode in bits 24–31.
pub mod px4 {
    pub const MAIN_POSCTL: u32 = 3;
    pub const MAIN_AUTO: u32 = 4;
    pub const SUB_TAKEOFF: u32 = 2;
    pub const SUB_LOITER: u32 = 3;
    pub const SUB_MISSION: u32 = 4;
    pub const SUB_RTL: u32 = 5;
    pub const SUB_LAND: u32 = 6;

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
}

impl Flavour {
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

    /// Unused command parameters: NaN for PX4 ("use the current value"), 0 for ArduPilot.
    pub fn unused(self) -> f32 {
        match self {
            Flavour::Px4 => f32::NAN,
            Flavour::ArduPilot => 0.0,
        }
    }

    /// The mode to hold position in.
    pub fn hold_mode(self) -> u32 {
        match self {
            Flavour::Px4 => px4::LOITER,
            Flavour::ArduPilot => copter::LOITER,
        }
    }

    /// The mode name users see in their ground station.
    pub fn mode_name(self, custom: u32) -> String {
        match self {
            Flavour::ArduPilot => match custom {
                copter::STABILIZE => "STABILIZE".into(),
                copter::AUTO => "AUTO".into(),
                copter::GUIDED => "GUIDED".into(),
                copter::LOITER => "LOITER".into(),
                copter::RTL => "RTL".into(),
                copter::LAND => "LAND".into(),
                copter::BRAKE => "BRAKE".into(),
                other => format!("mode {other}"),
            },
            Flavour::Px4 => match custom {
                px4::POSCTL => "POSCTL".into(),
                px4::TAKEOFF => "AUTO.TAKEOFF".into(),
                px4::LOITER => "AUTO.LOITER".into(),
                px4::MISSION => "AUTO.MISSION".into(),
                px4::RTL => "AUTO.RTL".into(),
                px4::LAND => "AUTO.LAND".into(),
                other => {
                    let (main, sub) = px4::split(other);
                    format!("mode {main}.{sub}")
                }
            },
        }
    }

    /// Parses a mode name as [`Flavour::mode_name`] prints it (case-insensitive).
    pub fn parse_mode(self, name: &str) -> Option<u32> {
        let all: &[u32] = match self {
            Flavour::ArduPilot => &[
                copter::STABILIZE,
                copter::AUTO,
                copter::GUIDED,
                copter::LOITER,
                copter::RTL,
                copter::LAND,
                copter::BRAKE,
            ],
            Flavour::Px4 => &[px4::POSCTL, px4::TAKEOFF, px4::LOITER, px4::MISSION, px4::RTL, px4::LAND],
        };
        all.iter().copied().find(|&m| self.mode_name(m).eq_ignore_ascii_case(name))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_modes_pack_main_and_sub_mode() {
        assert_eq!(px4::LOITER, 0x0304_0000);
        assert_eq!(px4::split(px4::LAND), (4, 6));
        assert_eq!(Flavour::Px4.mode_name(px4::TAKEOFF), "AUTO.TAKEOFF");
        assert_eq!(Flavour::Px4.parse_mode("auto.loiter"), Some(px4::LOITER));
        assert_eq!(Flavour::ArduPilot.parse_mode("GUIDED"), Some(4));
        assert_eq!(Flavour::ArduPilot.parse_mode("FLIP"), None);
        assert!(Flavour::Px4.unused().is_nan());
        assert_eq!(Flavour::ArduPilot.unused(), 0.0);
    }
}
