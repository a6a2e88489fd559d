//! The daemon in-process: `daemon::run` flies the 3×3 demo plan against `mock::run` over the
//! in-process `memory:` transport, both on one tokio runtime with its clock paused — a mission of
//! minutes of flight takes milliseconds, and every timing is exact. The payload is a test double
//! whose processing and action take tokio time. `tests/daemon_mock.rs` flies the real binaries
//! over UDP.

mod common;

use common::track::{assert_broke_off_flew_back_acted_and_went_on, at, is_goto_to, metres, mission_log, point};

use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;
use staygo_agent::config::Config;
use staygo_agent::decision::Method;
use staygo_agent::mission::MissionReport;
use staygo_agent::mock::{self, Faults, MockConfig, Track, TrackBuffer};
use staygo_agent::payload::{Capture, Payload, PayloadError};
use staygo_agent::plan::{PlanFile, Waypoint};
use staygo_agent::shutdown::{Shutdown, Trigger};
use staygo_agent::vehicle::mavlink::Flavour;

/// Simulated seconds processing takes: well inside a 14 s leg.
const PROCESS_S: f64 = 5.0;
/// Seconds the action takes.
const ACT_S: f64 = 6.25;

fn demo_plan_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo3x3.json")
}

fn demo_plan() -> PlanFile {
    staygo_agent::plan::load(&demo_plan_path()).unwrap()
}

/// Processing finds an event at the points named, after `process_s`; what finished is recorded.
struct TestPayload {
    events: Vec<usize>,
    process_s: f64,
    done: Done,
}

/// What the payload finished: `processed N`, `acted N` for route index N.
type Done = Arc<Mutex<Vec<String>>>;

impl Payload for TestPayload {
    type Processing = Pin<Box<dyn Future<Output = Result<bool, PayloadError>> + Send>>;

    fn begin_mission(&mut self, _: u64) -> Result<(), PayloadError> {
        Ok(())
    }

    async fn sense(&mut self, _: usize, _: &Waypoint) -> Result<Capture, PayloadError> {
        Ok(Capture::default())
    }

    fn start_processing(&mut self, point: usize, _: Capture) -> Self::Processing {
        let event = self.events.contains(&point);
        let (wait, done) = (Duration::from_secs_f64(self.process_s), self.done.clone());
        Box::pin(async move {
            tokio::time::sleep(wait).await;
            done.lock().unwrap().push(format!("processed {point}"));
            Ok(event)
        })
    }

    async fn act(&mut self, point: usize, _: &Waypoint) -> Result<(), PayloadError> {
        tokio::time::sleep(Duration::from_secs_f64(ACT_S)).await;
        self.done.lock().unwrap().push(format!("acted {point}"));
        Ok(())
    }
}

/// A flight to make: the vehicle, its faults, the agent's configuration.
struct Flight {
    flavour: Flavour,
    faults: Faults,
    /// Changes to the mock (a ground station, a signing key, …).
    mock: Box<dyn FnOnce(&mut MockConfig)>,
    config: Config,
    /// Route indices where processing finds an event.
    events: Vec<usize>,
    /// Seconds processing takes.
    process_s: f64,
    stop: Stop,
    /// What `--mission` names (the demo plan unless said).
    plan: PathBuf,
    /// Done once, while the first run flies, when the track holds a line this says yes to.
    meanwhile: Option<(Seen, Box<dyn FnOnce() + Send>)>,
}

/// Says yes to a line of the track.
type Seen = Arc<dyn Fn(&Value) -> bool + Send + Sync>;

impl Flight {
    /// `go` everywhere on the demo plan, an event at r2c2 (route index 4), no faults, the agent's
    /// defaults with `mavlink` (TOML lines of the `[mavlink]` section) on top.
    fn new(flavour: Flavour, mavlink: &str) -> Flight {
        Flight::with_config(flavour, &format!("[mavlink]\n{mavlink}\n"))
    }

    /// [`Flight::new`] with a whole configuration file's text.
    fn with_config(flavour: Flavour, toml: &str) -> Flight {
        let mut config: Config =
            staygo_agent::config::parse_toml(toml).unwrap_or_else(|e| panic!("test config: {e:?}"));
        config.agent.method = Method::Go;
        Flight {
            flavour,
            faults: Faults::default(),
            mock: Box::new(|_| {}),
            config,
            events: vec![4],
            process_s: PROCESS_S,
            stop: Stop::Never,
            plan: demo_plan_path(),
            meanwhile: None,
        }
    }

    /// Flies `plan` (`autopilot`: the mission the mock holds).
    fn plan(mut self, plan: &str) -> Flight {
        self.plan = PathBuf::from(plan);
        self
    }

    /// Does `action` once the track holds a line `seen` says yes to (an upload mid-mission, say).
    fn meanwhile(
        mut self,
        seen: impl Fn(&Value) -> bool + Send + Sync + 'static,
        action: impl FnOnce() + Send + 'static,
    ) -> Flight {
        self.meanwhile = Some((Arc::new(seen), Box::new(action)));
        self
    }

    fn method(mut self, method: Method) -> Flight {
        self.config.agent.method = method;
        self
    }

    fn faults(mut self, faults: impl FnOnce(&mut Faults)) -> Flight {
        faults(&mut self.faults);
        self
    }

    fn mock(mut self, change: impl FnOnce(&mut MockConfig) + 'static) -> Flight {
        self.mock = Box::new(change);
        self
    }

    fn processing_takes(mut self, seconds: f64) -> Flight {
        self.process_s = seconds;
        self
    }

    /// The first run stopped as by SIGTERM once the track holds a line `seen` says yes to.
    fn stop_when(mut self, seen: impl Fn(&Value) -> bool + Send + Sync + 'static) -> Flight {
        self.stop = Stop::When(Arc::new(seen));
        self
    }

    /// The first run killed (as by `kill -9`: the daemon dropped mid-step, no abort, no cleanup)
    /// once the track holds a line `seen` says yes to; later runs fly to their end.
    fn kill_first_when(mut self, seen: impl Fn(&Value) -> bool + Send + Sync + 'static) -> Flight {
        self.stop = Stop::KillFirst(Arc::new(seen));
        self
    }

    /// The first run stopped as by SIGTERM after `seconds` of it.
    fn stop_after(mut self, seconds: f64) -> Flight {
        self.stop = Stop::After(Duration::from_secs_f64(seconds));
        self
    }

