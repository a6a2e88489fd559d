//! The command protocol: `COMMAND_LONG`/`COMMAND_INT` sent, resent when unanswered, retried with
//! back-off while temporarily rejected, and judged by the autopilot's `COMMAND_ACK` — or, where an
//! autopilot answers a resend of a command it already obeyed with a failure, by what the vehicle
//! does. Position targets, which have no ACK, are confirmed by their echo.

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, MavCmd, MavMessage, MavResult, MavSeverity, SET_POSITION_TARGET_GLOBAL_INT_DATA,
};
use tokio::time::Instant;

use super::flavour::Order;
use super::{MavlinkVehicle, Telemetry};
use crate::plan::Waypoint;
use crate::vehicle::VehicleError;

impl MavlinkVehicle {
    /// The autopilot's explanation of a refusal: the last STATUSTEXT since `since` that is a
    /// warning or worse. An INFO line ("Arming motors") announces what happens, it explains nothing.
    pub(super) fn refusal_reason(&self, since: Instant) -> Option<String> {
        let t = self.telemetry.borrow();
        t.status_texts
            .iter()
            .rev()
            .take_while(|(at, _, _)| *at >= since)
            .find(|(_, severity, _)| *severity as u8 <= MavSeverity::MAV_SEVERITY_WARNING as u8)
            .map(|(_, _, text)| text.clone())
    }

    /// Sends a command and waits for its COMMAND_ACK (docs/daemon.md#commands-and-acknowledgements): resend with `confirmation`
    /// incremented on silence, wait longer on IN_PROGRESS, back off and retry on
    /// TEMPORARILY_REJECTED, give up on DENIED / UNSUPPORTED / FAILED.
    pub(super) async fn command(
        &mut self,
        step: &'static str,
        command: MavCmd,
        make: impl Fn(u8) -> MavMessage,
    ) -> Result<(), VehicleError> {
        self.command_unless(step, command, make, |_| false).await
    }

