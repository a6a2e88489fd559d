//! The telemetry log (`--tlog`, docs/daemon.md#telemetry-log): every MAVLink frame the link sends
//! and hears, in the `.tlog` format QGroundControl and MAVProxy write — each frame as it went over
//! the wire, after a big-endian u64 of microseconds since the Unix epoch — so that an incident can
//! be replayed in the tools the operator already has (`mavlogdump.py`, MAVExplorer, QGC's replay).
//!
//! One file per part of a run, in `<state-dir>/tlog/`: `…​.start.tlog` from the connection to the
//! first mission (the search for the autopilot, a recovery at start), `…​.mission-N.tlog` for each
//! mission, and `…​.wait.tlog` while the agent waits for the ground station's next start. Names
//! begin with the UTC time the file was opened, so they sort in order. A file stops growing at
//! `tlog_max_mb` (the next part starts a new one), and only the newest `tlog_keep` files are kept.
//!
//! Each frame is one `write` of its own, with no buffer in the process: a crash of the agent,
//! which is when the log is wanted, loses nothing the kernel was given. The log never stops the
//! agent: a file that cannot be written is said once and recording goes on with the next file.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{SystemTime, UNIX_EPOCH};

/// Where and how much to record.
#[derive(Debug, Clone, PartialEq)]
pub struct TlogSettings {
    /// The folder the files are written in (created if missing).
    pub dir: PathBuf,
    /// A file's largest size, bytes.
    pub max_bytes: u64,
    /// How many files to keep; the oldest are removed when a new one is opened.
    pub keep: usize,
    /// Put in every name, so that files of different methods in one state directory are told apart.
    pub label: String,
}

/// The recorder a link writes every frame to. [`Tlog::off`] records nothing.
#[derive(Debug)]
pub struct Tlog {
    settings: Option<TlogSettings>,
    current: Mutex<Option<Part>>,
}

/// The file being written.
#[derive(Debug)]
struct Part {
    file: File,
    path: PathBuf,
    written: u64,
    /// Set once the file is full or failed: nothing more is written to it.
    closed: bool,
    /// The record being written (time and frame), reused: a frame heard costs no allocation.
    record: Vec<u8>,
}

impl Tlog {
    /// A recorder that records nothing.
    pub fn off() -> Arc<Tlog> {
        Arc::new(Tlog { settings: None, current: Mutex::new(None) })
    }

    /// A recorder writing to `settings.dir`, which is created now. No file is open until the first
    /// [`Tlog::begin`].
    pub fn open(settings: TlogSettings) -> std::io::Result<Arc<Tlog>> {
        std::fs::create_dir_all(&settings.dir)?;
        Ok(Arc::new(Tlog { settings: Some(settings), current: Mutex::new(None) }))
    }

    /// Whether frames are recorded at all.
    pub fn on(&self) -> bool {
        self.settings.is_some()
    }

    /// Ends the current file and starts `<UTC time>.<label>.<part>.tlog`, then removes the oldest
    /// files beyond `tlog_keep`. A file that cannot be created is said, and nothing is recorded
    /// until the next part.
    pub fn begin(&self, part: &str) {
        let Some(settings) = &self.settings else { return };
        let mut current = self.current.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(old) = current.take() {
            // The end of a part (a mission, say) is where it should be on the disk.
            let _ = old.file.sync_data();
        }
        let stem = format!("{}.{}.{part}", utc_stamp(SystemTime::now()), settings.label);
        match create_new(&settings.dir, &stem) {
            Ok((file, path)) => {
                tracing::debug!(path = %path.display(), "telemetry log started");
                *current = Some(Part { file, path, written: 0, closed: false, record: Vec::with_capacity(300) });
            }
            Err(e) => tracing::warn!(
                "{}: cannot create a telemetry log: {e}; nothing is recorded until the next part",
                settings.dir.join(format!("{stem}.tlog")).display()
            ),
        }
        drop(current);
        prune(&settings.dir, settings.keep);
    }

    /// The file being written, if any.
    pub fn path(&self) -> Option<PathBuf> {
        let current = self.current.lock().unwrap_or_else(PoisonError::into_inner);
        current.as_ref().filter(|p| !p.closed).map(|p| p.path.clone())
    }

    /// Records one frame, stamped with the time now.
    pub fn frame(&self, bytes: &[u8]) {
        let Some(settings) = &self.settings else { return };
        let mut current = self.current.lock().unwrap_or_else(PoisonError::into_inner);
        let Some(part) = current.as_mut().filter(|p| !p.closed) else { return };
        let size = 8 + bytes.len() as u64;
        if part.written + size > settings.max_bytes {
            part.closed = true;
            tracing::warn!(
                "{}: the telemetry log reached mavlink.tlog_max_mb ({} MB); nothing more is recorded until the next part",
                part.path.display(),
                settings.max_bytes / 1_000_000
            );
            return;
        }
        part.record.clear();
        part.record.extend_from_slice(&micros_since_epoch(SystemTime::now()).to_be_bytes());
        part.record.extend_from_slice(bytes);
        match part.file.write_all(&part.record) {
            Ok(()) => part.written += size,
            Err(e) => {
                part.closed = true;
                tracing::warn!(
                    "{}: cannot write the telemetry log: {e}; nothing more is recorded until the next part",
                    part.path.display()
                );
            }
        }
    }
}

