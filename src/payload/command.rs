//! The command payload (docs/daemon.md#the-payload-commands): sensing, processing and action are the operator's own programs.
//!
//! Each is a command line from the config, as a string (run by `sh -c`, placeholders shell-quoted)
//! or an argument list (run directly). Placeholders: `{point}` (id), `{index}` (1-based), `{lat}`,
//! `{lon}`, `{alt}` (m above home), `{mission}`, `{out}` (a fresh folder for this mission and point)
//! and `{capture}` (what sensing produced). The same values are in the environment as
//! `STAYGO_POINT`, `STAYGO_INDEX`, `STAYGO_LAT`, `STAYGO_LON`, `STAYGO_ALT`, `STAYGO_MISSION`,
//! `STAYGO_OUT`, `STAYGO_CAPTURE`.
//!
//! Placeholders are expanded in one pass, so no value is ever expanded again, and point ids are of
//! a safe character set ([`crate::plan::is_safe_id`]), so `{out}` is always inside `output_dir`.
//!
//! Sensing may print `{"capture": "PATH"}`; otherwise the capture is `{out}`. Processing must print
//! `{"event": true|false}` as its last line (at most 1 MiB on stdout: past that it is read and
//! dropped, and reported as too long). The last lines a command writes on stderr go into the
//! agent's log, with the step and the point. A command that fails, hangs past its time-out (it is
//! killed) or prints anything else is a [`PayloadError`]: the mission goes on as configured and
//! nothing is learned from it.

use nix::sys::signal::{Signal, killpg};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::AsyncReadExt as _;

use crate::check::{FieldError, Validate};
use crate::payload::{Capture, Payload, PayloadError, ready};
use crate::plan::Waypoint;

/// A command line: a string for `sh -c`, or an argument vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CommandLine {
    Shell(String),
    Argv(Vec<String>),
}

impl CommandLine {
    /// The programs it runs: its first argument, or for a shell string `sh` and the first word of
    /// each of its commands ([`ready::shell_programs`]).
    pub fn programs(&self) -> Vec<String> {
        match self {
            CommandLine::Argv(argv) => argv.first().cloned().into_iter().collect(),
            CommandLine::Shell(line) => {
                let mut p = vec!["sh".to_string()];
                p.extend(ready::shell_programs(line));
                p
            }
        }
    }
}

/// What to do when processing fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnFailure {
    /// Fly on as if nothing was found.
    #[default]
    NoEvent,
    /// Act as if something was found (come back if gone): for actions that must not be missed.
    Event,
}

/// `[payload]` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PayloadConfig {
    pub sense: Option<CommandLine>,
    pub process: Option<CommandLine>,
    pub act: Option<CommandLine>,
    /// Parent of the per-mission, per-point output folders.
    pub output_dir: PathBuf,
    pub sense_timeout_s: f64,
    pub process_timeout_s: f64,
    pub act_timeout_s: f64,
    pub on_process_failure: OnFailure,
    /// After this many points in a row whose sensing or processing failed, the mission is given up
    /// and the vehicle sent home (0: never): a payload that keeps failing flies blind.
    pub max_consecutive_failures: usize,
}

impl Default for PayloadConfig {
    fn default() -> Self {
        PayloadConfig {
            sense: None,
            process: None,
            act: None,
            output_dir: PathBuf::from("staygo-data"),
            sense_timeout_s: 30.0,
            process_timeout_s: 120.0,
            act_timeout_s: 60.0,
            on_process_failure: OnFailure::NoEvent,
            max_consecutive_failures: 3,
        }
    }
}