    /// Flies it `runs` times in turn with the state in `state`, against one mock, the mock and the
    /// agent on this test's runtime; what each run gave (the track so far with each).
    async fn fly_runs(self, state: &Path, runs: usize) -> Vec<Flown> {
        static FLIGHTS: AtomicUsize = AtomicUsize::new(0);
        let name = format!("memory:flight-{}", FLIGHTS.fetch_add(1, Ordering::Relaxed));
        let logs = Logs::default();
        let subscriber = tracing_subscriber::fmt().json().with_env_filter("info").with_writer(logs.clone()).finish();
        let _logging = tracing::subscriber::set_default(subscriber);
        let track = TrackBuffer::default();
        let mut mock = MockConfig {
            track: Track::Memory(track.clone()),
            faults: self.faults,
            ..MockConfig::new(self.flavour, &name)
        };
        (self.mock)(&mut mock);
        let (stop_mock, mock_stopped) = tokio::sync::oneshot::channel::<()>();
        let mock = tokio::spawn(mock::run(mock, |_| {}, async {
            let _ = mock_stopped.await;
        }));
        // The listener first: the memory transport's convention.
        tokio::task::yield_now().await;
        let mut config = self.config;
        config.mavlink.connect = name;
        config.agent.state_dir = state.to_path_buf();
        let plan_path = self.plan.clone();
        let meanwhile = self.meanwhile.map(|(seen, action)| {
            let track = track.clone();
            tokio::spawn(async move {
                // Bounded by the flight: the task is aborted when the runs end.
                while !track.lines().iter().any(|l| seen(l)) {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                action();
            })
        });
        let mut flown = Vec::new();
        for run in 0..runs {
            let (mut shutdown, trigger) = Shutdown::manual();
            let mut kill = None;
            // Only the first run is stopped; later ones fly to their end.
            let watcher = match &self.stop {
                _ if run > 0 => None,
                Stop::Never => None,
                Stop::KillFirst(seen) => {
                    kill = Some(seen.clone());
                    None
                }
                Stop::When(seen) => Some(tokio::spawn(stop_on(track.clone(), seen.clone(), trigger))),
                Stop::After(wait) => Some(tokio::spawn(stop_after(*wait, trigger))),
            };
            let done = Done::default();
            let payload = TestPayload { events: self.events.clone(), process_s: self.process_s, done: done.clone() };
            let mut reports: Vec<MissionReport> = Vec::new();
            let on_mission = |r: &MissionReport| reports.push(r.clone());
            let run = staygo_agent::daemon::run(&config, &plan_path, payload, &mut shutdown, on_mission);
            let killed = {
                let track = track.clone();
                async move {
                    match kill {
                        Some(seen) => loop {
                            if track.lines().iter().any(|l| seen(l)) {
                                return;
                            }
                            tokio::time::sleep(Duration::from_millis(50)).await;
                        },
                        None => std::future::pending().await,
                    }
                }
            };
            // Bounded: a day of virtual time.
            let result = tokio::select! {
                r = tokio::time::timeout(Duration::from_secs(86_400), run) => match r {
                    Ok(result) => result.map_err(|e| e.to_string()),
                    Err(_) => Err("still flying after a virtual day".to_string()),
                },
                () = killed => Err("killed".to_string()),
            };
            if let Some(w) = watcher {
                w.abort();
            }
            // What the agent sent last (its summary to the ground station) reaches the mock.
            tokio::time::sleep(Duration::from_secs(1)).await;
            let done = done.lock().unwrap().clone();
            flown.push(Flown { result, reports, track: track.lines(), logs: logs.text(), done });
            logs.clear();
        }
        if let Some(task) = meanwhile {
            task.abort();
        }
        let _ = stop_mock.send(());
        mock.await.expect("the mock task").expect("the mock ran");
        flown
    }

    /// Flies it once with a state directory of its own.
    async fn fly(self) -> (Flown, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let flown = self.fly_runs(&dir.path().join("state"), 1).await.pop().unwrap();
        (flown, dir)
    }
}

/// When the first run of a flight is stopped: as by SIGTERM, or killed.
enum Stop {
    Never,
    /// Once the track holds a line this says yes to.
    When(Arc<dyn Fn(&Value) -> bool + Send + Sync>),
    /// After this much (virtual) time.
    After(Duration),
    /// The first run killed once the track holds such a line.
    KillFirst(Arc<dyn Fn(&Value) -> bool + Send + Sync>),
}

/// Requests the stop once the track holds a line `seen` says yes to.
async fn stop_on(track: TrackBuffer, seen: Arc<dyn Fn(&Value) -> bool + Send + Sync>, trigger: Trigger) {
    loop {
        if track.lines().iter().any(|l| seen(l)) {
            trigger.request("SIGTERM");
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn stop_after(wait: Duration, trigger: Trigger) {
    tokio::time::sleep(wait).await;
    trigger.request("SIGTERM");
}

/// What a flight gave: the daemon's result, the mission reports, the mock's track, the log.
struct Flown {
    result: Result<(), String>,
    reports: Vec<MissionReport>,
    track: Vec<Value>,
    logs: String,
    /// What the payload finished.
    done: Vec<String>,
}

impl Flown {
    /// The reports of a flight that must have succeeded.
    fn ok(&self) -> &[MissionReport] {
        assert!(self.result.is_ok(), "the daemon failed: {:?}\n{}", self.result, self.logs);
        &self.reports
    }

    /// The error of a flight that must have failed.
    fn err(&self) -> &str {
        match &self.result {
            Err(e) => e,
            Ok(()) => panic!("the daemon succeeded: {}", self.logs),
        }
    }

    /// The error and the log, as the binary's stderr would show them.
    fn said(&self) -> String {
        format!("{}\nerror: {}", self.logs, self.result.as_ref().err().map_or("", String::as_str))
    }
}

/// A log sink for one test.
#[derive(Clone, Default)]
struct Logs(Arc<Mutex<Vec<u8>>>);

impl Logs {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap()).into_owned()
    }

    fn clear(&self) {
        self.0.lock().unwrap().clear();
    }
}

impl std::io::Write for Logs {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Logs {
    type Writer = Logs;

    fn make_writer(&'a self) -> Logs {
        self.clone()
    }
}

/// Simulated time of the first arming in a track.
fn armed_at(flown: &[Value]) -> f64 {
    flown.iter().find(|e| e["event"] == "arm").expect("armed")["t"].as_f64().unwrap()
}

/// How long after a change on the vehicle the agent can know of it, seconds: a heartbeat period
/// and a little.
const HEARD_WITHIN_S: f64 = 1.5;

/// Movement commands after simulated time `t`: targets flown to, and those the autopilot ignored
/// (ArduPilot outside GUIDED), repositions, RTL.
fn movement_after(flown: &[Value], t: f64) -> Vec<&Value> {
    flown
        .iter()
        .filter(|e| e["t"].as_f64().unwrap_or(0.0) > t)
        .filter(|e| {
            e["event"] == "goto"
                || e["event"] == "target_ignored"
                || e["event"] == "rtl"
                || e["command"] == "MAV_CMD_DO_REPOSITION"
        })
        .collect()
}

#[tokio::test(start_paused = true)]
async fn go_with_an_event_breaks_off_and_returns() {
    for flavour in [Flavour::ArduPilot, Flavour::Px4] {
        let (flown, _dir) = Flight::new(flavour, "").fly().await;
        let m = flown.ok();
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].goes(), m[0].events(), m[0].returns()), (9, 1, 1), "{flavour:?}");
        assert_broke_off_flew_back_acted_and_went_on(&flown.track, ACT_S);
        let events: Vec<&str> = flown.track.iter().filter_map(|e| e["event"].as_str()).collect();
        for step in ["arm", "takeoff", "land", "landed", "disarm"] {
            assert!(events.contains(&step), "{flavour:?}: no {step} in the track");
        }
        let arrivals: Vec<&Value> = flown.track.iter().filter(|e| e["event"] == "arrive").collect();
        assert!(arrivals.len() >= 11, "every point, the return and home: {}", arrivals.len());
        // 20 m above home: for PX4, above the home it corrects after take-off, so higher above the
        // take-off point by the correction.
        let home_raised = if flavour == Flavour::Px4 { staygo_agent::mock::airframe::HOME_CORRECTION_M } else { 0.0 };
        let mission_alt = 20.0 + home_raised;
        assert!(
            arrivals.iter().all(|e| (e["alt"].as_f64().unwrap() - mission_alt).abs() < 0.5),
            "{flavour:?}: at mission altitude: {arrivals:?}"
        );
        let acted: Vec<&String> = flown.done.iter().filter(|d| d.starts_with("acted")).collect();
        assert_eq!(acted, ["acted 4"], "the action ran at r2c2 and nowhere else");
        assert_eq!(flown.done.iter().filter(|d| d.starts_with("processed")).count(), 9);
    }
}

/// `go-slow` at 2 m/s: every leg starts at 2 m/s and speeds up to 4 once processing is done; at
/// r2c2 (an event) it breaks off nearer than a 4 m/s go would be.
#[tokio::test(start_paused = true)]
async fn a_slow_go_changes_speed_mid_leg() {
    for flavour in [Flavour::ArduPilot, Flavour::Px4] {
        let flight = Flight::with_config(flavour, "[methods.go_slow]\nspeeds = [2.0]\n").method(Method::GoSlow);
        let (flown, _dir) = flight.fly().await;
        let m = flown.ok();
        assert_eq!((m[0].slow_goes(), m[0].returns()), (9, 1), "{flavour:?}");
        assert_eq!(m[0].decision_string(), "ggggggggg");
        let track = &flown.track;
        assert_broke_off_flew_back_acted_and_went_on(track, ACT_S);
        let changes: Vec<(usize, f64)> = track
            .iter()
            .enumerate()
            .filter(|(_, e)| e["event"] == "speed")
            .map(|(k, e)| (k, e["cruise_speed"].as_f64().unwrap()))
            .collect();
        let slow: Vec<usize> = changes.iter().filter(|c| c.1 == 2.0).map(|c| c.0).collect();
        assert_eq!(slow.len(), 9, "a slow-down at every point: {changes:?}");
        for &k in &slow {
            // Slowed down at the point, then sped up again mid-leg, before arriving anywhere.
            let next = track[k + 1..].iter().position(|e| e["event"] == "speed" || e["event"] == "arrive").unwrap();
            let e = &track[k + 1 + next];
            assert_eq!((e["event"].as_str(), e["cruise_speed"].as_f64()), (Some("speed"), Some(4.0)), "{e}");
            let moving = e["speed"].as_f64().unwrap();
            assert!(moving > 1.0 && moving < 2.1, "sped up from about 2 m/s mid-leg: {e}");
        }
        let r2c2 = point("r2c2");
        let back = track
            .iter()
            .position(|e| is_goto_to(e, r2c2) && e["speed"].as_f64().unwrap() > 0.5)
            .expect("sent back to r2c2");
        // Out at 2 m/s for the processing time dt (about 5 s): 0.8 s to reach 2 m/s, then 2 m/s;
        // a 4 m/s go would be 1.6 s accelerating, then 4 m/s, much further out.
        let left = track[..back].iter().rposition(|e| is_goto_to(e, point("r2c1"))).expect("left r2c2 for r2c1");
        let dt = track[back]["t"].as_f64().unwrap() - track[left]["t"].as_f64().unwrap();
        assert!(dt > 1.6, "processing took {dt:.1} s");
        let (at_2, at_4) = (0.8 + 2.0 * (dt - 0.8), 3.2 + 4.0 * (dt - 1.6));
        let out_m = metres(at(&track[back]), r2c2);
        assert!((out_m - at_2).abs() < 1.0, "broke off {out_m:.1} m out after {dt:.1} s, expected {at_2:.1}");
        assert!(at_4 > out_m + 2.5, "nearer than a 4 m/s go ({at_4:.1} m)");
    }
}

