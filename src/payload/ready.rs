//! Fail on the ground (docs/daemon.md#before-arming): whether the payload commands can run at all,
//! checked before the vehicle is armed — every command's program found and executable by this
//! user, the output folder writable. A missing detector found in the air costs a mission that
//! senses nothing; found here, it costs one line.

use std::path::{Path, PathBuf};

/// What the shell runs by itself: nothing to look for on disk.
const SHELL_WORDS: &[&str] = &[
    "!", "[", "[[", ":", ".", "{", "}", "(", ")", "alias", "break", "case", "cd", "command", "continue", "do", "done",
    "echo", "elif", "else", "esac", "eval", "exec", "exit", "export", "false", "fi", "for", "if", "kill", "printf",
    "pwd", "read", "return", "set", "shift", "test", "then", "times", "trap", "true", "type", "ulimit", "umask",
    "unset", "until", "wait", "while",
];

/// Why the payload cannot run: the key (`payload.process`), the path, what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("payload.{key}: {what}")]
pub struct NotReady {
    pub key: &'static str,
    pub what: String,
}

/// The programs a shell command line starts: the first word of each simple command (split at
/// `|`, `;`, `&` and newlines outside quotes), past variable assignments. Words holding
/// placeholders or expansions are left alone: they are not known before the point.
pub fn shell_programs(line: &str) -> Vec<String> {
    // Commands as lists of words, quotes removed.
    let mut commands: Vec<Vec<String>> = vec![Vec::new()];
    let mut word: Option<String> = None;
    let (mut single, mut double, mut escaped) = (false, false, false);
    for c in line.chars() {
        let quoted = single || double || escaped;
        match c {
            _ if escaped => escaped = false,
            '\\' if !single => {
                escaped = true;
                continue;
            }
            '\'' if !double => {
                single = !single;
                word.get_or_insert_with(String::new);
                continue;
            }
            '"' if !single => {
                double = !double;
                word.get_or_insert_with(String::new);
                continue;
            }
            _ => {}
        }
        if !quoted && (c.is_whitespace() || matches!(c, '|' | ';' | '&')) {
            if let (Some(w), Some(cmd)) = (word.take(), commands.last_mut()) {
                cmd.push(w);
            }
            if c != ' ' && c != '\t' {
                commands.push(Vec::new());
            }
            continue;
        }
        word.get_or_insert_with(String::new).push(c);
    }
    if let (Some(w), Some(cmd)) = (word, commands.last_mut()) {
        cmd.push(w);
    }
    let assignment = |w: &str| {
        w.split_once('=').is_some_and(|(name, _)| {
            name.chars().next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
                && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        })
    };
    commands
        .iter()
        .filter_map(|words| words.iter().find(|w| !assignment(w)).cloned())
        .filter(|w| !w.is_empty() && !SHELL_WORDS.contains(&w.as_str()) && !w.contains('{') && !w.contains('$'))
        .collect()
}

/// Finds `program` as `execvp` would: a path if it has a `/`, else on `PATH`; checks it is a regular
/// file this user may execute.
fn resolve(program: &str) -> Result<PathBuf, String> {
    let executable = |p: &Path| {
        std::fs::metadata(p).is_ok_and(|m| m.is_file())
            && nix::unistd::access(p, nix::unistd::AccessFlags::X_OK).is_ok()
    };
    if program.contains('/') {
        let path = PathBuf::from(program);
        return match std::fs::metadata(&path) {
            Err(e) => Err(format!("{program}: {e}")),
            Ok(m) if !m.is_file() => Err(format!("{program}: not a regular file")),
            Ok(_) if !executable(&path) => {
                Err(format!("{program}: not executable by this user (chmod +x, or check its owner)"))
            }
            Ok(_) => Ok(path),
        };
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|dir| dir.join(program))
        .find(|p| executable(p))
        .ok_or_else(|| format!("{program}: not found on PATH ({})", path.to_string_lossy()))
}

/// Checks that `payload.<key>`'s programs can run; says what was found, one line each.
pub fn check_programs(key: &'static str, programs: &[String]) -> Result<Vec<String>, NotReady> {
    programs
        .iter()
        .map(|program| {
            let path = resolve(program).map_err(|what| NotReady { key, what })?;
            Ok(format!("payload.{key}: {program} is {}", path.display()))
        })
        .collect()
}

/// Checks that the output folder `dir` can be written (making it if need be).
pub fn check_output_dir(dir: &Path) -> Result<String, NotReady> {
    let writable = std::fs::create_dir_all(dir).and_then(|()| {
        let probe = dir.join(format!(".staygo-write-test-{}", std::process::id()));
        std::fs::write(&probe, b"").and_then(|()| std::fs::remove_file(&probe))
    });
    writable.map_err(|e| NotReady { key: "output_dir", what: format!("{}: not writable: {e}", dir.display()) })?;
    Ok(format!("payload.output_dir: {} is writable", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::payload::command::CommandLine;

    #[test]
    fn the_programs_of_a_shell_line_are_its_commands_first_words() {
        assert_eq!(shell_programs("libcamera-still -n -o {out}/image.jpg"), ["libcamera-still"]);
        assert_eq!(shell_programs("A=1 B='x y' /opt/detect {capture} | tee log; echo done"), ["/opt/detect", "tee"]);
        assert_eq!(shell_programs("test -f {out}/x && touch {out}/y"), ["touch"]);
        assert_eq!(
            shell_programs("echo 'a | b; c' > /dev/null"),
            Vec::<String>::new(),
            "quoted operators split nothing"
        );
        assert_eq!(shell_programs("$DETECTOR {capture}"), Vec::<String>::new(), "an expansion is not known yet");
    }

    /// The checks of a payload whose processing is `process`, writing under `dir/out`.
    fn check(dir: &Path, process: CommandLine) -> Result<Vec<String>, NotReady> {
        let mut found = check_programs("process", &process.programs())?;
        found.push(check_output_dir(&dir.join("out"))?);
        Ok(found)
    }

    #[test]
    fn a_missing_or_unexecutable_program_is_named_before_arming() {
        let dir = tempfile::tempdir().unwrap();
        let e = check(dir.path(), CommandLine::Argv(vec!["/usr/local/bin/detect-nothing".into()])).unwrap_err();
        assert_eq!(e.key, "process");
        assert!(e.to_string().starts_with("payload.process: /usr/local/bin/detect-nothing: No such file"), "{e}");
        let script = dir.path().join("detect.sh");
        std::fs::write(&script, "#!/bin/sh\n").unwrap();
        let e = check(dir.path(), CommandLine::Argv(vec![script.display().to_string()])).unwrap_err();
        assert!(e.to_string().contains("not executable by this user"), "{e}");
        let e = check(dir.path(), CommandLine::Shell("no-such-camera-tool -o {out}/x".into())).unwrap_err();
        assert!(e.to_string().contains("no-such-camera-tool: not found on PATH"), "{e}");
        let ok = check(dir.path(), CommandLine::Shell("echo '{\"event\": false}'".into())).unwrap();
        assert!(ok.iter().any(|l| l.starts_with("payload.process: sh is")), "{ok:?}");
        assert!(dir.path().join("out").is_dir());
    }

    #[test]
    fn an_output_folder_that_cannot_be_written_is_named() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("file"), "").unwrap();
        let e = check(&dir.path().join("file"), CommandLine::Shell("true".into())).unwrap_err();
        assert_eq!(e.key, "output_dir");
        assert!(e.to_string().contains("file/out: not writable"), "{e}");
    }
}
