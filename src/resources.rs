//! What this process has used so far: peak resident memory and CPU time (docs/results.md#memory-and-cpu asks the daemon to
//! stay under 20 MB resident while flying, and to measure it).

/// Resource use of the whole process since it started.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Usage {
    /// Peak resident set size, MB (10⁶ bytes).
    pub peak_rss_mb: f64,
    /// Resident set size now, MB (Linux only).
    pub rss_mb: Option<f64>,
    /// CPU time in user mode, s.
    pub user_s: f64,
    /// CPU time in the kernel, s.
    pub system_s: f64,
}

impl Usage {
    /// User plus system CPU time, s.
    pub fn cpu_s(&self) -> f64 {
        self.user_s + self.system_s
    }

    /// `(peak_rss_mb, rss_mb, cpu_s)` as reported: memory to 0.1 MB, CPU time to the millisecond.
    pub fn reported(&self) -> (f64, Option<f64>, f64) {
        let tenth = |x: f64| (x * 10.0).round() / 10.0;
        (tenth(self.peak_rss_mb), self.rss_mb.map(tenth), (self.cpu_s() * 1000.0).round() / 1000.0)
    }
}

/// The process's usage now, from `getrusage`; `None` where the platform does not say.
#[cfg(unix)]
pub fn usage() -> Option<Usage> {
    use nix::sys::resource::{UsageWho, getrusage};
    use nix::sys::time::TimeValLike as _;
    let ru = getrusage(UsageWho::RUSAGE_SELF).ok()?;
    let secs = |t: nix::sys::time::TimeVal| t.num_microseconds() as f64 * 1e-6;
    // Linux's ru_maxrss (KiB) also counts the pages a forking parent shared before the exec, so a
    // process started by a large one (a test harness) reports the parent's size: prefer this
    // program's own high-water mark. macOS reports ru_maxrss in bytes.
    let peak = match peak_of_this_image() {
        Some(mb) => mb,
        None if cfg!(target_os = "macos") => ru.max_rss() as f64 / 1e6,
        None => ru.max_rss() as f64 * 1024.0 / 1e6,
    };
    Some(Usage {
        peak_rss_mb: peak,
        rss_mb: resident_now(),
        user_s: secs(ru.user_time()),
        system_s: secs(ru.system_time()),
    })
}

/// `VmHWM` of `/proc/self/status`, MB: the peak resident size since this program was loaded.
#[cfg(unix)]
fn peak_of_this_image() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.split_whitespace().next()?.parse().ok()?;
    Some(kib * 1024.0 / 1e6)
}

/// The resident set now, MB: the second field of `/proc/self/statm`, in pages.
#[cfg(unix)]
fn resident_now() -> Option<f64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: f64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    let page = nix::unistd::sysconf(nix::unistd::SysconfVar::PAGE_SIZE).ok()??;
    (page > 0).then(|| pages * page as f64 / 1e6)
}

#[cfg(not(unix))]
pub fn usage() -> Option<Usage> {
    None
}

/// Hands memory freed after a peak (saving a large learner state, training) back to the system, so
/// the daemon's resident size while flying is what it holds, not its last peak. glibc keeps freed
/// heap memory otherwise; other allocators and platforms return it themselves or not at all.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks glibc's own heap; any pad value is valid.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(unix)]
    fn usage_grows_with_what_the_process_does() {
        let before = super::usage().unwrap();
        // Touch 8 MB and spin a little: the peak and the CPU time cannot go down.
        let block = vec![1u8; 8_000_000];
        let mut x = 0u64;
        for (i, b) in block.iter().enumerate().step_by(4096) {
            x = x.wrapping_add(u64::from(*b) * i as u64);
        }
        let after = super::usage().unwrap();
        assert!(x > 0);
        assert!(after.peak_rss_mb >= before.peak_rss_mb && after.peak_rss_mb > 1.0, "{after:?}");
        assert!(after.cpu_s() >= before.cpu_s());
        if cfg!(target_os = "linux") {
            // Both from this program's own pages: the peak bounds the present.
            assert!(super::peak_of_this_image().is_some());
            let now = after.rss_mb.unwrap();
            assert!(now > 0.0 && now <= after.peak_rss_mb * 1.05 + 0.5, "{after:?}");
        }
    }
}
