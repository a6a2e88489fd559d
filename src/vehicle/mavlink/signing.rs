//! MAVLink 2 message signing (docs/daemon.md#mavlink-2-signing): the shared secret comes from a key file that only its owner
//! may read. With a key, every message sent is signed and unsigned or wrongly signed messages are
//! dropped on receipt.
//!
//! The file holds the 32-byte secret, raw or as 64 hexadecimal digits (a trailing newline is fine):
//! `head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > mavlink.key && chmod 600 mavlink.key`.
//! Give the autopilot the same secret (ArduPilot: `SETUP_SIGNING`, e.g. from MAVProxy's `signing
//! key`; PX4: `MAV_x_SIGN` and the key in `/mavlink/mavlink-signing-key.bin`).

use std::path::{Path, PathBuf};

/// A key file that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {problem}", path.display())]
pub struct KeyError {
    pub path: PathBuf,
    pub problem: String,
}

/// Reads a signing key, refusing a file that the group or others can read or write.
pub fn load_key(path: &Path) -> Result<[u8; 32], KeyError> {
    let fail = |problem: String| KeyError { path: path.to_path_buf(), problem };
    let meta = std::fs::metadata(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(fail(format!(
                "the key is accessible to group or others (mode {mode:04o}); run chmod 600 on it"
            )));
        }
    }
    let bytes = crate::files::read(path, crate::files::limit::KEY).map_err(|e| fail(format!("cannot read: {e}")))?;
    if let Ok(key) = <[u8; 32]>::try_from(bytes.as_slice()) {
        return Ok(key);
    }
    let text = String::from_utf8_lossy(&bytes);
    let hex = text.trim();
    let digits: Option<Vec<u8>> = (0..hex.len())
        .step_by(2)
        .map(|i| hex.get(i..i + 2).and_then(|pair| u8::from_str_radix(pair, 16).ok()))
        .collect();
    match digits.map(<[u8; 32]>::try_from) {
        Some(Ok(key)) if hex.len() == 64 => Ok(key),
        _ => Err(fail(format!("expected 32 raw bytes or 64 hexadecimal digits, found {} bytes", bytes.len()))),
    }
}

/// The connection's signing set-up for `key`: sign what we send, accept only signed messages.
pub fn config(key: [u8; 32]) -> mavlink::SigningConfig {
    mavlink::SigningConfig::new(key, 0, true, false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn write(dir: &Path, name: &str, bytes: &[u8], mode: u32) -> std::path::PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    /// docs/daemon.md's line that turns a MAVProxy passphrase (`signing setup PASSPHRASE`, whose
    /// key is the passphrase's SHA-256) into a key file gives that key.
    #[test]
    fn a_mavproxy_passphrase_becomes_its_key_with_the_documented_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mavlink.key");
        let line = format!("umask 077; printf %s 'secret' | sha256sum | cut -c1-64 > {}", path.display());
        let made = std::process::Command::new("sh").args(["-c", &line]).status().unwrap();
        assert!(made.success());
        let key = load_key(&path).unwrap();
        let sha256_of_secret = "2bb80d537b1da3e38bd30361aa855686bde0eacd7162fef6a25fe97bf527a25b";
        let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, sha256_of_secret);
    }

    #[test]
    fn keys_raw_or_hex_and_only_private_files() {
        let dir = tempfile::tempdir().unwrap();
        let raw: Vec<u8> = (0..32).collect();
        assert_eq!(load_key(&write(dir.path(), "raw", &raw, 0o600)).unwrap().to_vec(), raw);
        let hex: String = raw.iter().map(|b| format!("{b:02x}")).collect::<String>() + "\n";
        assert_eq!(load_key(&write(dir.path(), "hex", hex.as_bytes(), 0o400)).unwrap().to_vec(), raw);
        let open = load_key(&write(dir.path(), "open", hex.as_bytes(), 0o644)).unwrap_err().to_string();
        assert!(open.contains("mode 0644") && open.contains("chmod 600"), "{open}");
        let group = load_key(&write(dir.path(), "group", &raw, 0o640)).unwrap_err().to_string();
        assert!(group.contains("group or others"), "{group}");
        let short = load_key(&write(dir.path(), "short", b"abcd\n", 0o600)).unwrap_err().to_string();
        assert!(short.contains("expected 32 raw bytes or 64 hexadecimal digits"), "{short}");
        let not_hex =
            load_key(&write(dir.path(), "nothex", "zz".repeat(32).as_bytes(), 0o600)).unwrap_err().to_string();
        assert!(not_hex.contains("64 hexadecimal digits"), "{not_hex}");
        let missing = load_key(&dir.path().join("missing")).unwrap_err();
        assert_eq!(missing.path, dir.path().join("missing"));
        assert!(missing.problem.starts_with("cannot read"), "{missing}");
    }
}
