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
use crate::payload::{Capture, Payload, PayloadError};
use crate::plan::Waypoint;

/// A command line: a string for `sh -c`, or an argument vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CommandLine {
    Shell(String),
    Argv(Vec<String>),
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
/// How much of a command's stderr goes into the agent's log: its last lines.
const STDERR_TAIL: usize = 4096;

/// Runs `cmd` with `ctx`, killing it after `timeout`; returns its stdout.
async fn run(step: &'static str, cmd: &CommandLine, ctx: &Context, timeout: Duration) -> Result<String, String> {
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
    let mut child = command.spawn().map_err(|e| format!("cannot start: {e}"))?;
    let group = child.id().and_then(|id| i32::try_from(id).ok());
    // If this future is dropped (the agent lost control of the vehicle mid-wait), the command
    // and everything it started go with it.
    let mut cancel = GroupKiller(group);
    let mut stdout = child.stdout.take();
    let stderr = child.stderr.take().map(|e| tokio::spawn(stderr_tail(e)));
    let finished = tokio::time::timeout(timeout, async {
        let mut out = Vec::new();
        let mut total = 0usize;
        if let Some(s) = stdout.as_mut() {
            // Kept up to the cap, so a runaway command cannot fill memory; read to the end past it
            // (and dropped), so the command never blocks on a full pipe.
            let mut chunk = [0u8; 8192];
            loop {
                let n = s.read(&mut chunk).await.map_err(|e| e.to_string())?;
                if n == 0 {
                    break;
                }
                total += n;
                let room = MAX_OUTPUT.saturating_sub(out.len()).min(n);
                out.extend_from_slice(&chunk[..room]);
            }
        }
        let status = child.wait().await.map_err(|e| e.to_string())?;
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
    mission: u64,
    /// The placeholders of the point last sensed, for its processing.
    sensed: Option<(usize, Context)>,
}

impl CommandPayload {
    pub fn new(config: PayloadConfig) -> Self {
        CommandPayload { config, mission: 0, sensed: None }
    }

    fn context(&self, point: usize, at: &Waypoint) -> Result<Context, PayloadError> {
        // Plans are validated, but this is where an id becomes a path: never outside output_dir.
        if !crate::plan::is_safe_id(&at.id) {
            return Err(PayloadError::Command {
                step: "sense",
                why: format!("point id {:?} cannot name a folder ({})", at.id, crate::plan::ID_RULE),
                assume_event: false,
            });
        }
        let out = self.config.output_dir.join(format!("mission-{:06}", self.mission)).join(&at.id);
        std::fs::create_dir_all(&out).map_err(|e| PayloadError::Command {
            step: "sense",
            why: format!("cannot create {}: {e}", out.display()),
            assume_event: false,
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

    fn out_dir(ctx: &Context) -> PathBuf {
        ctx.pairs.iter().find(|(n, _)| *n == "out").map(|(_, v)| PathBuf::from(v)).unwrap_or_default()
    }
}

impl Payload for CommandPayload {
    type Processing = std::pin::Pin<Box<dyn Future<Output = Result<bool, PayloadError>> + Send>>;

    fn begin_mission(&mut self, mission: u64) -> Result<(), PayloadError> {
        self.mission = mission;
        Ok(())
    }

    async fn sense(&mut self, point: usize, at: &Waypoint) -> Result<Capture, PayloadError> {
        let ctx = self.context(point, at)?;
        let default = Self::out_dir(&ctx);
        self.sensed = Some((point, ctx.clone()));
        let Some(cmd) = &self.config.sense else { return Ok(Capture { path: Some(default) }) };
        let timeout = Duration::from_secs_f64(self.config.sense_timeout_s);
        let out = run("sense", cmd, &ctx, timeout).await.map_err(|why| PayloadError::Command {
            step: "sense",
            why,
            assume_event: false,
        })?;
        let path = last_json_line(&out)
            .and_then(|v| v.get("capture").and_then(|c| c.as_str()).map(PathBuf::from))
            .unwrap_or(default);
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
        let task = AbortOnDrop(tokio::spawn(async move {
            let out = run("process", &cmd, &ctx, timeout).await.map_err(fail)?;
            parse_process_output(&out).map_err(|e| fail(e.to_string()))
        }));
        Box::pin(async move {
            let mut task = task;
            (&mut task.0).await.unwrap_or_else(|e| {
                Err(PayloadError::Command { step: "process", why: format!("task failed: {e}"), assume_event })
            })
        })
    }

    async fn act(&mut self, point: usize, at: &Waypoint) -> Result<(), PayloadError> {
        let Some(cmd) = self.config.act.clone() else { return Ok(()) };
        let ctx = self.context(point, at)?;
        let timeout = Duration::from_secs_f64(self.config.act_timeout_s);
        run("act", &cmd, &ctx, timeout).await.map(|_| ()).map_err(|why| PayloadError::Command {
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
        let dir = tempfile::tempdir().unwrap();
        let crash = block_on(process(&mut payload(dir.path(), "exit 3"))).unwrap_err();
        assert!(crash.to_string().contains("exited with"), "{crash}");
        let garbage = block_on(process(&mut payload(dir.path(), "echo maybe"))).unwrap_err();
        assert!(garbage.to_string().contains("expected {\"event\""), "{garbage}");
        let started = std::time::Instant::now();
        let hang = block_on(process(&mut payload(dir.path(), "sleep 30"))).unwrap_err();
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

    #[test]
    fn empty_commands_and_bad_timeouts_are_config_errors() {
        let c = PayloadConfig { act: Some(CommandLine::Argv(vec![])), ..PayloadConfig::default() };
        assert_eq!(c.validate().unwrap_err().path(), "act");
        let c = PayloadConfig { process_timeout_s: 0.0, ..PayloadConfig::default() };
        assert_eq!(c.validate().unwrap_err().path(), "process_timeout_s");
    }
}