/// Time-outs in range, and no command that is empty.
impl Validate for PayloadConfig {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::float;
        float("sense_timeout_s", self.sense_timeout_s, 0.1, 86400.0, " s")?;
        float("process_timeout_s", self.process_timeout_s, 0.1, 86400.0, " s")?;
        float("act_timeout_s", self.act_timeout_s, 0.1, 86400.0, " s")?;
        crate::check::range::count("max_consecutive_failures", self.max_consecutive_failures, 0, 100_000, "")?;
        for (key, cmd) in [("sense", &self.sense), ("process", &self.process), ("act", &self.act)] {
            match cmd {
                Some(CommandLine::Shell(s)) if s.trim().is_empty() => {
                    return Err(FieldError::new(key, "empty command"));
                }
                Some(CommandLine::Argv(v)) if v.first().is_none_or(|p| p.is_empty()) => {
                    return Err(FieldError::new(key, "empty argument list"));
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// The values placeholders stand for at one point.
#[derive(Debug, Clone)]
struct Context {
    pairs: Vec<(&'static str, String)>,
}

impl Context {
    /// Replaces every `{name}` of a known placeholder in one pass over `template`: a value is never
    /// looked at again, so a value holding `{out}` (a point id, say) stays that text and cannot
    /// smuggle a second expansion — or, unquoted by it, a shell command — into the line.
    fn expand(&self, template: &str, quote: bool) -> String {
        let mut out = String::with_capacity(template.len());
        let mut rest = template;
        while let Some(open) = rest.find('{') {
            out.push_str(&rest[..open]);
            let after = &rest[open + 1..];
            let value = after.find('}').and_then(|close| {
                let name = &after[..close];
                self.pairs.iter().find(|(n, _)| *n == name).map(|(_, v)| (close, v))
            });
            match value {
                Some((close, v)) => {
                    out.push_str(&if quote { shell_quote(v) } else { v.clone() });
                    rest = &after[close + 1..];
                }
                None => {
                    out.push('{');
                    rest = after;
                }
            }
        }
        out.push_str(rest);
        out
    }

    fn with_capture(&self, capture: &Path) -> Context {
        let mut c = self.clone();
        c.pairs.push(("capture", capture.display().to_string()));
        c
    }
}

/// `'…'` with embedded quotes escaped: safe in `sh -c` whatever the value holds.
fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The most a command may print on stdout, bytes: processing's answer is one short line.
const MAX_OUTPUT: usize = 1 << 20;
/// After a command exits, how long what is left in its output pipe is still read.
const DRAIN_GRACE: Duration = Duration::from_millis(500);
/// How much of a command's stderr goes into the agent's log: its last lines.
const STDERR_TAIL: usize = 4096;

/// The process groups of the payload commands running, kept in a file of the state directory so
/// that a restart after `kill -9` can kill what the dead agent left running
/// (docs/daemon.md#the-payload-commands). Each group is recorded with its leader's start time: only
/// processes of that group started since then and carrying the payload's environment are killed,
/// so a group id the system has since given to an unrelated process is never signalled.
#[derive(Debug, Clone)]
pub struct GroupLedger {
    path: PathBuf,
    live: std::sync::Arc<std::sync::Mutex<Vec<(i32, u64)>>>,
}

/// A process's group and start time (clock ticks after boot): `/proc/<pid>/stat` fields 5 and 22.
fn group_and_start(pid: i32) -> Option<(i32, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // After the command name, which is in parentheses and may hold anything.
    let fields: Vec<&str> = stat[stat.rfind(')')? + 1..].split_whitespace().collect();
    Some((fields.get(2)?.parse().ok()?, fields.get(19)?.parse().ok()?))
}

/// Whether a process was started by a payload command: its environment carries the placeholders'
/// variables (inherited by what the command starts).
fn started_by_payload(pid: i32) -> bool {
    std::fs::read(format!("/proc/{pid}/environ"))
        .is_ok_and(|env| env.split(|&b| b == 0).any(|var| var.starts_with(b"STAYGO_MISSION=")))
}

/// The processes still in the payload group `pgid` whose leader started at `started`: in the
/// group, started since, and started by a payload command. The leader itself may be gone (it was
/// killed with the agent), and a group id reused by an unrelated process is never one of ours:
/// its processes carry no payload environment.
fn left_in_group(pgid: i32, started: u64) -> Vec<i32> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<i32>().ok())
        .filter(|&pid| group_and_start(pid).is_some_and(|(g, t)| g == pgid && t >= started) && started_by_payload(pid))
        .collect()
}

impl GroupLedger {
    pub const NAME: &'static str = "payload.groups";

    /// The ledger in `state_dir`; first kills what an earlier run's payload commands left running.
    /// Returns the ledger and what was killed, for the log.
    pub fn take_over(state_dir: &Path) -> (GroupLedger, Vec<String>) {
        let path = state_dir.join(Self::NAME);
        let mut killed = Vec::new();
        let text = crate::files::read_own_text(&path, crate::files::limit::NOTE).unwrap_or_default();
        for line in text.lines() {
            let mut fields = line.split_whitespace().map(str::parse::<i64>);
            let (Some(Ok(pgid)), Some(Ok(started))) = (fields.next(), fields.next()) else { continue };
            let (Ok(pgid), Ok(started)) = (i32::try_from(pgid), u64::try_from(started)) else { continue };
            if pgid <= 1 {
                continue;
            }
            let pids = left_in_group(pgid, started);
            for &pid in &pids {
                let _ = nix::sys::signal::kill(Pid::from_raw(pid), Signal::SIGKILL);
            }
            if !pids.is_empty() {
                killed.push(format!("process group {pgid} ({} processes)", pids.len()));
            }
        }
        let _ = std::fs::remove_file(&path);
        (GroupLedger { path, live: Default::default() }, killed)
    }

    fn add(&self, pgid: i32) {
        if let Some((_, started)) = group_and_start(pgid) {
            self.edit(|live| live.push((pgid, started)));
        }
    }

    fn remove(&self, pgid: i32) {
        self.edit(|live| live.retain(|(g, _)| *g != pgid));
    }

    /// Rewrites the file from the live groups (no fsync: it only matters while the machine runs).
    fn edit(&self, change: impl FnOnce(&mut Vec<(i32, u64)>)) {
        let Ok(mut live) = self.live.lock() else { return };
        change(&mut live);
        let text: String = live.iter().map(|(g, t)| format!("{g} {t}\n")).collect();
        let tmp = self.path.with_extension("tmp");
        // In the state directory: never through a link planted there.
        let _ = std::fs::remove_file(&tmp);
        let written = crate::files::open_own(&tmp, std::fs::OpenOptions::new().write(true).create_new(true))
            .and_then(|mut f| std::io::Write::write_all(&mut f, text.as_bytes()))
            .and_then(|()| std::fs::rename(&tmp, &self.path));
        if let Err(e) = written {
            tracing::warn!(ledger = %self.path.display(), error = %e, "the payload's process groups could not be recorded");
        }
    }
}

/// Runs `cmd` with `ctx`, killing it after `timeout`; returns its stdout.
async fn run(
    step: &'static str,
    cmd: &CommandLine,
    ctx: &Context,
    timeout: Duration,
    ledger: Option<&GroupLedger>,
) -> Result<String, String> {
    let mut command = match cmd {
        CommandLine::Shell(s) => {
            let mut c = tokio::process::Command::new("sh");
            c.arg("-c").arg(ctx.expand(s, true));
            c
        }
        CommandLine::Argv(argv) => {
            let mut c = tokio::process::Command::new(ctx.expand(&argv[0], false));
            c.args(argv[1..].iter().map(|a| ctx.expand(a, false)));
            c
        }
    };
    for (name, value) in &ctx.pairs {
        command.env(format!("STAYGO_{}", name.to_ascii_uppercase()), value);
    }
    // Its own process group, so that a time-out kills what a shell started too, not just the shell.
    command.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).kill_on_drop(true).process_group(0);
    let agent = std::process::id();
    // SAFETY: between fork and exec only async-signal-safe calls: prctl and getppid.
    unsafe {
        command.pre_exec(move || {
            // Killed with the agent, however it dies (`kill -9` included); and if it died before
            // this line ran, at once.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0
                || libc::getppid() as u32 != agent
            {
                libc::_exit(137);
            }
            Ok(())
        });
    }
    let mut child = command.spawn().map_err(|e| format!("cannot start: {e}"))?;
    let group = child.id().and_then(|id| i32::try_from(id).ok());
    if let (Some(ledger), Some(pgid)) = (ledger, group) {
        ledger.add(pgid);
    }
    // What the group left behind (a child in the background) is killed with it, whatever ends the
    // command: its end, a time-out, or the mission dropping it.
    let _recorded = Recorded(ledger.cloned(), group);
    // If this future is dropped (the agent lost control of the vehicle mid-wait), the command
    // and everything it started go with it.
    let mut cancel = GroupKiller(group);
    let mut stdout = child.stdout.take();
    let stderr = child.stderr.take().map(|e| tokio::spawn(stderr_tail(e)));
    let finished = tokio::time::timeout(timeout, async {
        let mut out = Vec::new();
        let mut total = 0usize;
        let mut status = None;
        // Once the command has exited, what is still in the pipe is read for a moment more: a
        // child it left in the background may hold the pipe open for ever.
        let mut drain_until: Option<tokio::time::Instant> = None;
        let mut chunk = [0u8; 8192];
        let mut open = stdout.is_some();
        while open || status.is_none() {
            let read = async {
                match (stdout.as_mut(), drain_until) {
                    (Some(s), Some(until)) => tokio::time::timeout_at(until, s.read(&mut chunk)).await.ok(),
                    (Some(s), None) => Some(s.read(&mut chunk).await),
                    (None, _) => std::future::pending().await,
                }
            };
            tokio::select! {
                n = read, if open => match n {
                    // Kept up to the cap, so a runaway command cannot fill memory; read to the
                    // end past it (and dropped), so the command never blocks on a full pipe.
                    Some(Ok(n)) if n > 0 => {
                        total += n;
                        let room = MAX_OUTPUT.saturating_sub(out.len()).min(n);
                        out.extend_from_slice(&chunk[..room]);
                    }
                    Some(Err(e)) => return Err(e.to_string()),
                    // The end of the pipe, or the drain's time is up.
                    _ => open = false,
                },
                st = child.wait(), if status.is_none() => {
                    status = Some(st.map_err(|e| e.to_string())?);
                    drain_until = Some(tokio::time::Instant::now() + DRAIN_GRACE);
                }
            }
        }
        let status = status.ok_or_else(|| "no exit status".to_string())?;
        Ok::<_, String>((status, out, total))
    })
    .await;
    if finished.is_err() {
        kill_group(group, &mut child);
    }
    cancel.0 = None;
    if let Some(task) = stderr {
        // The pipe closes when the command (and its group) is gone; a grandchild that escaped the
        // group could hold it open, so the wait is bounded.
        if let Ok(Ok(tail)) = tokio::time::timeout(Duration::from_secs(1), task).await {
            let point = ctx.pairs.iter().find(|(n, _)| *n == "point").map_or("", |(_, v)| v.as_str());
            for line in tail.lines().filter(|l| !l.trim().is_empty()) {
                tracing::info!(step, point, line = %crate::one_line(line), "payload command's stderr");
            }
        }
    }
    match finished {
        Ok(Ok((status, _, total))) if status.success() && total > MAX_OUTPUT => {
            Err(format!("output too long: {total} bytes on stdout, at most {MAX_OUTPUT}"))
        }
        Ok(Ok((status, out, _))) if status.success() => Ok(String::from_utf8_lossy(&out).into_owned()),
        Ok(Ok((status, _, _))) => Err(format!("exited with {status}")),
        Ok(Err(e)) => Err(e),
        Err(_) => {
            tracing::warn!(step, secs = timeout.as_secs_f64(), "command timed out and was killed");
            Err(format!("no result within {:.0} s (killed)", timeout.as_secs_f64()))
        }
    }
}

/// Takes a command's process group out of the ledger once it is over.
struct Recorded(Option<GroupLedger>, Option<i32>);

impl Drop for Recorded {
    fn drop(&mut self) {
        if let (Some(ledger), Some(pgid)) = (&self.0, self.1) {
            ledger.remove(pgid);
        }
    }
}

/// Kills a command's process group when dropped, unless disarmed (`.0 = None`) once it is over.
struct GroupKiller(Option<i32>);

impl Drop for GroupKiller {
    fn drop(&mut self) {
        if let Some(pgid) = self.0 {
            let _ = killpg(Pid::from_raw(pgid), Signal::SIGKILL);
            tracing::info!(pgid, "payload command cancelled and killed");
        }
    }
}

/// A spawned task aborted when its handle is dropped: processing is cancelled with the mission.
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Kills a command and everything it started in its process group.
fn kill_group(group: Option<i32>, child: &mut tokio::process::Child) {
    if let Some(pgid) = group {
        let _ = killpg(Pid::from_raw(pgid), Signal::SIGKILL);
    }
    let _ = child.start_kill();
}

/// The last lines a command wrote on stderr (at most [`STDERR_TAIL`] bytes, read to the end so
/// it never blocks on a full pipe), for the agent's own log: the payload's messages land in the
/// agent's structured log instead of between its JSON lines.
async fn stderr_tail(mut stderr: tokio::process::ChildStderr) -> String {
    let mut kept: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 4096];
    while let Ok(n) = stderr.read(&mut chunk).await {
        if n == 0 {
            break;
        }
        kept.extend_from_slice(&chunk[..n]);
        if kept.len() > 2 * STDERR_TAIL {
            kept.drain(..kept.len() - STDERR_TAIL);
        }
    }
    if kept.len() > STDERR_TAIL {
        kept.drain(..kept.len() - STDERR_TAIL);
    }
    let text = String::from_utf8_lossy(&kept).into_owned();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}

/// The last non-empty line of a command's output, parsed as JSON.
fn last_json_line(out: &str) -> Option<serde_json::Value> {
    out.lines().rev().map(str::trim).find(|l| !l.is_empty()).and_then(|l| serde_json::from_str(l).ok())
}

/// Processing printed no `{"event": true|false}` as its last line; `start` is the first 80
/// characters it printed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected {{\"event\": true|false}} as the last line, got {start:?}")]
pub struct UnreadableOutput {
    pub start: String,
}

/// Reads processing's `{"event": true|false}`.
pub fn parse_process_output(out: &str) -> Result<bool, UnreadableOutput> {
    match last_json_line(out).as_ref().and_then(|v| v.get("event")).and_then(serde_json::Value::as_bool) {
        Some(e) => Ok(e),
        None => Err(UnreadableOutput { start: out.trim().chars().take(80).collect() }),
    }
}

/// Sense, process and act by running the configured commands.
pub struct CommandPayload {
    config: PayloadConfig,
    /// Where the running commands' process groups are recorded (the daemon's state directory).
    ledger: Option<GroupLedger>,
    mission: u64,
    /// The folders between `output_dir` and a mission's: the plan's and the method's
    /// ([`Payload::outputs_for`]), so that two plans or methods never share one.
    outputs: Vec<String>,
    /// The placeholders of the point last sensed, for its processing and its action.
    sensed: Option<(usize, Context)>,
    acting: Option<(usize, Context)>,
}

impl CommandPayload {
    pub fn new(config: PayloadConfig) -> Self {
        CommandPayload { config, ledger: None, mission: 0, outputs: Vec::new(), sensed: None, acting: None }
    }