/// Two daemon runs on one state: the 2-bit predictor stays everywhere, then goes where nothing was
/// found. With `start = "mission-start"` nothing is armed before the ground station says start.
async fn stays_then_learns_to_go_across_runs(flavour: Flavour, mission_start: bool) {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let mut flight =
        Flight::new(flavour, if mission_start { "start = \"mission-start\"" } else { "" }).method(Method::TwoBit);
    if mission_start {
        // Pressed again every 5 s: the second run waits for a start of its own.
        flight = flight.mock(|m| {
            m.mission_start_after_s = Some(0.5);
            m.mission_start_every_s = Some(5.0);
        });
    }
    let runs = flight.fly_runs(&state, 2).await;
    let (first, second) = (&runs[0], &runs[1]);
    // Staying everywhere: every goto after the first (sent as the climb finishes) leaves a point at
    // rest, and nothing flies back.
    let gotos: Vec<&Value> = first.track.iter().filter(|e| e["event"] == "goto").collect();
    assert!(gotos.len() >= 10, "{}", gotos.len());
    assert!(gotos[1..].iter().all(|e| e["speed"].as_f64().unwrap() < 0.1), "a goto while moving: {gotos:?}");
    if mission_start {
        let sent = first.track.iter().position(|e| e["event"] == "mission_start_sent").expect("start sent");
        let armed = first.track.iter().position(|e| e["event"] == "arm").expect("armed");
        assert!(sent < armed, "armed only after the ground station said start");
    }
    let m1 = first.ok();
    assert_eq!((m1[0].mission, m1[0].decision_string().as_str()), (1, "SSSSSSSSS"));
    let m2 = second.ok();
    assert_eq!((m2[0].mission, m2[0].decision_string().as_str(), m2[0].returns()), (2, "GGGGSGGGG", 0));
    assert_eq!(mission_log(&state, "2bit").len(), 2);
}

#[tokio::test(start_paused = true)]
async fn ardupilot_stays_then_learns_to_go_across_runs() {
    stays_then_learns_to_go_across_runs(Flavour::ArduPilot, false).await;
}

#[tokio::test(start_paused = true)]
async fn px4_waits_for_mission_start_and_learns_across_runs() {
    stays_then_learns_to_go_across_runs(Flavour::Px4, true).await;
}

/// A `.waypoints` file of `n` waypoints in a row north of the mock's home, 50 m apart.
fn waypoints(n: usize) -> String {
    let mut text =
        "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t39.366\t22.928\t85\t1\n1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t20\t1\n"
            .to_string();
    for i in 0..n {
        let lat = 39.366 + 0.00045 * (i + 1) as f64;
        text.push_str(&format!("{}\t0\t3\t16\t0\t0\t0\t0\t{lat:.7}\t22.928\t20\t1\n", i + 2));
    }
    // RTL in frame 2 (MISSION), as QGC writes it: PX4 refuses a return to launch in a global frame.
    text.push_str(&format!("{}\t0\t2\t20\t0\t0\t0\t0\t0\t0\t0\t1\n", n + 2));
    text
}

/// `--mission autopilot` over a lossy link: the mission uploaded to the vehicle is read and flown;
/// an upload during the first mission is said and not followed, and the second mission flies it,
/// learned apart as a plan of its own.
async fn flies_the_mission_read_from_the_autopilot(flavour: Flavour) {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("mission.waypoints");
    std::fs::write(&file, waypoints(4)).unwrap();
    let (held, upload) = (file.clone(), file.clone());
    let config = "start = \"mission-start\"\ncommand_timeout_s = 0.2\ncommand_retries = 10\nheartbeat_timeout_s = 10";
    let mut flight = Flight::new(flavour, config)
        .plan("autopilot")
        .faults(|f| f.drop = 0.1)
        .mock(move |m| {
            m.mission = Some(held);
            m.mission_start_after_s = Some(0.5);
            m.mission_start_every_s = Some(5.0);
        })
        .meanwhile(
            |l| l["event"] == "arm",
            move || {
                std::fs::write(&upload, waypoints(3)).unwrap();
                let later = std::time::SystemTime::now() + Duration::from_secs(2);
                std::fs::File::options().write(true).open(&upload).unwrap().set_modified(later).unwrap();
            },
        );
    flight.events = vec![];
    flight.config.agent.missions = 2;
    let (flown, _dir) = flight.fly().await;
    let m = flown.ok();
    assert_eq!(m.iter().map(|r| r.points.len()).collect::<Vec<_>>(), [4, 3], "{}", flown.logs);
    assert!(flown.logs.contains("the mission read from the autopilot: 4 points"), "{}", flown.logs);
    assert!(flown.logs.contains("the autopilot's mission changed ("), "the upload mid-mission is said: {}", flown.logs);
    assert!(flown.logs.contains("a new plan, learned apart in"), "{}", flown.logs);
    let stored = flown.track.iter().filter(|e| e["event"] == "mission_stored").count();
    assert!(stored >= 1, "the mock saw the new file");
}

#[tokio::test(start_paused = true)]
async fn ardupilot_flies_the_mission_read_from_the_autopilot() {
    flies_the_mission_read_from_the_autopilot(Flavour::ArduPilot).await;
}

#[tokio::test(start_paused = true)]
async fn px4_flies_the_mission_read_from_the_autopilot() {
    flies_the_mission_read_from_the_autopilot(Flavour::Px4).await;
}

/// An autopilot that answers only the deprecated MISSION_REQUEST is asked with it, after the
/// MISSION_REQUEST_INT requests go unanswered; one whose answers come a request late (stale, out
/// of order) is read right; a vehicle with no mission is refused on the ground.
#[tokio::test(start_paused = true)]
async fn an_old_or_late_autopilots_mission_is_read_and_an_empty_one_refused() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("mission.waypoints");
    std::fs::write(&file, waypoints(2)).unwrap();
    let held = file.clone();
    let mut flight = Flight::new(Flavour::ArduPilot, "").plan("autopilot").mock(move |m| {
        m.mission = Some(held);
        m.old_mission_requests = true;
    });
    flight.events = vec![];
    let (flown, _dir) = flight.fly().await;
    let m = flown.ok();
    assert_eq!(m[0].points.len(), 2);
    assert!(flown.logs.contains("no answer to MISSION_REQUEST_INT; asking with MISSION_REQUEST"), "{}", flown.logs);
    // With `--start now` the mission read at start is the first mission's: read once.
    assert_eq!(flown.logs.matches("the mission read from the autopilot: 2 points").count(), 1, "{}", flown.logs);
    // Every item answered one request late: stale items are passed over, each is asked again.
    // Waypoints only, so that an item taken for the next one would show in the plan.
    let only: String = waypoints(3)
        .lines()
        .filter(|l| !l.contains("\t22\t") && !l.contains("\t20\t0"))
        .map(|l| l.to_string() + "\n")
        .collect();
    std::fs::write(&file, &only).unwrap();
    let held = file.clone();
    let mut flight = Flight::new(Flavour::Px4, "").plan("autopilot").mock(move |m| {
        m.mission = Some(held);
        m.late_mission_items = true;
    });
    flight.events = vec![];
    let (late, _dir) = flight.fly().await;
    assert_eq!(late.ok()[0].points.len(), 3);
    // The points of the file, in order: the fingerprint `plan import` gives it.
    let fingerprint = |logs: &str| logs.split("\"fingerprint\":\"").nth(1).map(|f| f[..16].to_string());
    let imported = staygo_agent::plan_import::import(&file, None).unwrap().plan;
    assert_eq!(fingerprint(&late.logs), Some(format!("{:016x}", imported.fingerprint())), "{}", late.logs);
    // No mission at all: nothing is flown, and the operator is told what to do.
    let (flown, _dir) = Flight::new(Flavour::Px4, "").plan("autopilot").fly().await;
    let error = flown.result.unwrap_err();
    assert!(error.contains("the autopilot holds no mission: upload one from the ground station"), "{error}");
    assert!(!flown.track.iter().any(|e| e["event"] == "arm"), "armed for no mission");
}