/// Creates `dir/stem.tlog`, or `dir/stem-2.tlog`, … if a file of that name exists (two parts
/// begun in one second).
fn create_new(dir: &Path, stem: &str) -> std::io::Result<(File, PathBuf)> {
    let mut n = 1;
    loop {
        let name = if n == 1 { format!("{stem}.tlog") } else { format!("{stem}-{n}.tlog") };
        let path = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(file) => return Ok((file, path)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 100 => n += 1,
            Err(e) => return Err(e),
        }
    }
}

/// Removes the oldest of our files (by name, which begins with the time) beyond `keep`.
fn prune(dir: &Path, keep: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut ours: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(is_ours))
        .collect();
    ours.sort();
    let excess = ours.len().saturating_sub(keep);
    for old in &ours[..excess] {
        if let Err(e) = std::fs::remove_file(old) {
            tracing::warn!("{}: cannot remove an old telemetry log: {e}", old.display());
        }
    }
}

/// Whether a file name is one [`Tlog::begin`] makes: `YYYYMMDDTHHMMSSZ.….tlog`.
fn is_ours(name: &str) -> bool {
    let b = name.as_bytes();
    name.ends_with(".tlog")
        && b.len() > 17
        && b[..8].iter().all(u8::is_ascii_digit)
        && b[8] == b'T'
        && b[9..15].iter().all(u8::is_ascii_digit)
        && b[15] == b'Z'
        && b[16] == b'.'
}

fn micros_since_epoch(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// `YYYYMMDDTHHMMSSZ`, the UTC time `t`.
fn utc_stamp(t: SystemTime) -> String {
    let secs = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rest) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_date(days as i64);
    format!("{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z", rest / 3600, rest % 3600 / 60, rest % 60)
}