    /// The placeholders of `point` at `at`, with `{out}` a folder made for it now: fresh (never
    /// one that exists: an earlier mission's outputs are never written over), inside `output_dir`,
    /// and reached through no symbolic link (docs/daemon.md#the-payload-commands).
    fn context(&self, point: usize, at: &Waypoint) -> Result<Context, PayloadError> {
        let fail = |why: String| PayloadError::Command { step: "sense", why, assume_event: false };
        // Plans are validated, but this is where an id becomes a path: never outside output_dir.
        if !crate::plan::is_safe_id(&at.id) {
            return Err(fail(format!("point id {:?} cannot name a folder ({})", at.id, crate::plan::ID_RULE)));
        }
        let root = &self.config.output_dir;
        std::fs::create_dir_all(root).map_err(|e| fail(format!("cannot create {}: {e}", root.display())))?;
        let mut dir = root.clone();
        let mission = format!("mission-{:06}", self.mission);
        for part in self.outputs.iter().map(String::as_str).chain([mission.as_str()]) {
            dir.push(part);
            real_dir(&dir).map_err(fail)?;
        }
        let out = dir.join(&at.id);
        std::fs::create_dir(&out).map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => fail(format!(
                "{} exists already: a point's outputs go into a fresh folder, never over another's (remove it, or point payload.output_dir elsewhere)",
                out.display()
            )),
            _ => fail(format!("cannot create {}: {e}", out.display())),
        })?;
        Ok(Context {
            pairs: vec![
                ("point", at.id.clone()),
                ("index", (point + 1).to_string()),
                ("lat", format!("{:.7}", at.lat)),
                ("lon", format!("{:.7}", at.lon)),
                ("alt", format!("{:.2}", at.alt)),
                ("mission", self.mission.to_string()),
                ("out", out.display().to_string()),
            ],
        })
    }

    /// The folder of mission `mission`'s outputs.
    fn mission_dir(&self, mission: u64) -> PathBuf {
        let mut dir = self.config.output_dir.clone();
        dir.extend(&self.outputs);
        dir.join(format!("mission-{mission:06}"))
    }

    fn out_dir(ctx: &Context) -> PathBuf {
        ctx.pairs.iter().find(|(n, _)| *n == "out").map(|(_, v)| PathBuf::from(v)).unwrap_or_default()
    }
}