/// A stop request mid-flight commands `action`, which shows in the mock's track as `mode`, and
/// the daemon returns cleanly.
#[tokio::test(start_paused = true)]
async fn a_stop_mid_flight_commands_the_abort_action() {
    for (flavour, action, mode) in [
        (Flavour::ArduPilot, "rtl", "RTL"),
        (Flavour::Px4, "land", "AUTO.LAND"),
        (Flavour::ArduPilot, "hold", "LOITER"),
    ] {
        let flight = Flight::new(flavour, &format!("abort_action = \"{action}\"")).method(Method::Stay);
        let (flown, dir) = flight.stop_when(|e| e["event"] == "arrive").fly().await;
        assert!(flown.result.is_ok(), "clean return after the stop: {:?}", flown.result);
        assert!(flown.track.iter().any(|e| e["mode"] == mode), "{mode} commanded: {:?}", flown.track);
        let log = mission_log(&dir.path().join("state"), "stay");
        assert!(log[0]["reason"].as_str().unwrap().starts_with("stopped by SIGTERM"), "{}", log[0]);
    }
}

#[tokio::test(start_paused = true)]
async fn a_pilot_mode_change_aborts_and_the_agent_sends_no_further_target() {
    let flight = Flight::new(Flavour::ArduPilot, "")
        .faults(|f| f.mode_change.push(Faults::parse_mode_change("40:LOITER").unwrap()));
    let (flown, dir) = flight.fly().await;
    assert!(flown.err().contains("flight mode changed to LOITER by someone else"), "{}", flown.said());
    let changed = flown.track.iter().find(|e| e["event"] == "mode" && e["mode"] == "LOITER").expect("mode changed");
    // The agent hears of the change with the next heartbeat: from then on, nothing, not even a
    // target the autopilot ignores outside GUIDED.
    let after = movement_after(&flown.track, changed["t"].as_f64().unwrap() + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the pilot took over: {after:?}");
    let state = dir.path().join("state");
    let log = mission_log(&state, "go");
    assert_eq!(log.len(), 1);
    assert!(log[0]["reason"].as_str().unwrap().starts_with("control taken away"), "{}", log[0]);
    let state_files = common::plan_folder(&state).unwrap();
    assert!(!state_files.join("go.state.json").exists(), "an aborted mission is not learned from");
}

/// Commands sent (or position targets given) after `t`, in the mock's track.
fn commands_after(track: &[Value], t: f64) -> Vec<&Value> {
    track
        .iter()
        .filter(|e| e["event"] == "command" || e["event"] == "goto" || e["event"] == "command_ignored")
        .filter(|e| e["t"].as_f64().unwrap() > t)
        .collect()
}

/// A link lost mid-mission: the agent stops commanding at once and never resumes. When the link
/// comes back with the vehicle hovering in the agent's own mode (nothing else took it meanwhile),
/// nobody flies it: the agent brings it down with the abort action (docs/daemon.md#never-abandoning-the-vehicle).
#[tokio::test(start_paused = true)]
async fn link_loss_stops_commanding_and_a_returning_link_does_not_resume_the_mission() {
    // Silent from 40 s after arming for 10 s: the agent gives up after 3 s, then hears the vehicle
    // again within its 20 s wait.
    let flight = Flight::new(Flavour::Px4, "link_wait_s = 20")
        .faults(|f| f.heartbeat_stop.push(Faults::parse_heartbeat_stop("40:10").unwrap()));
    let (flown, dir) = flight.fly().await;
    let said = flown.said();
    assert!(flown.err().contains("link lost"), "{said}");
    assert!(said.contains("link back after"), "{said}");
    assert!(said.contains("the vehicle is armed in AUTO.LOITER"), "{said}");
    let lost = armed_at(&flown.track) + 40.0;
    let silent: Vec<&Value> = commands_after(&flown.track, lost + 3.0 + 1.5)
        .into_iter()
        .filter(|e| e["t"].as_f64().unwrap() < lost + 10.0)
        .collect();
    assert!(silent.is_empty(), "commands while the link was lost: {silent:?}");
    let back: Vec<&Value> = commands_after(&flown.track, lost + 10.0);
    assert!(back.iter().all(|e| e["command"] == "MAV_CMD_NAV_RETURN_TO_LAUNCH"), "the mission was resumed: {back:?}");
    assert!(!back.is_empty(), "the hovering vehicle was left with nobody flying it");
    assert!(flown.track.iter().any(|e| e["event"] == "disarm" && e["t"].as_f64().unwrap() > lost), "never came down");
    assert!(said.contains("abandoned; bringing it down with rtl"), "{said}");
    let aborted = mission_log(&dir.path().join("state"), "go")[0]["reason"].as_str().unwrap().to_string();
    assert!(aborted.contains("link lost") && !aborted.contains("abort action"), "{aborted}");
    assert!(!dir.path().join("state/vehicle.custody.json").exists(), "the vehicle is down: nothing left to watch");
}

/// While the link is down, somebody else takes the vehicle: a pilot's mode switch, or a ground
/// station's Hold on PX4 (in the agent's own AUTO.LOITER: only its target tells). When the link
/// comes back the agent commands nothing.
#[tokio::test(start_paused = true)]
async fn a_vehicle_taken_over_while_the_link_was_down_is_left_alone() {
    for (what, fault) in [("a mode switch", "mode"), ("a Hold", "hold")] {
        let flight = Flight::new(Flavour::Px4, "link_wait_s = 20").faults(move |f| {
            f.heartbeat_stop.push(Faults::parse_heartbeat_stop("40:10").unwrap());
            match fault {
                "mode" => f.mode_change.push(Faults::parse_mode_change("45:POSCTL").unwrap()),
                _ => f.gcs_hold.push(Faults::parse_at("45").unwrap()),
            }
        });
        let (flown, dir) = flight.fly().await;
        let said = flown.said();
        assert!(said.contains("link back after"), "{what}: {said}");
        let after = commands_after(&flown.track, armed_at(&flown.track) + 43.5);
        assert!(after.is_empty(), "{what}: the agent commanded a vehicle somebody else had: {after:?}");
        let custody = std::fs::read_to_string(dir.path().join("state/vehicle.custody.json")).unwrap();
        assert!(custody.contains("handed-over"), "{what}: {custody}");
    }
}

#[tokio::test(start_paused = true)]
async fn a_link_that_stays_down_is_reported_after_the_wait() {
    let flight = Flight::new(Flavour::ArduPilot, "link_wait_s = 1")
        .faults(|f| f.heartbeat_stop.push(Faults::parse_heartbeat_stop("40:100000").unwrap()));
    let (flown, _dir) = flight.fly().await;
    assert!(flown.err().contains("the link is still down after 1 s; not resumed"), "{}", flown.said());
}

fn deny(what: &str) -> impl FnOnce(&mut Faults) {
    let denial = Faults::parse_deny(what).unwrap();
    move |f: &mut Faults| f.deny.push(denial)
}

#[tokio::test(start_paused = true)]
async fn a_denied_command_aborts_with_the_autopilots_answer() {
    let (flown, _dir) = Flight::new(Flavour::ArduPilot, "").faults(deny("MAV_CMD_NAV_TAKEOFF:DENIED")).fly().await;
    assert!(flown.err().contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_DENIED"), "{}", flown.said());
}

#[tokio::test(start_paused = true)]
async fn temporary_rejections_and_a_lossy_link_still_complete_the_mission() {
    for flavour in [Flavour::Px4, Flavour::ArduPilot] {
        // Each try survives both ways with p = 0.64: allow ten resends (the default is 3). The
        // heartbeats are lost too: ten seconds of them before the link counts as lost.
        let flight = Flight::new(flavour, "command_timeout_s = 0.2\ncommand_retries = 10\nheartbeat_timeout_s = 10")
            .faults(deny("MAV_CMD_NAV_TAKEOFF:TEMPORARILY_REJECTED:2"))
            .faults(|f| f.drop = 0.2);
        let (flown, _dir) = flight.fly().await;
        let m = flown.ok();
        assert_eq!((m[0].goes(), m[0].returns()), (9, 1), "{flavour:?}");
        let rejected = flown
            .track
            .iter()
            .filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF" && e["result"] == "MAV_RESULT_TEMPORARILY_REJECTED")
            .count();
        assert_eq!(rejected, 2);
    }
}

#[tokio::test(start_paused = true)]
async fn an_unexpected_disarm_aborts_and_the_agent_takes_no_control_back() {
    let flight = Flight::new(Flavour::ArduPilot, "").faults(|f| f.disarm.push(Faults::parse_at("40").unwrap()));
    let (flown, dir) = flight.fly().await;
    assert!(flown.err().contains("control taken away: the vehicle disarmed"), "{}", flown.said());
    let disarmed = flown.track.iter().find(|e| e["event"] == "disarm").expect("disarmed")["t"].as_f64().unwrap();
    let after = movement_after(&flown.track, disarmed + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the disarm: {after:?}");
    let log = mission_log(&dir.path().join("state"), "go");
    assert!(log[0]["reason"].as_str().unwrap().contains("the vehicle disarmed"), "{}", log[0]);
    assert!(!log[0]["reason"].as_str().unwrap().contains("abort action"), "no abort action when hands off");
}

#[tokio::test(start_paused = true)]
async fn a_critical_system_status_aborts_the_mission() {
    let flight = Flight::new(Flavour::Px4, "").faults(|f| f.critical.push(Faults::parse_at("40").unwrap()));
    let (flown, dir) = flight.fly().await;
    assert!(flown.err().contains("control taken away: the autopilot reports a critical state"), "{}", flown.said());
    // The next heartbeat says so (1 s).
    let noticed = armed_at(&flown.track) + 40.0 + HEARD_WITHIN_S;
    assert!(movement_after(&flown.track, noticed).is_empty(), "commanded after the critical status");
    let log = mission_log(&dir.path().join("state"), "go");
    assert!(log[0]["reason"].as_str().unwrap().contains("critical state"));
}

#[tokio::test(start_paused = true)]
async fn unsupported_and_failed_commands_abort_the_step_with_the_autopilots_answer() {
    // Before take-off: the mission never leaves the ground.
    let (flown, _dir) = Flight::new(Flavour::Px4, "").faults(deny("MAV_CMD_NAV_TAKEOFF:UNSUPPORTED")).fly().await;
    assert!(flown.err().contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_UNSUPPORTED"), "{}", flown.said());
    let tries = flown.track.iter().filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF").count();
    assert_eq!(tries, 1, "a final answer is not retried");
    // In the air: the step fails, the mission is given up and the abort action (RTL) flies home.
    let (flown, dir) = Flight::new(Flavour::ArduPilot, "").faults(deny("MAV_CMD_DO_CHANGE_SPEED:FAILED")).fly().await;
    assert!(flown.err().contains("MAV_CMD_DO_CHANGE_SPEED: MAV_RESULT_FAILED"), "{}", flown.said());
    assert!(flown.track.iter().any(|e| e["event"] == "mode" && e["mode"] == "RTL"), "abort action flown");
    let log = mission_log(&dir.path().join("state"), "go");
    assert!(log[0]["reason"].as_str().unwrap().contains("(abort action: rtl)"));
}

#[tokio::test(start_paused = true)]
async fn an_unanswered_command_is_resent_a_bounded_number_of_times() {
    let flight = Flight::new(Flavour::Px4, "command_timeout_s = 0.2\ncommand_retries = 3")
        .faults(|f| f.ignore.push(Faults::parse_ignore("MAV_CMD_NAV_TAKEOFF").unwrap()));
    let (flown, _dir) = flight.fly().await;
    assert!(flown.err().contains("no COMMAND_ACK for MAV_CMD_NAV_TAKEOFF after 4 tries"), "{}", flown.said());
    let ignored = flown.track.iter().filter(|e| e["event"] == "command_ignored").count();
    assert_eq!(ignored, 4, "one send and three resends");
}

/// Another vehicle's autopilot heard first: with no system pinned the agent does not guess; with
/// the vehicle's pinned it flies, and says the other one is ignored.
#[tokio::test(start_paused = true)]
async fn a_second_autopilot_on_the_link_is_never_adopted_by_guess() {
    let (flown, _dir) = Flight::new(Flavour::ArduPilot, "").faults(|f| f.second_autopilot = true).fly().await;
    let err = flown.err();
    assert!(err.contains("more than one autopilot on memory:flight-"), "{err}");
    assert!(err.contains("system 42 (ArduPilot), system 1 (ArduPilot); set mavlink.system_id"), "{err}");
    assert!(!flown.track.iter().any(|e| e["event"] == "arm"), "armed with a guessed vehicle");
    let (flown, _dir) =
        Flight::new(Flavour::ArduPilot, "system_id = 1").faults(|f| f.second_autopilot = true).fly().await;
    assert_eq!(flown.ok()[0].returns(), 1);
    assert_broke_off_flew_back_acted_and_went_on(&flown.track, ACT_S);
    assert!(flown.logs.contains("another autopilot on the link: ignored"), "{}", flown.logs);
}

/// Hostile traffic (bad checksums, unknown messages, other systems' and components' heartbeats,
/// positions, acknowledgements and emergencies) changes nothing, with the system pinned or not.
#[tokio::test(start_paused = true)]
async fn hostile_traffic_on_the_link_changes_nothing() {
    for (flavour, pinned) in [(Flavour::ArduPilot, "system_id = 1"), (Flavour::Px4, "")] {
        let (flown, _dir) = Flight::new(flavour, pinned).faults(|f| f.junk = true).fly().await;
        let m = flown.ok();
        assert_eq!((m[0].goes(), m[0].returns()), (9, 1), "{flavour:?}");
        assert_broke_off_flew_back_acted_and_went_on(&flown.track, ACT_S);
        assert!(flown.logs.contains("\"system\":1,"), "the vehicle, system 1, was adopted: {}", flown.logs);
    }
}

#[tokio::test(start_paused = true)]
async fn mission_start_from_another_system_is_refused() {
    let flight = Flight::new(Flavour::Px4, "start = \"mission-start\"\ngcs_system_id = 255")
        .method(Method::Stay)
        .mock(|m| {
            m.mission_start_after_s = Some(0.3);
            m.gcs_system_id = 200;
        })
        .stop_after(30.0);
    let (flown, _dir) = flight.fly().await;
    let ack = flown.track.iter().find(|e| e["event"] == "mission_start_ack").expect("the mission start was answered");
    assert_eq!(ack["result"], "MAV_RESULT_DENIED");
    assert!(flown.result.is_ok(), "still waiting for a valid start when stopped: {:?}", flown.result);
    assert!(!flown.track.iter().any(|e| e["event"] == "arm"), "armed on a refused start");
    assert!(flown.logs.contains("mission start from an unknown system refused"), "{}", flown.logs);
}

#[tokio::test(start_paused = true)]
async fn after_a_takeover_a_new_mission_start_is_refused_while_the_vehicle_is_armed() {
    let mut flight = Flight::new(Flavour::Px4, "start = \"mission-start\"")
        .faults(|f| f.mode_change.push(Faults::parse_mode_change("40:POSCTL").unwrap()))
        .mock(|m| {
            m.mission_start_after_s = Some(0.3);
            m.mission_start_every_s = Some(1.0);
        })
        .stop_after(120.0);
    flight.config.agent.missions = 0;
    let (flown, _dir) = flight.fly().await;
    assert!(flown.logs.contains("mission start refused: the vehicle is armed"), "{}", flown.logs);
    assert!(
        flown
            .track
            .iter()
            .any(|e| e["event"] == "mission_start_ack" && e["result"] == "MAV_RESULT_TEMPORARILY_REJECTED"),
        "the ground station heard no TEMPORARILY_REJECTED"
    );
    assert_eq!(flown.track.iter().filter(|e| e["event"] == "arm").count(), 1, "armed again after the takeover");
}

/// A vehicle armed in a mode the agent did not set (a pilot's, after a takeover) is not taken:
/// the agent says why and flies nothing.
#[tokio::test(start_paused = true)]
async fn a_vehicle_that_is_still_armed_is_never_taken_for_a_mission() {
    let dir = tempfile::tempdir().unwrap();
    let flight =
        Flight::new(Flavour::Px4, "").faults(|f| f.mode_change.push(Faults::parse_mode_change("40:POSCTL").unwrap()));
    let runs = flight.fly_runs(&dir.path().join("state"), 2).await;
    assert!(runs[0].err().contains("flight mode changed to POSCTL"), "{}", runs[0].said());
    let taken_over_at = runs[0].track.last().unwrap()["t"].as_f64().unwrap();
    let err = runs[1].err();
    assert!(err.contains("the vehicle is armed in POSCTL"), "{}", runs[1].said());
    assert!(err.contains("left to whoever flies it; not starting a new mission by itself"), "{}", runs[1].said());
    let taken = runs[1]
        .track
        .iter()
        .any(|e| e["t"].as_f64().unwrap() > taken_over_at && (e["event"] == "takeoff" || e["event"] == "goto"));
    assert!(!taken, "the pilot's vehicle was taken");
}

/// A pilot who takes over while the agent waits for processing (a stay): the agent notices at
/// once, cancels processing, never runs the action, and sends nothing more.
#[tokio::test(start_paused = true)]
async fn a_takeover_during_a_stay_cancels_the_payload() {
    for (flavour, mode) in [(Flavour::ArduPilot, "LOITER"), (Flavour::Px4, "POSCTL")] {
        // r1c1 is reached about 22 s after arming; processing there takes 50.
        let change = Faults::parse_mode_change(&format!("30:{mode}")).unwrap();
        let flight = Flight::new(flavour, "")
            .method(Method::Stay)
            .processing_takes(50.0)
            .faults(move |f| f.mode_change.push(change));
        let (flown, dir) = flight.fly().await;
        assert!(flown.err().contains("control taken away"), "{}", flown.said());
        assert!(flown.done.is_empty(), "{flavour:?}: the payload finished after the takeover: {:?}", flown.done);
        let changed = flown.track.iter().find(|e| e["event"] == "mode" && e["mode"] == mode).expect("mode changed");
        let log = mission_log(&dir.path().join("state"), "stay");
        assert!(log[0]["reason"].as_str().unwrap().contains("control taken away"), "{}", log[0]);
        let after = movement_after(&flown.track, changed["t"].as_f64().unwrap() + HEARD_WITHIN_S);
        assert!(after.is_empty(), "commanded after the takeover: {after:?}");
    }
}

/// ArduCopter's GUIDED resets the speed to WPNAV_SPEED (10 m/s) when its first position target
/// arrives: the agent sets the cruise speed again then, and every leg flies at 4 m/s.
#[tokio::test(start_paused = true)]
async fn ardupilot_flies_the_cruise_speed_not_wpnav_speed() {
    let (flown, _dir) = Flight::new(Flavour::ArduPilot, "").fly().await;
    flown.ok();
    let fastest = flown.track.iter().filter_map(|e| e["speed"].as_f64()).fold(0.0, f64::max);
    assert!(fastest <= 4.05, "flew at {fastest} m/s, not the cruise speed 4");
    let resets = flown.track.iter().filter(|e| e["why"] == "guided waypoint sub-mode").count();
    assert_eq!(resets, 1, "the mock models ArduCopter's reset");
}

/// The take-off's ACK lost: the resend is answered FAILED (ArduCopter: already flying) or not at
/// all (PX4). The vehicle is climbing, so the first one was obeyed and the mission goes on.
#[tokio::test(start_paused = true)]
async fn a_lost_takeoff_ack_is_not_fatal() {
    for flavour in [Flavour::ArduPilot, Flavour::Px4] {
        let lost = Faults::parse_lose_ack("MAV_CMD_NAV_TAKEOFF").unwrap();
        let (flown, _dir) = Flight::new(flavour, "").faults(move |f| f.lose_ack.push(lost)).fly().await;
        assert_eq!(flown.ok()[0].returns(), 1);
        assert!(flown.track.iter().any(|e| e["event"] == "ack_lost"));
        let takeoffs = flown
            .track
            .iter()
            .filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF" || e["event"] == "command_unanswered")
            .count();
        assert!(takeoffs >= 2, "{flavour:?}: the take-off was not resent");
        if flavour == Flavour::ArduPilot {
            // PX4 answers a take-off once hovering: only ArduCopter's FAILED needs explaining.
            assert!(flown.logs.contains("it was obeyed"), "{}", flown.logs);
        }
    }
}

/// PX4's Hold from a ground station is a reposition to where the vehicle is, in the AUTO.LOITER
/// the agent's own repositions use: only the autopilot's target shows it. The agent notices.
#[tokio::test(start_paused = true)]
async fn px4_a_ground_station_hold_mid_leg_is_a_takeover() {
    // 30 s after arming: mid-leg. 10 s: 4 m short of r1c1, within a few metres of the agent's
    // target. 15 and 25 s: hovering at r1c1 in a stay, exactly where the agent holds it too
    // (issue 26, item 4: the agent flew on, or timed out and commanded RTL over the pilot's Hold).
    for at in ["30", "10", "15", "25"] {
        let flight = Flight::new(Flavour::Px4, "")
            .method(Method::Stay)
            .processing_takes(12.0)
            .faults(move |f| f.gcs_hold.push(Faults::parse_at(at).unwrap()));
        let (flown, dir) = flight.fly().await;
        assert!(flown.err().contains("the vehicle was sent elsewhere by someone else"), "{at}: {}", flown.said());
        let held = flown.track.iter().find(|e| e["event"] == "gcs_hold").expect("held")["t"].as_f64().unwrap();
        let after = movement_after(&flown.track, held + HEARD_WITHIN_S);
        assert!(after.is_empty(), "{at}: commanded after the hold: {after:?}");
        let log = mission_log(&dir.path().join("state"), "stay");
        assert!(log[0]["reason"].as_str().unwrap().contains("sent elsewhere"), "{at}: {}", log[0]);
        let custody = std::fs::read_to_string(dir.path().join("state/vehicle.custody.json")).unwrap();
        assert!(custody.contains("handed-over"), "{at}: the pilot's: {custody}");
    }
}

/// A Hold pressed during PX4's take-off switches it to AUTO.LOITER below the altitude.
#[tokio::test(start_paused = true)]
async fn px4_a_hold_during_the_take_off_is_a_takeover() {
    let flight = Flight::new(Flavour::Px4, "")
        .faults(|f| f.mode_change.push(Faults::parse_mode_change("3:AUTO.LOITER").unwrap()));
    let (flown, _dir) = flight.fly().await;
    assert!(flown.err().contains("the take-off was put on hold by someone else"), "{}", flown.said());
    assert!(!flown.track.iter().any(|e| e["event"] == "goto" || e["event"] == "rtl"), "flew on after the hold");
}

/// A refusal is explained only by a message that belongs to it: not by ArduCopter's INFO
/// "Arming motors" that came just before.
#[tokio::test(start_paused = true)]
async fn a_refusal_is_explained_only_by_its_own_message() {
    let (flown, _dir) = Flight::new(Flavour::ArduPilot, "").faults(deny("MAV_CMD_NAV_TAKEOFF:FAILED")).fly().await;
    let err = flown.err();
    assert!(err.contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_FAILED"), "{err}");
    assert!(!err.contains("(Arming motors)"), "{err}");
}

/// The mission time is the vehicle's own, from arming to disarm: not the wait for a fix.
#[tokio::test(start_paused = true)]
async fn the_mission_time_is_the_vehicles_own_from_arming_to_disarm() {
    let (flown, _dir) = Flight::new(Flavour::ArduPilot, "").mock(|m| m.ready_after_s = 60.0).fly().await;
    let time = flown.ok()[0].mission_time_s;
    let t = |event: &str| flown.track.iter().find(|e| e["event"] == event).unwrap()["t"].as_f64().unwrap();
    let flew = t("disarm") - t("arm");
    // Telemetry at 10 Hz, a heartbeat period for the disarm.
    assert!((time - flew).abs() < 1.5, "mission time {time} s, the vehicle flew {flew} s");
    assert!(time > 100.0 && t("arm") > 60.0, "{time} s");
}

/// The ground station sees the agent: mission start, each decision, each fly-back, the summary.
#[tokio::test(start_paused = true)]
async fn the_ground_station_is_told_what_the_agent_does() {
    let (flown, _dir) = Flight::new(Flavour::Px4, "").fly().await;
    flown.ok();
    let texts: Vec<&str> =
        flown.track.iter().filter(|e| e["event"] == "companion_text").map(|e| e["text"].as_str().unwrap()).collect();
    assert!(texts.contains(&"staygo: mission 1 start (go)"), "{texts:?}");
    assert!(texts.contains(&"staygo: r1c1 GO"), "{texts:?}");
    assert!(texts.contains(&"staygo: r2c2 event: flying back"), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("staygo: mission 1 done")), "{texts:?}");
    assert!(texts.iter().all(|t| t.len() <= 50));
}

/// Arming retried while pre-arm checks settle is said once, not once a second.
#[tokio::test(start_paused = true)]
async fn arming_retries_are_not_a_flood_of_log_lines() {
    // Refused 8 times, as ArduCopter refuses until its EKF uses GPS.
    let flight = Flight::new(Flavour::ArduPilot, "").faults(deny("MAV_CMD_COMPONENT_ARM_DISARM:FAILED:8"));
    let (flown, _dir) = flight.fly().await;
    flown.ok();
    let said = flown.logs.lines().filter(|l| l.contains("arming refused")).count();
    assert!((1..=2).contains(&said), "{said} lines: {}", flown.logs);
}

fn key_file(dir: &Path, name: &str, secret: &str, mode: u32) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, secret.repeat(32)).unwrap();
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(mode)).unwrap();
    path
}

/// Signing that does not match is named, not a silent wait: an unsigned autopilot, an unkeyed
/// agent, another key, a key file others can read. (Both sides keyed flies: tests/daemon_mock.rs.)
#[tokio::test(start_paused = true)]
async fn mavlink_signing_mismatches_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), "mavlink.key", "a1", 0o600);
    let other = key_file(dir.path(), "other.key", "b2", 0o600);
    let keyed = |key: &Path| format!("signing_key = \"{}\"\nconnect_timeout_s = 2", key.display());
    let signing = |key: PathBuf| move |m: &mut MockConfig| m.signing_key = Some(key);

    // The agent signs, the autopilot not: its unsigned heartbeats are dropped.
    let (flown, _d) = Flight::new(Flavour::Px4, &keyed(&key)).fly().await;
    let err = flown.err();
    assert!(err.contains("no multicopter autopilot heartbeat"), "{err}");
    assert!(err.contains("unsigned frames arrived and were dropped: the autopilot does not sign"), "{err}");
    assert!(!flown.track.iter().any(|e| e["event"] == "command"), "the autopilot obeyed an unsigned peer");

    // The autopilot signs and the agent does not: said at once.
    let (flown, _d) = Flight::new(Flavour::Px4, "connect_timeout_s = 5").mock(signing(key.clone())).fly().await;
    let err = flown.err();
    let unkeyed = "the autopilot signs its messages (MAVLink 2 signing) and mavlink.signing_key is not set";
    assert!(err.contains(unkeyed), "{err}");
    assert!(!flown.track.iter().any(|e| e["event"] == "arm"));

    // Both sign, with different keys: frames it cannot trust, and why.
    let (flown, _d) = Flight::new(Flavour::Px4, &keyed(&other)).mock(signing(key.clone())).fly().await;
    let err = flown.err();
    assert!(err.contains("frames arrived signed with another key: check that mavlink.signing_key"), "{err}");

    // A key others can read is refused before anything is sent.
    let open = key_file(dir.path(), "open.key", "a1", 0o644);
    let (flown, _d) = Flight::new(Flavour::Px4, &keyed(&open)).fly().await;
    let err = flown.err();
    assert!(err.contains("mavlink.signing_key:") && err.contains("(mode 0644); run chmod 600"), "{err}");
    assert!(!flown.track.iter().any(|e| e["event"] == "command"));
}

