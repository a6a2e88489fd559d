//! Reading the files a user names — plans, configs, traces, probability maps, scenarios, faults,
//! keys, learned state — safely: only regular files, and only up to a size that fits their kind.
//!
//! A path can name anything. `/dev/zero` would be read until memory runs out, and opening a FIFO
//! blocks until somebody writes to it. So a file is opened without blocking, checked to be a regular
//! file on the open handle (not the path, which could change in between), and read up to its limit.
//! The errors are `std::io::Error`s whose text completes "cannot read: …".

use std::fs::{File, OpenOptions};
use std::io::{self, Read};
use std::path::Path;

/// Size limits per kind of file, bytes. Each is far above what a real file of that kind needs.
pub mod limit {
    const MIB: u64 = 1 << 20;
    /// A plan: 100 000 points of about 100 bytes each.
    pub const PLAN: u64 = 16 * MIB;
    /// A QGroundControl or Mission Planner file: their items are verbose.
    pub const IMPORT: u64 = 64 * MIB;
    /// A TOML configuration or faults script.
    pub const CONFIG: u64 = MIB;
    /// An event trace or a scenario: missions × points.
    pub const TRACE: u64 = 64 * MIB;
    /// A probability map: one number per point.
    pub const PROB_MAP: u64 = 16 * MIB;
    /// A MAVLink signing key: 32 bytes, or 64 hex digits.
    pub const KEY: u64 = 4096;
    /// A learned state: a DQN replay buffer is the largest part.
    pub const STATE: u64 = 1024 * MIB;
    /// The in-flight note.
    pub const NOTE: u64 = 4096;
}

/// What kind of thing a path names, for an error message.
fn kind(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt as _;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a named pipe (FIFO)"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Opens `path` for reading if it is a regular file, without blocking on a FIFO (and, for a file
/// of the agent's own, never through a symbolic link).
fn open_regular(path: &Path, own: bool) -> io::Result<(File, u64)> {
    use nix::fcntl::OFlag;
    use std::os::unix::fs::OpenOptionsExt as _;
    let mut flags = OFlag::O_NONBLOCK | OFlag::O_NOCTTY;
    if own {
        flags |= OFlag::O_NOFOLLOW;
    }
    let file = OpenOptions::new().read(true).custom_flags(flags.bits()).open(path).map_err(no_link)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("{}, not a regular file", kind(&meta))));
    }
    Ok((file, meta.len()))
}

/// Shows a byte count the way the limits are thought of.
fn size(bytes: u64) -> String {
    if bytes >= 1 << 20 { format!("{} MiB", bytes >> 20) } else { format!("{bytes} bytes") }
}

/// The error of an open that met a symbolic link with `O_NOFOLLOW`, said so.
fn no_link(e: io::Error) -> io::Error {
    if e.raw_os_error() == Some(libc::ELOOP) {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            "a symbolic link: the agent's own files are never reached through one (remove the link)",
        )
    } else {
        e
    }
}

/// Opens one of the agent's own files (in the state directory) with `options`, never through a
/// symbolic link: a link planted there would have the agent truncate or overwrite its target.
pub fn open_own(path: &Path, options: &mut OpenOptions) -> io::Result<File> {
    use nix::fcntl::OFlag;
    use std::os::unix::fs::OpenOptionsExt as _;
    // Nor blocked by a FIFO planted there.
    let flags = OFlag::O_NOFOLLOW | OFlag::O_NONBLOCK | OFlag::O_NOCTTY;
    options.custom_flags(flags.bits()).open(path).map_err(no_link)
}

/// [`read_text`] for one of the agent's own files: never through a symbolic link.
pub fn read_own_text(path: &Path, max: u64) -> io::Result<String> {
    text(read_from(path, max, true)?)
}

/// Reads the whole of regular file `path`, refusing one larger than `max` bytes.
pub fn read(path: &Path, max: u64) -> io::Result<Vec<u8>> {
    read_from(path, max, false)
}

fn read_from(path: &Path, max: u64, own: bool) -> io::Result<Vec<u8>> {
    let (file, len) = open_regular(path, own)?;
    let too_large = || io::Error::new(io::ErrorKind::FileTooLarge, format!("larger than {}", size(max)));
    if len > max {
        return Err(too_large());
    }
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    // The length can grow while reading: read one byte past the limit to tell.
    file.take(max + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max {
        return Err(too_large());
    }
    Ok(bytes)
}

/// [`read`] as UTF-8 text.
pub fn read_text(path: &Path, max: u64) -> io::Result<String> {
    text(read(path, max)?)
}

fn text(bytes: Vec<u8>) -> io::Result<String> {
    String::from_utf8(bytes).map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("not UTF-8 text ({e})")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regular_files_are_read_up_to_their_limit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, "hello").unwrap();
        assert_eq!(read_text(&path, 5).unwrap(), "hello");
        let e = read_text(&path, 4).unwrap_err();
        assert_eq!((e.kind(), e.to_string()), (io::ErrorKind::FileTooLarge, "larger than 4 bytes".to_string()));
        std::fs::write(&path, [0xff, 0xfe]).unwrap();
        assert!(read_text(&path, 10).unwrap_err().to_string().starts_with("not UTF-8 text"));
        assert_eq!(read(&dir.path().join("missing"), 10).unwrap_err().kind(), io::ErrorKind::NotFound);
    }

    #[test]
    fn devices_fifos_and_directories_are_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::S_IRUSR | nix::sys::stat::Mode::S_IWUSR).unwrap();
        assert_eq!(read(&fifo, 10).unwrap_err().to_string(), "a named pipe (FIFO), not a regular file");
        assert_eq!(read(Path::new("/dev/zero"), 10).unwrap_err().to_string(), "a character device, not a regular file");
        assert_eq!(read(dir.path(), 10).unwrap_err().to_string(), "a directory, not a regular file");
    }
}
