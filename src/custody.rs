//! Who has the vehicle (docs/daemon.md#never-abandoning-the-vehicle): what the agent believes
//! about the drone it flies, kept on disk so that whatever crashes when, a later start knows the
//! vehicle may be in the air with nobody flying it.
//!
//! The belief is one of four states. On the ground is the absence of the file; the others are
//! written (atomically, fsynced) *before* every transition that commands the vehicle, and the file
//! is removed only once the vehicle is seen disarmed on the ground:
//!
//! ```text
//!   on the ground ──(before arming)──▶ flying ──(landed, disarmed)──▶ on the ground
//!                                        │  └──(a pilot or a failsafe took it)──▶ handed over
//!                                        └──(before the abort action)──▶ bringing down
//!   bringing down ──(disarmed on the ground)──▶ on the ground
//!   handed over ──(disarmed on the ground)──▶ on the ground
//! ```
//!
//! At every start the daemon reads it beside what the vehicle says ([`verdict`]): a vehicle armed
//! in the agent's own flight mode is abandoned whatever the file says (another state directory, a
//! deleted file), unless the file says somebody else took it over; a return to launch the agent
//! commanded is seen through to the disarm.

use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::files;
use crate::state::{StateError, unix_now, write_atomically};
use crate::vehicle::{AbortAction, ModeKind};

/// What the agent believes about the vehicle, when it is not simply on the ground.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "custody", rename_all = "kebab-case")]
pub enum Custody {
    /// The agent armed the vehicle for a mission and flies it.
    Flying { mission: u64, flight: usize },
    /// The agent gave a mission up, or found the vehicle abandoned, and brings it down with
    /// `action` (falling back to landing and holding if the autopilot refuses): until it is
    /// disarmed on the ground, whoever starts next sees it down.
    BringingDown { action: AbortAction, why: String },
    /// Somebody else took the vehicle (a pilot's mode change, a ground station's command, a
    /// failsafe): the agent leaves it alone until it is disarmed on the ground.
    HandedOver { why: String },
}

impl Custody {
    /// In words, for the log: "flying mission 3", "bringing it down with rtl (…)".
    pub fn words(&self) -> String {
        match self {
            Custody::Flying { mission, flight: 1 } => format!("flying mission {mission}"),
            Custody::Flying { mission, flight } => format!("flying flight {flight} of mission {mission}"),
            Custody::BringingDown { action, why } => format!("bringing it down with {action} ({why})"),
            Custody::HandedOver { why } => format!("handed over ({why})"),
        }
    }
}

/// What the custody file said.
#[derive(Debug, Clone, PartialEq)]
pub enum Found {
    /// No file: the agent left the vehicle on the ground, or never flew it.
    Nothing,
    Custody(Custody),
    /// A file that cannot be read: taken as the worst case, a vehicle that may be abandoned.
    Unreadable(String),
}

/// The file on disk: the custody and when and by whom it was written.
#[derive(Debug, Serialize, Deserialize)]
struct Record {
    #[serde(flatten)]
    custody: Custody,
    since_unix_s: u64,
    pid: u32,
}

/// `<state-dir>/vehicle.custody.json`: one per state directory, as the vehicle is one.
#[derive(Debug, Clone)]
pub struct CustodyFile {
    dir: PathBuf,
    path: PathBuf,
}

impl CustodyFile {
    pub const NAME: &'static str = "vehicle.custody.json";

    /// The custody file of the agent whose state directory is `state_dir` (which must exist).
    pub fn at(state_dir: &Path) -> Self {
        CustodyFile { dir: state_dir.to_path_buf(), path: state_dir.join(Self::NAME) }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn read(&self) -> Found {
        match files::read_own_text(&self.path, files::limit::NOTE) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Found::Nothing,
            Err(e) => Found::Unreadable(format!("{}: cannot read: {e}", self.path.display())),
            Ok(text) => match serde_json::from_str::<Record>(&text) {
                Ok(r) => Found::Custody(r.custody),
                Err(e) => Found::Unreadable(format!("{}: unreadable: {e}", self.path.display())),
            },
        }
    }

    /// Records `custody`, durably, before the vehicle is commanded accordingly.
    pub fn set(&self, custody: &Custody) -> Result<(), StateError> {
        let record = Record { custody: custody.clone(), since_unix_s: unix_now(), pid: std::process::id() };
        write_atomically(&self.dir, &self.path, "custody", |w| {
            serde_json::to_writer(&mut *w, &record).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        })
    }

    /// The vehicle is disarmed on the ground: nothing left to watch.
    pub fn clear(&self) -> Result<(), StateError> {
        match fs::remove_file(&self.path) {
            Ok(()) => {
                crate::state::crash_point("custody.remove");
                crate::state::sync_dir(&self.dir)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(StateError::Io { path: self.path.clone(), action: "cannot remove", source: e }),
        }
    }
}

/// What the vehicle says, as far as custody goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleFacts {
    pub armed: bool,
    pub mode: ModeKind,
}

/// What to do about the vehicle, from the custody file and the vehicle's own state.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Disarmed: nothing to bring down (any custody is over).
    OnGround,
    /// Armed with nobody flying it: command the abort action (with its fall-backs) and see it down.
    Abandoned,
    /// A return or a landing is under way: see it through to the disarm. `ours`: the agent
    /// commanded it, and may command the next fall-back if it stalls; otherwise it is the
    /// autopilot's failsafe, which the agent only watches.
    Returning { ours: bool },
    /// Somebody else flies it: leave it alone.
    LeaveAlone(String),
    /// Armed, and never the agent's: not touched, and no mission is started from it.
    NotOurs,
}