/// PX4 takes a reposition up a moment after acknowledging it, so an echo of the old target may
/// follow the ACK. When the reposition needed a resend (here the first send goes unanswered), that
/// echo comes more than the grace after the first send: the grace counts from acceptance, so it is
/// no takeover.
#[tokio::test(start_paused = true)]
async fn px4_a_reposition_taken_after_a_resend_is_no_takeover() {
    let once = Faults::parse_ignore("MAV_CMD_DO_REPOSITION:1").unwrap();
    let (flown, _dir) = Flight::new(Flavour::Px4, "").faults(move |f| f.ignore.push(once)).fly().await;
    assert_eq!(flown.ok()[0].returns(), 1, "{}", flown.logs);
    assert_eq!(flown.track.iter().filter(|e| e["event"] == "command_ignored").count(), 1);
}

/// The agent was killed mid-leg, far from home, and PX4's return to launch is long (it climbs to
/// RTL_RETURN_ALT, 60 m, flies back and descends): the restart commands it, waits for the home
/// before measuring the way back, and sees it through to the disarm — its bound is the flight
/// model's way home with the return altitude, in the vehicle's clock, extended while the vehicle
/// makes progress (issue 26, item 3: 42 s of wall clock, for a 70 s return).
#[tokio::test(start_paused = true)]
async fn a_restart_sees_a_long_return_through_to_the_disarm() {
    let dir = tempfile::tempdir().unwrap();
    let flight = Flight::new(Flavour::Px4, "").method(Method::Stay).kill_first_when(|e| {
        // Mid-leg to r1c3, the far corner's row.
        e["event"] == "goto" && e["target"]["lon"].as_f64().is_some_and(|lon| lon > 22.9288)
    });
    let runs = flight.fly_runs(&dir.path().join("state"), 2).await;
    assert_eq!(runs[0].result, Err("killed".to_string()));
    let said = runs[1].said();
    assert!(runs[1].err().contains("not starting a new mission by itself"), "{said}");
    assert!(said.contains("abandoned; bringing it down with rtl"), "{said}");
    assert!(said.contains("watching the vehicle come down"), "{said}");
    let killed_at = runs[0].track.last().unwrap()["t"].as_f64().unwrap();
    let after: Vec<&Value> = runs[1].track.iter().filter(|e| e["t"].as_f64().unwrap() > killed_at).collect();
    let rtl = after.iter().find(|e| e["event"] == "rtl").expect("RTL commanded");
    assert_eq!(rtl["rtl_alt"], 60.0, "PX4 climbs to its return altitude");
    let disarm = after.iter().find(|e| e["event"] == "disarm").expect("seen to the disarm");
    let took = disarm["t"].as_f64().unwrap() - rtl["t"].as_f64().unwrap();
    assert!(took > 60.0, "a long return: {took:.0} s");
    assert!(said.contains("the vehicle is down and disarmed"), "{said}");
    // Up to 60 m, 77 m home, down 60 m: 16 + 21 + 40 s. Without the climb and the higher descent, 34 s.
    let watched = said.lines().find(|l| l.contains("watching the vehicle come down")).unwrap_or("");
    let watched: Value = serde_json::from_str(watched).unwrap_or_default();
    let expected = watched["fields"]["expected_s"].as_f64().unwrap_or(0.0);
    assert!((70.0..85.0).contains(&expected), "the return's climb and descent counted: {expected} s: {said}");
    assert!(!dir.path().join("state/vehicle.custody.json").exists());
}

