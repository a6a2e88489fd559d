//! `staygo-agent`: flies data-driven drone missions and learns, mission after mission, whether to
//! wait at each point of interest for processing to finish (stay) or fly on and come back only if
//! processing finds something (go).
//!
//! The mission loop ([`mission`]) is generic over three seams: the [`vehicle`], the [`payload`] and
//! the [`decision`] method. The same core runs against a real autopilot and in the simulator.

pub mod agent;
pub mod battery;
pub mod bench;
pub mod calibration;
pub mod check;
pub mod clock;
pub mod config;
pub mod custody;
pub mod daemon;
pub mod decision;
pub mod eval;
pub mod files;
pub mod flight;
pub mod geo;
pub mod logs;
pub mod mission;
pub mod mock;
pub mod motion;
pub mod notify;
pub mod payload;
pub mod plan;
pub mod plan_import;
pub mod preflight;
pub mod recovery;
pub mod report;
pub mod resources;
pub mod seed;
pub mod shutdown;
pub mod simulator;
pub mod state;
pub mod time_model;
pub mod trace;
pub mod vehicle;

/// Makes a message one line: control characters (a newline inside a bad key of a file, say) are
/// written as escapes, so every error stays the one line docs/cli.md#errors asks for.
pub fn one_line(s: &str) -> String {
    s.chars().map(|c| if c.is_control() { c.escape_default().to_string() } else { c.to_string() }).collect()
}

/// A deserialiser's path to where a file went wrong, for an error message: `points[0].lat`; empty
/// at the top level, and without the unknown (`?`) segments of a file cut short.
pub fn field_path(path: &serde_path_to_error::Path) -> String {
    let mut shown = one_line(&path.to_string());
    while let Some(rest) = shown.strip_suffix(".?").or_else(|| shown.strip_suffix('?')) {
        shown = rest.to_string();
    }
    if shown == "." { String::new() } else { shown }
}

/// `"{field}: "`, or nothing for the top level.
pub fn field_prefix(field: &str) -> String {
    if field.is_empty() { String::new() } else { format!("{field}: ") }
}

#[cfg(test)]
mod tests {
    #[test]
    fn field_paths_drop_the_top_level_and_unknown_segments() {
        use std::collections::BTreeMap;
        let path_of = |json: &str| {
            let mut de = serde_json::Deserializer::from_str(json);
            let e = serde_path_to_error::deserialize::<_, BTreeMap<String, BTreeMap<String, Vec<u8>>>>(&mut de)
                .unwrap_err();
            (e.path().to_string(), super::field_path(e.path()))
        };
        assert_eq!(path_of(r#"{"a": {"b": [1, "x"]}}"#).1, "a.b[1]");
        assert_eq!(path_of(r#"{"a": {"b": [1], "c"#), ("a.?".to_string(), "a".to_string()));
        assert_eq!(path_of("[1]"), (".".to_string(), String::new()));
    }

    #[test]
    fn one_line_escapes_control_characters_only() {
        assert_eq!(super::one_line("key \"a\nb\"\t: é"), "key \"a\\nb\"\\t: é");
    }
}