/// Makes `dir` a directory if it is not one yet; refuses a symbolic link or anything else there.
fn real_dir(dir: &Path) -> Result<(), String> {
    match std::fs::symlink_metadata(dir) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(m) if m.file_type().is_symlink() => {
            Err(format!("{} is a symbolic link: payload outputs are never written through one", dir.display()))
        }
        Ok(_) => Err(format!("{} is not a directory", dir.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => match std::fs::create_dir(dir) {
            Ok(()) => Ok(()),
            // Made meanwhile (another point of the same mission, say): as good, if a directory.
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => real_dir(dir),
            Err(e) => Err(format!("cannot create {}: {e}", dir.display())),
        },
        Err(e) => Err(format!("cannot read {}: {e}", dir.display())),
    }
}

impl Payload for CommandPayload {
    type Processing = std::pin::Pin<Box<dyn Future<Output = Result<bool, PayloadError>> + Send>>;

    fn begin_mission(&mut self, mission: u64) -> Result<(), PayloadError> {
        self.mission = mission;
        Ok(())
    }

    fn ready(&self, next: Option<u64>) -> Result<Vec<String>, PayloadError> {
        let mut found = Vec::new();
        let c = &self.config;
        for (key, command) in [("sense", &c.sense), ("process", &c.process), ("act", &c.act)] {
            if let Some(command) = command {
                found.extend(ready::check_programs(key, &command.programs())?);
            }
        }
        found.push(ready::check_output_dir(&c.output_dir)?);
        if let Some(mission) = next {
            let dir = self.mission_dir(mission);
            if std::fs::symlink_metadata(&dir).is_ok() {
                return Err(ready::NotReady {
                    key: "output_dir",
                    what: format!(
                        "{} exists already: the outputs of an earlier mission {mission} (was the state directory reset?); move it away, or set payload.output_dir elsewhere",
                        dir.display()
                    ),
                }
                .into());
            }
            found.push(format!("payload.output_dir: mission {mission} writes into {}", dir.display()));
        }
        Ok(found)
    }

    fn failures_allowed(&self) -> Option<usize> {
        (self.config.max_consecutive_failures > 0).then_some(self.config.max_consecutive_failures)
    }

    fn outputs_for(&mut self, plan: &str, method: &str) {
        self.outputs = vec![plan.to_string(), method.to_string()];
    }

    fn take_over(&mut self, state_dir: &Path) -> Vec<String> {
        let (ledger, killed) = GroupLedger::take_over(state_dir);
        self.ledger = Some(ledger);
        killed
    }

    async fn sense(&mut self, point: usize, at: &Waypoint) -> Result<Capture, PayloadError> {
        let ctx = self.context(point, at)?;
        let default = Self::out_dir(&ctx);
        self.sensed = Some((point, ctx.clone()));
        self.acting = Some((point, ctx.with_capture(&default)));
        let Some(cmd) = &self.config.sense else { return Ok(Capture { path: Some(default) }) };
        let timeout = Duration::from_secs_f64(self.config.sense_timeout_s);
        let out = run("sense", cmd, &ctx, timeout, self.ledger.as_ref())
            .await
            .map_err(|why| PayloadError::Command { step: "sense", why, assume_event: false })?;
        let path = last_json_line(&out)
            .and_then(|v| v.get("capture").and_then(|c| c.as_str()).map(PathBuf::from))
            .unwrap_or(default);
        self.acting = Some((point, ctx.with_capture(&path)));
        Ok(Capture { path: Some(path) })
    }

    fn start_processing(&mut self, point: usize, capture: Capture) -> Self::Processing {
        let assume_event = self.config.on_process_failure == OnFailure::Event;
        let fail = move |why: String| PayloadError::Command { step: "process", why, assume_event };
        let Some(cmd) = self.config.process.clone() else {
            return Box::pin(std::future::ready(Err(fail("no [payload] process command configured".into()))));
        };
        let timeout = Duration::from_secs_f64(self.config.process_timeout_s);
        let capture_path = capture.path.unwrap_or_default();
        let ctx = match self.sensed.take() {
            Some((p, ctx)) if p == point => ctx,
            _ => Context { pairs: vec![("index", (point + 1).to_string()), ("mission", self.mission.to_string())] },
        }
        .with_capture(&capture_path);
        // Spawned, so that it runs while the vehicle flies whether or not anyone polls it yet.
        let ledger = self.ledger.clone();
        let task = AbortOnDrop(tokio::spawn(async move {
            let out = run("process", &cmd, &ctx, timeout, ledger.as_ref()).await.map_err(fail)?;
            parse_process_output(&out).map_err(|e| fail(e.to_string()))
        }));
        Box::pin(async move {
            let mut task = task;
            (&mut task.0).await.unwrap_or_else(|e| {
                Err(PayloadError::Command { step: "process", why: format!("task failed: {e}"), assume_event })
            })
        })
    }

    /// The action runs with the point's placeholders as sensing left them, `{capture}` included,
    /// in the same `{out}`.
    async fn act(&mut self, point: usize, at: &Waypoint) -> Result<(), PayloadError> {
        let Some(cmd) = self.config.act.clone() else { return Ok(()) };
        let ctx = match self.acting.take() {
            Some((p, ctx)) if p == point => ctx,
            // Never sensed here (the mission loop acts only after sensing): a folder of its own.
            _ => self.context(point, at)?,
        };
        let timeout = Duration::from_secs_f64(self.config.act_timeout_s);
        run("act", &cmd, &ctx, timeout, self.ledger.as_ref()).await.map(|_| ()).map_err(|why| PayloadError::Command {
            step: "act",
            why,
            assume_event: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geo::Enu;

    fn wp() -> Waypoint {
        Waypoint { id: "r1c1".into(), lat: 39.5, lon: 22.9, alt: 20.0, enu: Enu::default() }
    }

    fn payload(dir: &Path, process: &str) -> CommandPayload {
        let config = PayloadConfig {
            process: Some(CommandLine::Shell(process.into())),
            output_dir: dir.to_path_buf(),
            process_timeout_s: 0.5,
            on_process_failure: OnFailure::NoEvent,
            ..PayloadConfig::default()
        };
        let mut p = CommandPayload::new(config);
        p.begin_mission(3).unwrap();
        p
    }

    async fn process(p: &mut CommandPayload) -> Result<bool, PayloadError> {
        let capture = p.sense(0, &wp()).await?;
        p.start_processing(0, capture).await
    }

    fn block_on<F: std::future::Future>(f: F) -> F::Output {
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(f)
    }

    #[test]
    fn process_output_is_one_json_line_with_a_boolean_event() {
        assert_eq!(parse_process_output("{\"event\": true}\n"), Ok(true));
        assert_eq!(parse_process_output("loading model…\n{\"event\": false, \"score\": 0.1}\n\n"), Ok(false));
        for garbage in ["", "yes", "{\"event\": 1}", "{\"found\": true}", "[true]"] {
            assert!(parse_process_output(garbage).is_err(), "{garbage:?}");
        }
    }

    #[test]
    fn placeholders_and_environment_reach_the_command_safely_quoted() {
        let dir = tempfile::tempdir().unwrap();
        let mut p =
            payload(dir.path(), "test {point} = \"$STAYGO_POINT\" && test {mission} = 3 && echo '{\"event\": true}'");
        assert_eq!(block_on(process(&mut p)), Ok(true));
        assert!(dir.path().join("mission-000003").join("r1c1").is_dir());
    }

    fn context(pairs: &[(&'static str, &str)]) -> Context {
        Context { pairs: pairs.iter().map(|&(n, v)| (n, v.to_string())).collect() }
    }

    #[test]
    fn placeholders_expand_in_one_pass_and_values_are_never_expanded_again() {
        let ctx = context(&[("point", "{out};touch /tmp/x;"), ("out", "/data/m1/p1")]);
        assert_eq!(
            ctx.expand("echo sensed {point} > {out}/image.txt", true),
            "echo sensed '{out};touch /tmp/x;' > '/data/m1/p1'/image.txt"
        );
        assert_eq!(ctx.expand("{point}", false), "{out};touch /tmp/x;");
        // Unknown names, lone and unbalanced braces stay as written.
        assert_eq!(ctx.expand("{x} {} { {out", false), "{x} {} { {out");
        assert_eq!(ctx.expand("{{out}}", false), "{/data/m1/p1}");
        assert_eq!(context(&[("capture", "it's")]).expand("cat {capture}", true), r"cat 'it'\''s'");
    }

    #[test]
    fn a_value_holding_a_placeholder_runs_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let marker = dir.path().join("injected");
        // Sensing names a capture path that holds another placeholder and a command.
        let capture = format!("{{out}}';touch {};'", marker.display());
        let mut p = payload(dir.path(), "echo {capture} > /dev/null; echo '{\"event\": false}'");
        p.config.sense = Some(CommandLine::Argv(vec!["echo".into(), format!("{{\"capture\": \"{capture}\"}}")]));
        assert_eq!(block_on(process(&mut p)), Ok(false));
        assert!(!marker.exists(), "the capture's text ran as a command");
    }

    #[test]
    fn over_long_output_is_reported_as_such_not_as_a_hang() {
        let dir = tempfile::tempdir().unwrap();
        // 2 MB, then a valid result: the command must not block on a full pipe.
        let mut p = payload(dir.path(), "head -c 2000000 /dev/zero | tr '\\0' x; echo; echo '{\"event\": true}'");
        p.config.process_timeout_s = 20.0;
        let started = std::time::Instant::now();
        let e = block_on(process(&mut p)).unwrap_err();
        assert!(e.to_string().contains("output too long: 2000017 bytes"), "{e}");
        assert!(started.elapsed() < Duration::from_secs(15), "took the whole time-out: {:?}", started.elapsed());
    }

    /// Processing dropped mid-way (the vehicle was taken over) kills the command and what it
    /// started, at once.
    #[test]
    fn dropped_processing_kills_its_whole_process_group() {
        let dir = tempfile::tempdir().unwrap();
        let pid_file = dir.path().join("pid");
        let script = format!("sleep 60 & echo $$ > {}; wait", pid_file.display());
        let mut p = payload(dir.path(), &script);
        p.config.process_timeout_s = 120.0;
        block_on(async {
            let capture = p.sense(0, &wp()).await.unwrap();
            let processing = p.start_processing(0, capture);
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            while std::fs::read_to_string(&pid_file).map_or(true, |s| !s.ends_with('\n')) {
                assert!(std::time::Instant::now() < deadline, "processing never started");
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            drop(processing);
            let group: i32 = std::fs::read_to_string(&pid_file).unwrap().trim().parse().unwrap();
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            // No signal: only whether the group still exists.
            while nix::sys::signal::killpg(nix::unistd::Pid::from_raw(group), None).is_ok() {
                assert!(std::time::Instant::now() < deadline, "the command's group outlived the mission");
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
    }

    #[test]
    fn a_crash_garbage_or_a_hang_is_an_error_and_the_hang_is_killed() {
        let dirs: Vec<tempfile::TempDir> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
        let crash = block_on(process(&mut payload(dirs[0].path(), "exit 3"))).unwrap_err();
        assert!(crash.to_string().contains("exited with"), "{crash}");
        let garbage = block_on(process(&mut payload(dirs[1].path(), "echo maybe"))).unwrap_err();
        assert!(garbage.to_string().contains("expected {\"event\""), "{garbage}");
        let started = std::time::Instant::now();
        let hang = block_on(process(&mut payload(dirs[2].path(), "sleep 30"))).unwrap_err();
        assert!(hang.to_string().contains("killed"), "{hang}");
        assert!(started.elapsed() < Duration::from_secs(10));
        assert!(!hang.assume_event());
    }

    #[test]
    fn the_failure_policy_can_assume_an_event() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = payload(dir.path(), "exit 1");
        p.config.on_process_failure = OnFailure::Event;
        assert!(block_on(process(&mut p)).unwrap_err().assume_event());
    }

    #[test]
    fn sensing_can_name_its_capture() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = payload(dir.path(), "test \"$STAYGO_CAPTURE\" = /tmp/pic.jpg && echo '{\"event\": false}'");
        p.config.sense = Some(CommandLine::Argv(vec!["echo".into(), "{\"capture\": \"/tmp/pic.jpg\"}".into()]));
        assert_eq!(block_on(process(&mut p)), Ok(false));
    }

    /// Whether process group `pgid` still has a process in it (no signal sent).
    fn group_alive(pgid: i32) -> bool {
        killpg(Pid::from_raw(pgid), None).is_ok()
    }

    #[test]
    fn a_restart_kills_the_groups_an_earlier_run_recorded_and_only_those() {
        let dir = tempfile::tempdir().unwrap();
        let spawn = |payload: bool| {
            let mut c = std::process::Command::new("sleep");
            c.arg("30");
            if payload {
                c.env("STAYGO_MISSION", "1");
            }
            std::os::unix::process::CommandExt::process_group(&mut c, 0);
            c.spawn().unwrap()
        };
        let (ledger, killed) = GroupLedger::take_over(dir.path());
        assert!(killed.is_empty());
        // A payload group left running; one that ended (forgotten); a recorded group id now held
        // by an unrelated process (no payload environment).
        let (mut left, mut ended, mut unrelated) = (spawn(true), spawn(true), spawn(false));
        let (g1, g2, g3) = (left.id() as i32, ended.id() as i32, unrelated.id() as i32);
        for g in [g1, g2, g3] {
            ledger.add(g);
        }
        ledger.remove(g2);
        drop(ledger);
        let (_, killed) = GroupLedger::take_over(dir.path());
        assert_eq!(killed, [format!("process group {g1} (1 processes)")]);
        assert!(left.wait().is_ok());
        assert!(!group_alive(g1), "the recorded group was killed");
        assert!(group_alive(g2) && group_alive(g3), "only what the ledger holds, and only a payload's");
        for c in [&mut ended, &mut unrelated] {
            let _ = c.kill();
            let _ = c.wait();
        }
        assert!(!dir.path().join(GroupLedger::NAME).exists());
    }

    #[test]
    fn a_command_is_recorded_while_it_runs_and_forgotten_when_done() {
        let dir = tempfile::tempdir().unwrap();
        let ledger = dir.path().join(GroupLedger::NAME);
        let pid_file = dir.path().join("pid");
        // The shell is its group's leader: its pid is the group id.
        let script = format!("echo $$ > {}; sleep 0.5; echo '{{\"event\": true}}'", pid_file.display());
        let mut p = payload(dir.path(), &script);
        p.config.process_timeout_s = 20.0;
        assert!(p.take_over(dir.path()).is_empty());
        block_on(async {
            let capture = p.sense(0, &wp()).await.unwrap();
            let processing = p.start_processing(0, capture);
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            let recorded = loop {
                let pid = std::fs::read_to_string(&pid_file).unwrap_or_default();
                let text = std::fs::read_to_string(&ledger).unwrap_or_default();
                if pid.ends_with('\n') && text.lines().any(|l| l.split(' ').next() == Some(pid.trim())) {
                    break true;
                }
                if std::time::Instant::now() > deadline {
                    break false;
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            };
            assert!(recorded, "not recorded while it ran");
            assert_eq!(processing.await, Ok(true));
        });
        assert_eq!(std::fs::read_to_string(ledger).unwrap(), "", "forgotten when done");
    }

    #[test]
    fn a_background_child_holding_stdout_does_not_hold_up_the_answer() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = payload(dir.path(), "sleep 30 & echo '{\"event\": true}'");
        p.config.process_timeout_s = 20.0;
        let started = std::time::Instant::now();
        assert_eq!(block_on(process(&mut p)), Ok(true));
        assert!(started.elapsed() < Duration::from_secs(5), "waited for the background child: {:?}", started.elapsed());
    }

    #[test]
    fn the_action_has_the_capture_and_the_points_own_folder() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = payload(dir.path(), "echo '{\"event\": true}'");
        p.config.sense = Some(CommandLine::Argv(vec!["echo".into(), "{\"capture\": \"/tmp/pic.jpg\"}".into()]));
        p.config.act = Some(CommandLine::Shell(
            "test {capture} = /tmp/pic.jpg && test \"$STAYGO_CAPTURE\" = /tmp/pic.jpg && touch {out}/acted".into(),
        ));
        block_on(async {
            assert_eq!(process(&mut p).await, Ok(true));
            p.act(0, &wp()).await.unwrap();
        });
        assert!(dir.path().join("mission-000003/r1c1/acted").exists(), "the action ran in the point's folder");
    }

    #[test]
    fn outputs_go_into_fresh_folders_of_the_plan_and_method_never_through_a_link() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = payload(dir.path(), "echo '{\"event\": true}'");
        p.outputs_for("survey-0123", "bayes");
        block_on(p.sense(0, &wp())).unwrap();
        assert!(dir.path().join("survey-0123/bayes/mission-000003/r1c1").is_dir());
        // Another method flying the same plan writes elsewhere.
        let mut other = payload(dir.path(), "echo '{\"event\": true}'");
        other.outputs_for("survey-0123", "2bit");
        block_on(other.sense(0, &wp())).unwrap();
        assert!(dir.path().join("survey-0123/2bit/mission-000003/r1c1").is_dir());
        // The same mission and point again: refused, never written over.
        let e = block_on(p.sense(0, &wp())).unwrap_err().to_string();
        assert!(e.contains("r1c1 exists already"), "{e}");
        // A link in the way is refused, not followed.
        let elsewhere = tempfile::tempdir().unwrap();
        std::os::unix::fs::symlink(elsewhere.path(), dir.path().join("survey-0123/bayes/mission-000004")).unwrap();
        p.begin_mission(4).unwrap();
        let e = block_on(p.sense(0, &wp())).unwrap_err().to_string();
        assert!(e.contains("mission-000004 is a symbolic link"), "{e}");
        assert_eq!(std::fs::read_dir(elsewhere.path()).unwrap().count(), 0, "nothing written through the link");
    }

    #[test]
    fn empty_commands_and_bad_timeouts_are_config_errors() {
        let c = PayloadConfig { act: Some(CommandLine::Argv(vec![])), ..PayloadConfig::default() };
        assert_eq!(c.validate().unwrap_err().path(), "act");
        let c = PayloadConfig { process_timeout_s: 0.0, ..PayloadConfig::default() };
        assert_eq!(c.validate().unwrap_err().path(), "process_timeout_s");
    }
}