/// A refused return to launch falls back to landing; with returning and landing both refused the
/// agent holds, tells the ground station, and tries again until one is accepted — in the next
/// start too (issue 26, item 2).
#[tokio::test(start_paused = true)]
async fn a_refused_return_falls_back_to_landing_and_then_to_holding_and_trying_again() {
    // PX4: RTL denied, LAND accepted.
    let flight = Flight::new(Flavour::Px4, "")
        .method(Method::Stay)
        .faults(deny("MAV_CMD_NAV_RETURN_TO_LAUNCH:DENIED:20"))
        .stop_when(|e| e["event"] == "arrive");
    let (flown, _dir) = flight.fly().await;
    let said = flown.said();
    assert!(said.contains("rtl refused; trying land"), "{said}");
    assert!(
        flown.track.iter().any(|e| e["event"] == "mode" && e["mode"] == "AUTO.LAND" || e["event"] == "land"),
        "landed"
    );
    let texts: Vec<&str> =
        flown.track.iter().filter(|e| e["event"] == "companion_text").filter_map(|e| e["text"].as_str()).collect();
    assert!(texts.contains(&"staygo: rtl refused; trying land"), "the ground station is told: {texts:?}");
    assert!(texts.contains(&"staygo: landing where it is"), "{texts:?}");

    // PX4 again, returning and landing both refused four times: the stop leaves it holding; the
    // next start finds it abandoned, holds, tries again every 15 s, and the fifth return is taken.
    let dir = tempfile::tempdir().unwrap();
    let flight = Flight::new(Flavour::Px4, "")
        .method(Method::Stay)
        .faults(|f| {
            deny("MAV_CMD_NAV_RETURN_TO_LAUNCH:DENIED:4")(f);
            deny("MAV_CMD_NAV_LAND:DENIED:4")(f);
        })
        .stop_when(|e| e["event"] == "arrive");
    let runs = flight.fly_runs(&dir.path().join("state"), 2).await;
    let said = runs[0].said();
    assert!(runs[0].result.is_ok(), "{said}");
    assert!(said.contains("land refused; trying hold") && said.contains("holding where it is"), "{said}");
    let stopped_at = runs[0].track.last().unwrap()["t"].as_f64().unwrap();
    assert!(!runs[0].track.iter().any(|e| e["event"] == "disarm"), "still in the air after the first run");
    let said = runs[1].said();
    assert!(said.contains("abandoned; bringing it down with rtl"), "{said}");
    let after: Vec<&Value> = runs[1].track.iter().filter(|e| e["t"].as_f64().unwrap() > stopped_at).collect();
    let rtl_answers: Vec<&str> = after
        .iter()
        .filter(|e| e["event"] == "command" && e["command"] == "MAV_CMD_NAV_RETURN_TO_LAUNCH")
        .map(|e| e["result"].as_str().unwrap())
        .collect();
    assert_eq!(rtl_answers, ["MAV_RESULT_DENIED", "MAV_RESULT_DENIED", "MAV_RESULT_DENIED", "MAV_RESULT_ACCEPTED"]);
    assert!(after.iter().any(|e| e["event"] == "disarm"), "brought down in the end");
    assert!(!dir.path().join("state/vehicle.custody.json").exists());
}

