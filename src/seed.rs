//! How one seed becomes many independent streams: every seeded draw (simulated events, the
//! evaluation's runs, the RL agents' exploration) mixes its seed with an index here.

/// Mixes a seed and a mission index into an RNG seed (SplitMix64's finaliser), so neighbouring
/// missions get unrelated streams.
pub fn mission_seed(seed: u64, mission: u64) -> u64 {
    let mut z = seed ^ mission.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