/// The decision table of docs/daemon.md#never-abandoning-the-vehicle.
pub fn verdict(found: &Found, facts: VehicleFacts) -> Verdict {
    use ModeKind::*;
    if !facts.armed {
        return Verdict::OnGround;
    }
    let custody = match found {
        Found::Custody(c) => Some(c),
        Found::Nothing => None,
        Found::Unreadable(_) => None,
    };
    let known = !matches!(found, Found::Nothing);
    match (custody, facts.mode) {
        (Some(Custody::HandedOver { why }), _) => Verdict::LeaveAlone(why.clone()),
        // Armed in the agent's own mode: nobody else would leave it there.
        (_, Own) => Verdict::Abandoned,
        (Some(Custody::BringingDown { .. }), Returning | Landing) => Verdict::Returning { ours: true },
        (Some(Custody::Flying { .. }), Returning | Landing) => Verdict::Returning { ours: false },
        (None, Returning | Landing) if known => Verdict::Returning { ours: false },
        // The agent's last resort (returning and landing refused): try again.
        (Some(Custody::BringingDown { action, .. }), Holding) if *action != AbortAction::Hold => Verdict::Abandoned,
        (Some(Custody::BringingDown { action: AbortAction::Hold, .. }), Holding) => Verdict::LeaveAlone(
            "holding, as mavlink.abort_action = \"hold\" says: a pilot is expected to take it".into(),
        ),
        (Some(c), _) => {
            Verdict::LeaveAlone(format!("it was {} and is now in a mode the agent did not choose", c.words()))
        }
        (None, _) if known => Verdict::LeaveAlone("in a mode the agent did not choose".into()),
        (None, _) => Verdict::NotOurs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ModeKind::*;

    fn armed(mode: ModeKind) -> VehicleFacts {
        VehicleFacts { armed: true, mode }
    }

    #[test]
    fn a_disarmed_vehicle_is_on_the_ground_whatever_the_file_says() {
        for found in [
            Found::Nothing,
            Found::Unreadable("x".into()),
            Found::Custody(Custody::Flying { mission: 1, flight: 1 }),
            Found::Custody(Custody::HandedOver { why: "p".into() }),
        ] {
            for mode in [Own, Returning, Landing, Holding, Other] {
                assert_eq!(verdict(&found, VehicleFacts { armed: false, mode }), Verdict::OnGround);
            }
        }
    }

    #[test]
    fn armed_in_the_agents_own_mode_is_abandoned_unless_somebody_took_it_over() {
        let flying = Found::Custody(Custody::Flying { mission: 3, flight: 1 });
        let down = Found::Custody(Custody::BringingDown { action: AbortAction::Rtl, why: "x".into() });
        for found in [Found::Nothing, Found::Unreadable("garbage".into()), flying, down] {
            assert_eq!(verdict(&found, armed(Own)), Verdict::Abandoned, "{found:?}");
        }
        let pilot = Found::Custody(Custody::HandedOver { why: "flight mode changed to LOITER".into() });
        assert!(matches!(verdict(&pilot, armed(Own)), Verdict::LeaveAlone(_)), "a pilot's PX4 Hold looks like ours");
    }

    #[test]
    fn a_return_is_seen_through_and_commanded_again_only_if_it_was_ours() {
        let down = Found::Custody(Custody::BringingDown { action: AbortAction::Rtl, why: "x".into() });
        let flying = Found::Custody(Custody::Flying { mission: 3, flight: 1 });
        assert_eq!(verdict(&down, armed(Returning)), Verdict::Returning { ours: true });
        assert_eq!(verdict(&down, armed(Landing)), Verdict::Returning { ours: true });
        assert_eq!(verdict(&flying, armed(Returning)), Verdict::Returning { ours: false }, "the failsafe's");
        assert_eq!(verdict(&Found::Unreadable("x".into()), armed(Landing)), Verdict::Returning { ours: false });
        assert_eq!(verdict(&Found::Nothing, armed(Returning)), Verdict::NotOurs, "somebody's RTL");
    }

    #[test]
    fn the_agents_own_last_resort_hold_is_tried_again_but_a_configured_hold_is_left() {
        let fallback = Found::Custody(Custody::BringingDown { action: AbortAction::Rtl, why: "x".into() });
        assert_eq!(verdict(&fallback, armed(Holding)), Verdict::Abandoned);
        let configured = Found::Custody(Custody::BringingDown { action: AbortAction::Hold, why: "x".into() });
        assert!(matches!(verdict(&configured, armed(Holding)), Verdict::LeaveAlone(_)));
        let flying = Found::Custody(Custody::Flying { mission: 3, flight: 1 });
        assert!(matches!(verdict(&flying, armed(Holding)), Verdict::LeaveAlone(_)), "a pilot's LOITER");
        assert!(matches!(verdict(&flying, armed(Other)), Verdict::LeaveAlone(_)));
        assert_eq!(verdict(&Found::Nothing, armed(Other)), Verdict::NotOurs);
    }

    #[test]
    fn the_file_is_written_read_and_cleared_and_garbage_is_unreadable() {
        let dir = tempfile::tempdir().unwrap();
        let file = CustodyFile::at(dir.path());
        assert_eq!(file.read(), Found::Nothing);
        let c = Custody::BringingDown { action: AbortAction::Land, why: "stopped by SIGTERM".into() };
        file.set(&c).unwrap();
        assert_eq!(file.read(), Found::Custody(c));
        let text = fs::read_to_string(file.path()).unwrap();
        assert!(text.contains(r#""custody":"bringing-down""#) && text.contains(r#""action":"land""#), "{text}");
        file.clear().unwrap();
        file.clear().unwrap();
        assert_eq!(file.read(), Found::Nothing);
        fs::write(file.path(), "{\"custody\": \"fly").unwrap();
        assert!(matches!(file.read(), Found::Unreadable(why) if why.contains("unreadable")));
    }
}
