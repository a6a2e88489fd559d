//! Reading the mock autopilot's flown track (JSON lines), for the daemon tests in-process and over
//! UDP alike.
#![allow(dead_code)]

use serde_json::Value;

/// Metres between two lat/lon pairs (small distances).
pub fn metres(a: (f64, f64), b: (f64, f64)) -> f64 {
    let dn = (a.0 - b.0).to_radians() * 6_371_000.0;
    let de = (a.1 - b.1).to_radians() * 6_371_000.0 * a.0.to_radians().cos();
    dn.hypot(de)
}

/// Where a track entry says the vehicle was.
pub fn at(v: &Value) -> (f64, f64) {
    (v["lat"].as_f64().unwrap(), v["lon"].as_f64().unwrap())
}

/// Where a track entry sends the vehicle, if it does.
pub fn target(v: &Value) -> Option<(f64, f64)> {
    Some((v["target"]["lat"].as_f64()?, v["target"]["lon"].as_f64()?))
}

/// A point of the demo plan (`examples/demo3x3.json`).
pub fn point(id: &str) -> (f64, f64) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo3x3.json");
    let plan = staygo_agent::plan::load(&path).unwrap();
    let p = plan.points.into_iter().find(|p| p.id.as_deref() == Some(id)).unwrap();
    (p.lat, p.lon)
}

/// Whether track entry `e` sends the vehicle to `p`.
pub fn is_goto_to(e: &Value, p: (f64, f64)) -> bool {
    e["event"] == "goto" && target(e).is_some_and(|t| metres(t, p) < 0.5)
}

/// The go-then-event sequence at r2c2: left for r2c1, broke off mid-leg, flew back, hovered at least
/// `acting_s` (simulated) while acting, went on.
pub fn assert_broke_off_flew_back_acted_and_went_on(track: &[Value], acting_s: f64) {
    let (r2c2, r2c1) = (point("r2c2"), point("r2c1"));
    let leave = track.iter().position(|e| is_goto_to(e, r2c1)).expect("went on towards r2c1");
    let back = leave + track[leave..].iter().position(|e| is_goto_to(e, r2c2)).expect("was sent back to r2c2");
    let e = &track[back];
    assert!(e["speed"].as_f64().unwrap() > 0.5, "broke off while flying: {e}");
    let from_r2c2 = metres(at(e), r2c2);
    assert!(from_r2c2 > 2.0 && from_r2c2 < 48.0, "broke off mid-leg, {from_r2c2:.1} m out: {e}");
    let arrived = back + track[back..].iter().position(|e| e["event"] == "arrive").expect("arrived back");
    assert!(metres(at(&track[arrived]), r2c2) < 1.0, "arrived back at r2c2: {}", track[arrived]);
    let again = arrived + track[arrived..].iter().position(|e| is_goto_to(e, r2c1)).expect("went on again");
    let hovered = track[again]["t"].as_f64().unwrap() - track[arrived]["t"].as_f64().unwrap();
    assert!(hovered >= acting_s, "hovered {hovered:.1} s at r2c2 while acting");
    let reached = again + track[again..].iter().position(|e| e["event"] == "arrive").expect("reached r2c1");
    assert!(metres(at(&track[reached]), r2c1) < 1.0);
}

/// The mission log of `method` under the state directory `state`.
pub fn mission_log(state: &std::path::Path, method: &str) -> Vec<Value> {
    let Some(folder) = super::plan_folder(state) else { return Vec::new() };
    let text = std::fs::read_to_string(folder.join(format!("{method}.missions.jsonl"))).unwrap_or_default();
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}
