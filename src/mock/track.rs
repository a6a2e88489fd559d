//! Where the mock writes the track it flew: a JSON-lines file (flushed per line, since the track
//! is read while the mock runs and the mock may be killed), or a buffer shared with an in-process
//! test.

use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, PoisonError};

use serde_json::Value;

/// A track kept in memory, readable while the mock runs.
#[derive(Debug, Clone, Default)]
pub struct TrackBuffer(Arc<Mutex<Vec<Value>>>);

impl TrackBuffer {
    /// The lines so far.
    pub fn lines(&self) -> Vec<Value> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }

    fn push(&self, line: Value) {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).push(line);
    }
}

/// Where the track goes (`--track FILE`).
#[derive(Debug, Clone, Default)]
pub enum Track {
    #[default]
    Off,
    File(PathBuf),
    Memory(TrackBuffer),
}

/// An open track.
pub(super) enum Writer {
    Off,
    File(BufWriter<File>),
    Memory(TrackBuffer),
}

impl Writer {
    /// Opens the track: a file is created (empty) at once.
    pub(super) fn open(track: &Track) -> std::io::Result<Writer> {
        Ok(match track {
            Track::Off => Writer::Off,
            Track::File(path) => Writer::File(BufWriter::new(File::create(path)?)),
            Track::Memory(buffer) => Writer::Memory(buffer.clone()),
        })
    }

    pub(super) fn write(&mut self, line: Value) {
        match self {
            Writer::Off => {}
            Writer::File(w) => {
                let _ = writeln!(w, "{line}").and_then(|()| w.flush());
            }
            Writer::Memory(buffer) => buffer.push(line),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_track_goes_to_a_file_line_by_line_or_to_a_shared_buffer() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("track.jsonl");
        let mut file = Writer::open(&Track::File(path.clone())).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "", "created empty at once");
        file.write(serde_json::json!({"event": "arm"}));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"event\":\"arm\"}\n", "flushed per line");
        let buffer = TrackBuffer::default();
        let mut memory = Writer::open(&Track::Memory(buffer.clone())).unwrap();
        memory.write(serde_json::json!({"event": "takeoff"}));
        assert_eq!(buffer.lines(), vec![serde_json::json!({"event": "takeoff"})]);
        assert!(Writer::open(&Track::File(dir.path().join("no/such/dir/t.jsonl"))).is_err());
    }
}
