//! The daemon in-process: `daemon::run` flies the 3×3 demo plan against `mock::run` over the
//! in-process `memory:` transport, both on one tokio runtime with its clock paused — a mission of
//! minutes of flight takes milliseconds, and every timing is exact. The payload is a test double
//! whose processing and action take tokio time. `tests/daemon_mock.rs` flies the real binaries
//! over UDP.

mod common;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::time::Duration;

use serde_json::Value;
use staygo_agent::config::Config;
use staygo_agent::decision::Method;
use staygo_agent::mission::MissionReport;
use staygo_agent::mock::{self, MockConfig, Track, TrackBuffer};
use staygo_agent::payload::{Capture, Payload, PayloadError};
use staygo_agent::plan::{PlanFile, Waypoint};
use staygo_agent::shutdown::Shutdown;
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

/// Processing finds an event at the points named, after [`PROCESS_S`].
struct TestPayload {
    events: Vec<usize>,
}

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
        Box::pin(async move {
            tokio::time::sleep(Duration::from_secs_f64(PROCESS_S)).await;
            Ok(event)
        })
    }

    async fn act(&mut self, _: usize, _: &Waypoint) -> Result<(), PayloadError> {
        tokio::time::sleep(Duration::from_secs_f64(ACT_S)).await;
        Ok(())
    }
}

fn mock_config(name: &str, flavour: Flavour, track: &TrackBuffer) -> MockConfig {
    MockConfig { track: Track::Memory(track.clone()), ..MockConfig::new(flavour, &format!("memory:{name}")) }
}

#[tokio::test(start_paused = true)]
async fn a_go_mission_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let track = TrackBuffer::default();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let mock = tokio::spawn(mock::run(mock_config("go", Flavour::ArduPilot, &track), |_| {}, async {
        let _ = stop_rx.await;
    }));
    tokio::task::yield_now().await;
    let mut config = Config::default();
    config.mavlink.connect = "memory:go".into();
    config.agent.method = Method::Go;
    config.agent.state_dir = dir.path().join("state");
    let mut reports: Vec<MissionReport> = Vec::new();
    let started = std::time::Instant::now();
    let virt = tokio::time::Instant::now();
    staygo_agent::daemon::run(
        &config,
        &demo_plan_path(),
        &demo_plan(),
        TestPayload { events: vec![4] },
        &mut Shutdown::never(),
        |r| reports.push(r.clone()),
    )
    .await
    .unwrap();
    eprintln!("real {:?}, virtual {:?}", started.elapsed(), virt.elapsed());
    let _ = stop_tx.send(());
    mock.await.unwrap().unwrap();
    assert_eq!(reports.len(), 1);
    let flown: Vec<Value> = track.lines();
    assert!(flown.iter().any(|e| e["event"] == "disarm"));
}