/// With `start = "mission-start"` a restart that finds the vehicle abandoned brings it down and
/// then waits for the ground station, instead of exiting (issue 26, item 3); a start pressed while
/// the vehicle is still coming down is refused, and the next one flies.
#[tokio::test(start_paused = true)]
async fn with_mission_start_a_recovery_then_waits_for_the_ground_station() {
    let dir = tempfile::tempdir().unwrap();
    let toml = "[agent]\nmissions = 1\n[mavlink]\nstart = \"mission-start\"\n";
    let flight = Flight::with_config(Flavour::ArduPilot, toml)
        .method(Method::Stay)
        .mock(|m| {
            m.mission_start_after_s = Some(0.5);
            m.mission_start_every_s = Some(5.0);
        })
        .kill_first_when(|e| e["event"] == "arrive");
    let runs = flight.fly_runs(&dir.path().join("state"), 2).await;
    assert_eq!(runs[0].result, Err("killed".to_string()));
    let said = runs[1].said();
    assert!(said.contains("abandoned; bringing it down with rtl"), "{said}");
    assert!(said.contains("waiting for the ground station's start"), "{said}");
    let m = runs[1].ok();
    assert_eq!(m.iter().map(|r| r.mission).collect::<Vec<_>>(), [2], "the next mission, flown after the start");
    let starts: Vec<&str> = runs[1]
        .track
        .iter()
        .filter(|e| e["event"] == "mission_start_ack")
        .map(|e| e["result"].as_str().unwrap())
        .collect();
    assert!(starts.contains(&"MAV_RESULT_TEMPORARILY_REJECTED"), "a start while coming down is refused: {starts:?}");
}

