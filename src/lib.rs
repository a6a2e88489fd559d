//! `staygo-agent`: flies data-driven drone missions and learns, mission after mission, whether to
//! wait at each point of interest for processing to finish (stay) or fly on and come back only if
//! processing finds something (go).
//!
//! The mission loop ([`mission`]) is generic over three seams: the [`vehicle`], the [`payload`] and
//! the [`decision`] method. The same core runs against a real autopilot and in the simulator.

pub mod agent;
pub mod bench;
pub mod clock;
pub mod config;
pub mod decision;
pub mod eval;
pub mod flight;
pub mod geo;
pub mod mission;
pub mod mock;
pub mod motion;
pub mod payload;
pub mod plan;
pub mod plan_import;
pub mod resources;
pub mod shutdown;
pub mod state;
pub mod time_model;
pub mod trace;
pub mod vehicle;

/// Makes a message one line: control characters (a newline inside a bad key of a file, say) are
/// written as escapes, so every error stays the one line SPEC §9 asks for.
pub fn one_line(s: &str) -> String {
    s.chars().map(|c| if c.is_control() { c.escape_default().to_string() } else { c.to_string() }).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn one_line_escapes_control_characters_only() {
        assert_eq!(super::one_line("key \"a\nb\"\t: é"), "key \"a\\nb\"\\t: é");
    }
}