    /// [`MavlinkVehicle::command`], for a command whose effect `done` can see: a resend refused,
    /// or unanswered, while `done` holds means the first send was obeyed and its ACK was lost
    /// (ArduCopter answers a resent take-off FAILED once it is climbing; PX4 does not answer it).
    pub(super) async fn command_unless(
        &mut self,
        step: &'static str,
        command: MavCmd,
        make: impl Fn(u8) -> MavMessage,
        done: impl Fn(&Telemetry) -> bool,
    ) -> Result<(), VehicleError> {
        let first_sent = Instant::now();
        let obeyed = |v: &Self, sends: u32| {
            let yes = sends > 1 && done(&v.telemetry.borrow());
            if yes {
                tracing::info!(step, ?command, "no ACK for the first send, but the vehicle is doing it: it was obeyed");
            }
            yes
        };
        let mut acks = self.link.subscribe();
        let ack_wait = Duration::from_secs_f64(self.config.command_timeout_s);
        let retries = self.config.command_retries;
        let (mut sends, mut rejections) = (0u32, 0u32);
        'send: loop {
            self.check()?;
            let confirmation = u8::try_from(sends.min(255)).unwrap_or(u8::MAX);
            self.link.send(&make(confirmation)).await.map_err(|e| VehicleError::Link(format!("{step}: {e}")))?;
            sends += 1;
            let mut deadline = tokio::time::Instant::now() + ack_wait;
            loop {
                let next = tokio::time::timeout_at(deadline, acks.recv()).await;
                let (header, msg) = match next {
                    Ok(Ok(m)) => m,
                    Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => continue,
                    Ok(Err(tokio::sync::broadcast::error::RecvError::Closed)) => {
                        return Err(VehicleError::Link("link closed".into()));
                    }
                    Err(_) if sends <= retries => {
                        tracing::debug!(step, ?command, attempt = sends, "no COMMAND_ACK; resending");
                        continue 'send;
                    }
                    Err(_) => {
                        if obeyed(self, sends) {
                            return Ok(());
                        }
                        let hint = self.signing_hint().map(|h| format!(" ({h})")).unwrap_or_default();
                        return Err(VehicleError::Refused {
                            step,
                            why: format!("no COMMAND_ACK for {command:?} after {sends} tries{hint}"),
                        });
                    }
                };
                let MavMessage::COMMAND_ACK(ack) = msg else { continue };
                if ack.command != command || header.system_id != u32::from(self.autopilot.0) {
                    continue;
                }
                match ack.result {
                    MavResult::MAV_RESULT_ACCEPTED => return Ok(()),
                    MavResult::MAV_RESULT_IN_PROGRESS => deadline = tokio::time::Instant::now() + 10 * ack_wait,
                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED if rejections < retries => {
                        rejections += 1;
                        let backoff = ack_wait.mul_f64(f64::from(1u32 << rejections.min(5)) / 2.0);
                        tracing::info!(step, ?command, ?backoff, "temporarily rejected; retrying");
                        tokio::time::sleep(backoff).await;
                        sends = 0;
                        continue 'send;
                    }
                    _ if obeyed(self, sends) => return Ok(()),
                    result => {
                        let reason = match self.refusal_reason(first_sent) {
                            Some(text) => format!(" ({text})"),
                            None => {
                                self.flavour.steps().silent_refusal().map(|s| format!(" ({s})")).unwrap_or_default()
                            }
                        };
                        return Err(VehicleError::Refused { step, why: format!("{command:?}: {result:?}{reason}") });
                    }
                }
            }
        }
    }

    /// `MAV_CMD_DO_CHANGE_SPEED` to the cruise speed currently set: ground speed (param 1 = 1),
    /// throttle unchanged (-1). Both autopilots apply it to the target being flown to at once.
    pub(super) async fn send_cruise_speed(&mut self, step: &'static str) -> Result<(), VehicleError> {
        let u = self.flavour.unused();
        let v = self.flight.with_cruise_speed(self.speed).cruise_speed as f32;
        self.command_long(step, MavCmd::MAV_CMD_DO_CHANGE_SPEED, [1.0, v, -1.0, u, u, u, u]).await
    }

    pub(super) async fn command_long(
        &mut self,
        step: &'static str,
        command: MavCmd,
        p: [f32; 7],
    ) -> Result<(), VehicleError> {
        let (target_system, target_component) = self.autopilot;
        self.command(step, command, |confirmation| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p[0],
                param2: p[1],
                param3: p[2],
                param4: p[3],
                param5: p[4],
                param6: p[5],
                param7: p[6],
                command,
                target_system,
                target_component,
                confirmation,
            })
        })
        .await
    }

    pub(super) async fn set_mode(&mut self, step: &'static str, custom: u32) -> Result<(), VehicleError> {
        self.expect_mode(custom);
        let params = self.flavour.steps().set_mode_params(custom);
        self.command_long(step, MavCmd::MAV_CMD_DO_SET_MODE, params).await
    }

    /// From now on `custom` is no takeover.
    pub(super) fn expect_mode(&mut self, custom: u32) {
        if !self.expected_modes.contains(&custom) {
            self.expected_modes.push(custom);
        }
    }

    /// Carries out one of the flavour's orders.
    pub(super) async fn obey(&mut self, order: Order) -> Result<(), VehicleError> {
        match order {
            Order::SetMode { step, mode } => self.set_mode(step, mode).await,
            Order::Command { step, command, params, enters } => {
                if let Some(mode) = enters {
                    self.expect_mode(mode);
                }
                self.command_long(step, command, params).await
            }
        }
    }

    /// Sends a position target, which has no ACK, until the autopilot echoes it back (resending
    /// up to `command_retries` times if it is lost).
    pub(super) async fn send_until_echoed(
        &mut self,
        target: &Waypoint,
        position_target: SET_POSITION_TARGET_GLOBAL_INT_DATA,
    ) -> Result<(), VehicleError> {
        let msg = MavMessage::SET_POSITION_TARGET_GLOBAL_INT(position_target);
        for _ in 0..=self.config.command_retries {
            let sent = Instant::now();
            self.link.send(&msg).await.map_err(|e| VehicleError::Link(format!("goto: {e}")))?;
            // The echo comes with the next streamed POSITION_TARGET_GLOBAL_INT, requested at half the
            // telemetry rate: wait for three of them at least, whatever the command time-out.
            let stream_period = 2.0 / self.config.telemetry_hz;
            let wait = Duration::from_secs_f64(self.config.command_timeout_s.max(3.0 * stream_period));
            let echoed = |t: &Telemetry| {
                t.target_echo.is_some_and(|e| {
                    e.at > sent && (e.lat() - target.lat).abs() < 2e-7 && (e.lon() - target.lon).abs() < 2e-7
                })
            };
            match self.wait_until_wall("goto", wait, echoed).await {
                Ok(()) => return Ok(()),
                Err(VehicleError::Timeout { .. }) => continue,
                Err(e) => return Err(e),
            }
        }
        Err(VehicleError::Refused { step: "goto", why: "position target not echoed: is the vehicle in GUIDED?".into() })
    }
}