/// Back-to-back missions on a fast, lossy link: right after a landing the last position heard
/// may be one from the descent. The next mission waits for a position heard since the disarm
/// instead of refusing a vehicle on the ground (issue 26, item 5: "the vehicle is disarmed in
/// LAND, on the ground: the agent starts only from a vehicle disarmed on the ground").
#[tokio::test(start_paused = true)]
async fn back_to_back_missions_on_a_fast_lossy_link_are_not_refused_on_stale_telemetry() {
    for (flavour, speedup) in [(Flavour::ArduPilot, 50.0), (Flavour::Px4, 50.0), (Flavour::Px4, 10.0)] {
        let toml = "[agent]\nmissions = 3\n[mavlink]\ncommand_retries = 10\ncommand_timeout_s = 0.05\n";
        let flight = Flight::with_config(flavour, toml).method(Method::Stay).processing_takes(1.0).mock(move |m| {
            m.speedup = speedup;
        });
        let flight = flight.faults(|f| f.drop = 0.2);
        let (flown, _dir) = flight.fly().await;
        let said = flown.said();
        assert_eq!(flown.ok().len(), 3, "{flavour:?} at {speedup}: {said}");
    }
}

/// The calibration belongs to a vehicle: the simulator's missions (the README's quick start) and
/// an autopilot's (the mock demo) on one state directory keep theirs apart, and the agent says
/// whose it uses (issue 26, item 11: 31 of 50 leg samples were the simulator's exact 1.000).
#[tokio::test(start_paused = true)]
async fn the_simulator_never_writes_into_an_autopilots_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let mut sim = Config::default();
    sim.agent.state_dir = state.clone();
    sim.agent.method = Method::Stay;
    sim.agent.missions = 2;
    let route = demo_plan().route(None).unwrap();
    staygo_agent::simulator::run(&sim, route, &mut Shutdown::never(), |_| {}).await.unwrap();
    let sim_file = state.join("vehicle-sim.calibration.json");
    let sim_calibration: Value = serde_json::from_str(&std::fs::read_to_string(&sim_file).unwrap()).unwrap();
    assert_eq!(sim_calibration["flights"], 2);
    let runs = Flight::new(Flavour::Px4, "").method(Method::Stay).fly_runs(&state, 1).await;
    assert_eq!(runs[0].ok().len(), 1);
    let file = common::autopilot_calibration(&state);
    let name = file.file_name().unwrap().to_str().unwrap().to_string();
    assert_eq!(
        name,
        format!("vehicle-px4-sys1-{:016x}.calibration.json", staygo_agent::mock::airframe::MOCK_BOARD_UID)
    );
    let calibration: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(calibration["flights"], 1, "the autopilot's own flight only: {calibration}");
    let legs = calibration["legs"].as_array().unwrap();
    assert!(
        !legs.is_empty() && legs.iter().all(|r| r.as_f64().unwrap() != 1.0),
        "no simulator's exact 1.000: {legs:?}"
    );
    assert!(runs[0].logs.contains("the flight-time calibration of vehicle px4-sys1-"), "said whose");
    let again: Value = serde_json::from_str(&std::fs::read_to_string(&sim_file).unwrap()).unwrap();
    assert_eq!(again, sim_calibration, "the simulator's untouched");
}

/// A battery that drains four times faster than `[battery] endurance_s` says: the drain is revised
/// in flight from the readings, every flight lands above the reserve, and each flight's drain
/// sample spans that flight only (issue 26, item 6: the first flight landed with 9 %, and a 636 s
/// span for a 158 s flight went into the median).
#[tokio::test(start_paused = true)]
async fn a_battery_draining_faster_than_configured_still_lands_above_the_reserve() {
    let dir = tempfile::tempdir().unwrap();
    let toml = "[agent]\nmissions = 1\n[mavlink]\nstart = \"mission-start\"\n[battery]\nendurance_s = 1200.0\nreserve_pct = 25.0\n";
    let flight = Flight::with_config(Flavour::Px4, toml).method(Method::Stay).mock(|m| {
        m.battery_s = 300.0;
        m.mission_start_after_s = Some(0.5);
        m.mission_start_every_s = Some(20.0);
    });
    let runs = flight.fly_runs(&dir.path().join("state"), 1).await;
    let said = runs[0].said();
    assert_eq!(runs[0].ok().len(), 1, "{said}");
    assert!(said.contains("the battery drains faster than planned"), "{said}");
    let record = &mission_log(&dir.path().join("state"), "stay")[0];
    let flights = record["flights"].as_array().unwrap();
    assert!(flights.len() >= 2, "{record}");
    for f in flights {
        let end = f["battery_end_pct"].as_f64().unwrap();
        assert!(end >= 22.0, "landed with {end} %, below the 25 % reserve (less a reading's steps): {f}");
        let (span, time) = (f["battery_span_s"].as_f64().unwrap(), f["time_s"].as_f64().unwrap());
        assert!(span <= time + 1e-6, "a sample longer than its flight: {f}");
    }
}

/// With `--start mission-start`, a start the battery cannot fly is refused on the ground and the
/// ground station is told why; the agent waits for the next start.
#[tokio::test(start_paused = true)]
async fn a_start_the_battery_cannot_fly_is_refused_and_the_pilot_told_why() {
    let config = "[mavlink]\nstart = \"mission-start\"\n[battery]\nendurance_s = 20\n";
    let flight = Flight::with_config(Flavour::Px4, config)
        .mock(|m| {
            m.battery_s = 600.0;
            m.mission_start_after_s = Some(0.5);
            m.mission_start_every_s = Some(5.0);
        })
        .stop_after(30.0);
    let (flown, _dir) = flight.fly().await;
    assert!(flown.result.is_ok(), "{:?}", flown.result);
    assert!(!flown.track.iter().any(|e| e["event"] == "arm"), "armed with a battery that cannot fly");
    let told: Vec<&str> = flown
        .track
        .iter()
        .filter(|e| e["event"] == "companion_text")
        .filter_map(|e| e["text"].as_str())
        .filter(|t| t.starts_with("staygo: not flying: battery:"))
        .collect();
    assert!(told.len() >= 2, "each start refused, and said: {told:?}\n{}", flown.logs);
}