/// The proleptic Gregorian date `days` after 1970-01-01 (the era arithmetic of the 400-year
/// cycle: 146 097 days, 400 years starting on 1 March so that the leap day is the cycle's last).
fn civil_date(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468; // days since 0000-03-01
    let era = z.div_euclid(146_097);
    let day_of_era = z.rem_euclid(146_097);
    let year_of_era = (day_of_era - day_of_era / 1460 + day_of_era / 36_524 - day_of_era / 146_096) / 365;
    let day_of_year = day_of_era - (365 * year_of_era + year_of_era / 4 - year_of_era / 100);
    let month_from_march = (5 * day_of_year + 2) / 153;
    let day = (day_of_year - (153 * month_from_march + 2) / 5 + 1) as u32;
    let month = if month_from_march < 10 { month_from_march + 3 } else { month_from_march - 9 } as u32;
    let year = year_of_era + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

/// Reads a `.tlog` back: each frame's time (µs since the epoch) and its bytes. For tests and tools;
/// a frame cut short at the end (a crash mid-write) ends the list.
pub fn read(path: &Path) -> std::io::Result<Vec<(u64, Vec<u8>)>> {
    let bytes = std::fs::read(path)?;
    let mut frames = Vec::new();
    let mut at = 0;
    while at + 8 + 2 <= bytes.len() {
        let stamp = u64::from_be_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
        let frame = &bytes[at + 8..];
        let len = match frame[0] {
            mavlink::MAV_STX => 8 + usize::from(frame[1]),
            mavlink::MAV_STX_V2 => {
                let Some(flags) = frame.get(2) else { break };
                let signed = flags & mavlink::consts::v2::IFLAG_SIGNED != 0;
                12 + usize::from(frame[1]) + if signed { 13 } else { 0 }
            }
            other => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("byte {}: {other:#04x} is not the start of a MAVLink frame", at + 8),
                ));
            }
        };
        if frame.len() < len {
            break;
        }
        frames.push((stamp, frame[..len].to_vec()));
        at += 8 + len;
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn settings(dir: &Path, max_bytes: u64, keep: usize) -> TlogSettings {
        TlogSettings { dir: dir.to_path_buf(), max_bytes, keep, label: "bayes".into() }
    }

    fn heartbeat_frame(sequence: u8) -> Vec<u8> {
        use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, MavMessage};
        let mut raw = mavlink::MAVLinkV2MessageRaw::new();
        let header = mavlink::MavHeader { system_id: 1, component_id: 191, sequence };
        raw.serialize_message(header, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        raw.raw_bytes().to_vec()
    }

    #[test]
    fn dates_are_the_calendars() {
        let at = |s: u64| utc_stamp(UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "19700101T000000Z");
        assert_eq!(at(951_782_400), "20000229T000000Z"); // a leap day of a year divisible by 400
        assert_eq!(at(951_868_799), "20000229T235959Z");
        assert_eq!(at(1_798_761_599), "20261231T235959Z");
        assert_eq!(at(4_107_542_400), "21000301T000000Z"); // 2100 is no leap year
        // Every day for 600 years: the dates follow one another.
        let mut last = civil_date(-1);
        assert_eq!(last, (1969, 12, 31));
        for day in 0..219_146 {
            let (y, m, d) = civil_date(day);
            let next_day = (y, m, d) > last && (d == last.2 + 1 || d == 1);
            assert!(next_day, "day {day}: {last:?} then {:?}", (y, m, d));
            last = (y, m, d);
        }
    }

    #[test]
    fn frames_are_written_after_their_big_endian_time_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let tlog = Tlog::open(settings(dir.path(), 1 << 20, 10)).unwrap();
        tlog.frame(&heartbeat_frame(0)); // before any part: nowhere to go
        tlog.begin("start");
        let before = micros_since_epoch(SystemTime::now());
        tlog.frame(&heartbeat_frame(1));
        tlog.frame(&heartbeat_frame(2));
        let after = micros_since_epoch(SystemTime::now());
        let path = tlog.path().unwrap();
        let name = path.file_name().unwrap().to_str().unwrap();
        assert!(is_ours(name) && name.ends_with(".bayes.start.tlog"), "{name}");
        let bytes = std::fs::read(&path).unwrap();
        let stamp = u64::from_be_bytes(bytes[..8].try_into().unwrap());
        assert!((before..=after).contains(&stamp), "{before} <= {stamp} <= {after}");
        assert_eq!(bytes[8], mavlink::MAV_STX_V2);
        let frames = read(&path).unwrap();
        assert_eq!(
            frames.iter().map(|(_, f)| f.clone()).collect::<Vec<_>>(),
            vec![heartbeat_frame(1), heartbeat_frame(2)]
        );
        assert!(frames[0].0 <= frames[1].0);
    }

    #[test]
    fn a_full_file_stops_growing_and_the_next_part_starts_a_new_one() {
        let dir = tempfile::tempdir().unwrap();
        let frame = heartbeat_frame(0);
        let record = 8 + frame.len() as u64;
        let tlog = Tlog::open(settings(dir.path(), 3 * record + 1, 10)).unwrap();
        tlog.begin("mission-1");
        let first = tlog.path().unwrap();
        for _ in 0..10 {
            tlog.frame(&frame);
        }
        assert_eq!(std::fs::metadata(&first).unwrap().len(), 3 * record);
        assert_eq!(tlog.path(), None, "a full file is said to be closed");
        tlog.begin("mission-1");
        let second = tlog.path().unwrap();
        assert_ne!(first, second, "a part begun in the same second gets a name of its own");
        tlog.frame(&frame);
        assert_eq!(read(&second).unwrap().len(), 1);
        assert_eq!(read(&first).unwrap().len(), 3);
    }

    #[test]
    fn only_the_newest_files_are_kept_and_nobody_elses() {
        let dir = tempfile::tempdir().unwrap();
        let foreign = dir.path().join("flight.tlog");
        std::fs::write(&foreign, b"somebody else's").unwrap();
        for old in ["20250101T000000Z.bayes.mission-1.tlog", "20250102T000000Z.bayes.mission-2.tlog"] {
            std::fs::write(dir.path().join(old), b"").unwrap();
        }
        let tlog = Tlog::open(settings(dir.path(), 1 << 20, 2)).unwrap();
        tlog.begin("mission-3");
        let mut left: Vec<String> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(left.len(), 3, "{left:?}");
        assert_eq!(left[0], "20250102T000000Z.bayes.mission-2.tlog");
        assert!(left[1].ends_with(".bayes.mission-3.tlog"));
        assert_eq!(left[2], "flight.tlog");
    }

    #[test]
    fn off_records_nothing_and_a_frame_cut_short_ends_the_reading() {
        let off = Tlog::off();
        off.begin("start");
        off.frame(&heartbeat_frame(0));
        assert!(!off.on() && off.path().is_none());

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.tlog");
        let mut bytes = Vec::new();
        for seq in 0..2 {
            bytes.extend_from_slice(&7u64.to_be_bytes());
            bytes.extend_from_slice(&heartbeat_frame(seq));
        }
        bytes.truncate(bytes.len() - 3);
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(read(&path).unwrap(), vec![(7, heartbeat_frame(0))]);
        std::fs::write(&path, [0u8; 12]).unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("not the start of a MAVLink frame"));
    }
}
