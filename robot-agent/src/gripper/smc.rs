//! The SMC LEHF electric jaw on a JXC/LECP6 controller, driven by step data over the robot's
//! digital I/O through RMI (`FRC_WriteDOUT` / `FRC_ReadDIN`), as the paper's cell drives it.
//!
//! The controller stores up to 64 steps (set up with SMC's software): a *positioning* step
//! moves the fingers to an opening; a *pushing* step closes them toward the end of its range
//! and stops on a part with the step's force. Robot outputs wired to the controller's IN0–IN5
//! select a step (IN0 the least significant bit), a rising edge on DRIVE starts it, BUSY is on
//! while it runs, and INP says "in position" after a positioning step or "pushing done" after
//! a pushing one; a pushing step that met nothing ends with INP off. SVON and SETUP (return to
//! origin), when wired, are switched at activation.
//!
//! The cell description repeats the step table ([`SmcConfig`]) so that the driver picks the
//! step for each move: closing is the pushing step, opening the narrowest positioning step at
//! least as wide as asked. The fingers' position is not reported over parallel I/O: a state's
//! width is the step's.
//!
//! [`SmcIoSim`] is the same controller behind the RMI simulator's digital I/O
//! ([`crate::rmi::sim::IoDevice`]), its fingers in the physics cell.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::time::Instant;

use super::robotiq::ObjectStatus;
use super::sim::JawPhysics;
use super::{GripperError, GripperState, JawMove};
use crate::cell::CellError;
use crate::rmi::RmiDriver;

/// The most steps a JXC/LECP6 controller stores.
pub const MAX_STEPS: usize = 64;
/// How often BUSY and INP are polled while waiting.
const POLL_INTERVAL: Duration = Duration::from_millis(10);
/// How long DRIVE is held waiting for BUSY to come on; a move shorter than this may finish
/// before BUSY is seen, and INP then tells how it ended.
const DRIVE_ACK: Duration = Duration::from_millis(100);

/// One stored step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmcStep {
    /// The step number, 0–63.
    pub number: u8,
    /// Positioning: the opening it moves to; pushing: the end of its range (the fingers
    /// close toward it), metres.
    pub width_m: f64,
    /// A pushing step (a grip).
    #[serde(default)]
    pub pushing: bool,
    /// Finger speed, metres per second.
    pub speed_m_s: f64,
    /// Pushing force, newtons (pushing steps).
    #[serde(default)]
    pub force_n: f64,
}

/// The jaw's wiring to the robot and its stored steps (`[gripper.smc]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmcConfig {
    /// Robot digital outputs wired to IN0–IN5.
    pub step_outputs: [u16; 6],
    /// Robot digital output wired to DRIVE.
    pub drive_output: u16,
    /// Robot digital output wired to SVON, if any (switched on at activation).
    #[serde(default)]
    pub servo_on_output: Option<u16>,
    /// Robot digital output wired to SETUP, if any (pulsed at activation: return to origin).
    #[serde(default)]
    pub setup_output: Option<u16>,
    /// Robot digital input wired to BUSY.
    pub busy_input: u16,
    /// Robot digital input wired to INP.
    pub inp_input: u16,
    /// The steps stored in the controller.
    pub steps: Vec<SmcStep>,
}

impl SmcConfig {
    /// Checks the table and the wiring; errors name the field (`gripper.smc.…`).
    pub fn validate(&self) -> Result<(), CellError> {
        let bad = |field: String, value: String, expected: &str| CellError::Field {
            field,
            value,
            expected: expected.to_owned(),
        };
        if self.steps.is_empty() || self.steps.len() > MAX_STEPS {
            return Err(bad(
                "gripper.smc.steps".into(),
                format!("{} steps", self.steps.len()),
                "1 to 64 steps",
            ));
        }
        for (k, s) in self.steps.iter().enumerate() {
            let field = |name: &str| format!("gripper.smc.steps[{k}].{name}");
            if usize::from(s.number) >= MAX_STEPS {
                return Err(bad(field("number"), s.number.to_string(), "0 to 63"));
            }
            if self.steps[..k].iter().any(|o| o.number == s.number) {
                return Err(bad(
                    field("number"),
                    s.number.to_string(),
                    "a step number used once",
                ));
            }
            if !(s.width_m.is_finite() && (0.0..=0.5).contains(&s.width_m)) {
                return Err(bad(
                    field("width_m"),
                    s.width_m.to_string(),
                    "0 to 0.5 metres",
                ));
            }
            if !(s.speed_m_s.is_finite() && s.speed_m_s > 0.0 && s.speed_m_s <= 1.0) {
                return Err(bad(
                    field("speed_m_s"),
                    s.speed_m_s.to_string(),
                    "above 0, at most 1 m/s",
                ));
            }
            let force_ok = if s.pushing {
                s.force_n.is_finite() && s.force_n > 0.0 && s.force_n <= 1000.0
            } else {
                s.force_n == 0.0
            };
            if !force_ok {
                return Err(bad(
                    field("force_n"),
                    s.force_n.to_string(),
                    "above 0, at most 1000 N on a pushing step; absent on a positioning step",
                ));
            }
        }
        if !self.steps.iter().any(|s| s.pushing) {
            return Err(bad(
                "gripper.smc.steps".into(),
                "no pushing step".into(),
                "a pushing step (the grip)",
            ));
        }
        if !self.steps.iter().any(|s| !s.pushing) {
            return Err(bad(
                "gripper.smc.steps".into(),
                "no positioning step".into(),
                "a positioning step (an opening)",
            ));
        }
        let mut outputs: Vec<(String, u16)> = self
            .step_outputs
            .iter()
            .enumerate()
            .map(|(k, p)| (format!("gripper.smc.step_outputs[{k}]"), *p))
            .collect();
        outputs.push(("gripper.smc.drive_output".into(), self.drive_output));
        outputs.extend(
            self.servo_on_output
                .map(|p| ("gripper.smc.servo_on_output".into(), p)),
        );
        outputs.extend(
            self.setup_output
                .map(|p| ("gripper.smc.setup_output".into(), p)),
        );
        let inputs = [
            ("gripper.smc.busy_input".to_owned(), self.busy_input),
            ("gripper.smc.inp_input".to_owned(), self.inp_input),
        ];
        for list in [&outputs[..], &inputs[..]] {
            for (k, (field, port)) in list.iter().enumerate() {
                if *port == 0 {
                    return Err(bad(field.clone(), "0".into(), "a port number from 1"));
                }
                if list[..k].iter().any(|(_, p)| p == port) {
                    return Err(bad(field.clone(), port.to_string(), "a port wired once"));
                }
            }
        }
        Ok(())
    }

    /// The widest opening of a positioning step, metres.
    #[must_use]
    pub fn max_width_m(&self) -> f64 {
        self.steps
            .iter()
            .filter(|s| !s.pushing)
            .map(|s| s.width_m)
            .fold(0.0, f64::max)
    }

    /// The step for a move to `width_m`: a close (to at most a pushing step's end) is the
    /// pushing step whose force is nearest `force_n`; an opening is the narrowest positioning
    /// step at least that wide (the widest when none is).
    #[must_use]
    pub fn step_for(&self, width_m: f64, force_n: f64) -> Option<&SmcStep> {
        let positioning = || self.steps.iter().filter(|s| !s.pushing);
        let pushing = || self.steps.iter().filter(|s| s.pushing);
        let grip_end = pushing().map(|s| s.width_m).fold(0.0, f64::max);
        if width_m <= grip_end + 1e-9 {
            return pushing().min_by(|a, b| {
                (a.force_n - force_n)
                    .abs()
                    .total_cmp(&(b.force_n - force_n).abs())
            });
        }
        positioning()
            .filter(|s| s.width_m >= width_m - 1e-9)
            .min_by(|a, b| a.width_m.total_cmp(&b.width_m))
            .or_else(|| positioning().max_by(|a, b| a.width_m.total_cmp(&b.width_m)))
    }

    /// The step that `outputs` (IN0–IN5) select.
    fn step_numbered(&self, number: u8) -> Option<&SmcStep> {
        self.steps.iter().find(|s| s.number == number)
    }
}

/// The SMC jaw, commanded through the robot's RMI session (which the pick loop owns and
/// lends to each call).
#[derive(Debug, Clone)]
pub struct SmcJaw {
    config: SmcConfig,
    /// The step last driven.
    last: Option<SmcStep>,
}

impl SmcJaw {
    /// The jaw described by `config` (validated with the cell description).
    #[must_use]
    pub fn new(config: SmcConfig) -> Self {
        Self { config, last: None }
    }

    /// The widest opening, metres.
    #[must_use]
    pub fn max_width_m(&self) -> f64 {
        self.config.max_width_m()
    }

    /// Clears the step outputs and DRIVE, switches SVON on and pulses SETUP (waiting for the
    /// return to origin) where wired.
    pub async fn activate(
        &mut self,
        robot: &mut RmiDriver,
        timeout: Duration,
    ) -> Result<(), GripperError> {
        const OPERATION: &str = "activating the SMC jaw";
        let deadline = crate::deadline_after(timeout);
        let c = &self.config;
        for port in c.step_outputs.iter().chain([&c.drive_output]) {
            write(robot, *port, false, OPERATION, timeout).await?;
        }
        if let Some(port) = c.servo_on_output {
            write(robot, port, true, OPERATION, timeout).await?;
        }
        if let Some(port) = c.setup_output {
            write(robot, port, true, OPERATION, timeout).await?;
            wait_input(
                robot,
                c.busy_input,
                true,
                Instant::now() + DRIVE_ACK,
                OPERATION,
                timeout,
            )
            .await
            .ok();
            let done = wait_input(robot, c.busy_input, false, deadline, OPERATION, timeout).await;
            write(robot, port, false, OPERATION, timeout).await?;
            done?;
        }
        self.last = None;
        Ok(())
    }

    /// Drives the step for `jaw_move` and waits until BUSY goes off: a positioning step ends
    /// at its opening, a pushing step on a part (INP on: held) or at the end of its range.
    pub async fn move_jaws(
        &mut self,
        robot: &mut RmiDriver,
        jaw_move: JawMove,
        timeout: Duration,
    ) -> Result<GripperState, GripperError> {
        const OPERATION: &str = "moving the SMC jaw";
        if !(jaw_move.width_m.is_finite() && jaw_move.width_m >= 0.0) {
            return Err(GripperError::InvalidArgument {
                field: "width_m",
                value: jaw_move.width_m,
                expected: format!("0 to {} m", self.max_width_m()),
            });
        }
        let deadline = crate::deadline_after(timeout);
        let step = *self
            .config
            .step_for(jaw_move.width_m, jaw_move.force_n)
            .ok_or(GripperError::Unexpected {
                operation: OPERATION,
                response: "no step in the table".into(),
            })?;
        let c = &self.config;
        for (bit, port) in c.step_outputs.iter().enumerate() {
            write(
                robot,
                *port,
                step.number >> bit & 1 == 1,
                OPERATION,
                timeout,
            )
            .await?;
        }
        write(robot, c.drive_output, true, OPERATION, timeout).await?;
        let ack = (Instant::now() + DRIVE_ACK).min(deadline);
        let acknowledged = wait_input(robot, c.busy_input, true, ack, OPERATION, timeout).await;
        write(robot, c.drive_output, false, OPERATION, timeout).await?;
        if let Err(e) = acknowledged
            && !matches!(e, GripperError::Timeout { .. })
        {
            return Err(e);
        }
        wait_input(robot, c.busy_input, false, deadline, OPERATION, timeout).await?;
        self.last = Some(step);
        self.state(robot, timeout).await
    }

    /// BUSY and INP, read as a state of the step last driven.
    pub async fn state(
        &mut self,
        robot: &mut RmiDriver,
        timeout: Duration,
    ) -> Result<GripperState, GripperError> {
        const OPERATION: &str = "reading the SMC jaw";
        let busy = read(robot, self.config.busy_input, OPERATION, timeout).await?;
        let inp = read(robot, self.config.inp_input, OPERATION, timeout).await?;
        let (width_m, object) = match self.last {
            _ if busy => (f64::NAN, ObjectStatus::Moving),
            None => (f64::NAN, ObjectStatus::AtPosition),
            Some(step) => (step.width_m, state_of(&step, inp)),
        };
        Ok(GripperState {
            active: true,
            width_m,
            object,
            fault: 0,
        })
    }
}

/// How a finished step reads with INP.
fn state_of(step: &SmcStep, inp: bool) -> ObjectStatus {
    match (step.pushing, inp) {
        (true, true) => ObjectStatus::HeldClosing,
        // Pushed to the end of the range: nothing between the fingers.
        (true, false) | (false, _) => ObjectStatus::AtPosition,
    }
}

async fn write(
    robot: &mut RmiDriver,
    port: u16,
    on: bool,
    operation: &'static str,
    timeout: Duration,
) -> Result<(), GripperError> {
    robot
        .write_dout(port, on, timeout)
        .await
        .map_err(|source| GripperError::RobotIo { operation, source })
}

async fn read(
    robot: &mut RmiDriver,
    port: u16,
    operation: &'static str,
    timeout: Duration,
) -> Result<bool, GripperError> {
    robot
        .read_din(port, timeout)
        .await
        .map_err(|source| GripperError::RobotIo { operation, source })
}

/// Polls input `port` until it reads `on`, or `deadline` (then [`GripperError::Timeout`]).
async fn wait_input(
    robot: &mut RmiDriver,
    port: u16,
    on: bool,
    deadline: Instant,
    operation: &'static str,
    timeout: Duration,
) -> Result<(), GripperError> {
    loop {
        if read(robot, port, operation, timeout).await? == on {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(GripperError::Timeout { operation, timeout });
        }
        tokio::time::sleep(POLL_INTERVAL).await;
    }
}

/// A JXC/LECP6 controller and its jaw behind the simulated robot's digital I/O: a rising edge
/// on DRIVE latches the step IN0–IN5 select; BUSY is on for the step's travel at its speed
/// (scaled by the time scale); the fingers move in the physics cell, and INP is on after a
/// positioning step, or after a pushing step that stopped on a part. SETUP returns the fingers
/// to the widest opening. A step number not in the table does nothing (BUSY stays off).
pub struct SmcIoSim {
    config: SmcConfig,
    time_scale: f64,
    physics: Arc<dyn JawPhysics>,
    state: Mutex<SimState>,
}

#[derive(Debug, Default)]
struct SimState {
    outputs: std::collections::BTreeMap<u16, bool>,
    width_m: f64,
    busy_until: Option<Instant>,
    /// Whether the last step driven was a pushing one; `None` before the first.
    pushing: Option<bool>,
}

impl SmcIoSim {
    /// The controller with `config`'s steps, motions taking `time_scale` wall seconds per
    /// simulated second, the fingers in `physics`.
    #[must_use]
    pub fn new(config: SmcConfig, time_scale: f64, physics: Arc<dyn JawPhysics>) -> Self {
        let width_m = config.max_width_m();
        Self {
            config,
            time_scale,
            physics,
            state: Mutex::new(SimState {
                width_m,
                ..SimState::default()
            }),
        }
    }

    fn start(&self, s: &mut SimState, step: SmcStep, now: Instant) {
        let held = self
            .physics
            .move_jaws(step.width_m, step.speed_m_s, step.force_n.max(1.0));
        let end_m = held.unwrap_or(step.width_m);
        let travel_s = (s.width_m - end_m).abs() / step.speed_m_s;
        s.busy_until = Some(now + Duration::from_secs_f64(travel_s * self.time_scale));
        s.width_m = end_m;
        s.pushing = Some(step.pushing);
    }
}

impl crate::rmi::sim::IoDevice for SmcIoSim {
    fn output(&self, port: u16, on: bool, now: Instant) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let was = s.outputs.insert(port, on).unwrap_or(false);
        let rising = on && !was;
        if rising && port == self.config.drive_output {
            let number = self
                .config
                .step_outputs
                .iter()
                .enumerate()
                .map(|(bit, p)| u8::from(s.outputs.get(p).copied().unwrap_or(false)) << bit)
                .sum::<u8>();
            if let Some(step) = self.config.step_numbered(number).copied() {
                self.start(&mut s, step, now);
            }
        } else if rising && Some(port) == self.config.setup_output {
            let origin = SmcStep {
                number: 0,
                width_m: self.config.max_width_m(),
                pushing: false,
                speed_m_s: self
                    .config
                    .steps
                    .iter()
                    .map(|s| s.speed_m_s)
                    .fold(f64::INFINITY, f64::min),
                force_n: 0.0,
            };
            self.start(&mut s, origin, now);
        }
    }

    fn input(&self, port: u16, now: Instant) -> Option<bool> {
        let s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let busy = s.busy_until.is_some_and(|t| now < t);
        if port == self.config.busy_input {
            Some(busy)
        } else if port == self.config.inp_input {
            // In position after a positioning step; after a pushing step, on while the
            // fingers hold a part (one that slipped out lets them close on: INP goes off).
            Some(match s.pushing {
                _ if busy => false,
                None => false,
                Some(false) => true,
                Some(true) => self.physics.holds(),
            })
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> SmcConfig {
        SmcConfig {
            step_outputs: [101, 102, 103, 104, 105, 106],
            drive_output: 107,
            servo_on_output: Some(108),
            setup_output: Some(109),
            busy_input: 101,
            inp_input: 102,
            steps: vec![
                SmcStep {
                    number: 0,
                    width_m: 0.032,
                    pushing: false,
                    speed_m_s: 0.05,
                    force_n: 0.0,
                },
                SmcStep {
                    number: 1,
                    width_m: 0.022,
                    pushing: false,
                    speed_m_s: 0.05,
                    force_n: 0.0,
                },
                SmcStep {
                    number: 2,
                    width_m: 0.0,
                    pushing: true,
                    speed_m_s: 0.02,
                    force_n: 30.0,
                },
            ],
        }
    }

    #[test]
    fn steps_are_chosen_by_width_and_force() {
        let t = table();
        assert!(t.validate().is_ok());
        assert!((t.max_width_m() - 0.032).abs() < 1e-12);
        assert_eq!(t.step_for(0.0, 28.0).map(|s| s.number), Some(2));
        assert_eq!(t.step_for(0.021, 28.0).map(|s| s.number), Some(1));
        assert_eq!(t.step_for(0.025, 28.0).map(|s| s.number), Some(0));
        // Wider than any: the widest.
        assert_eq!(t.step_for(0.05, 28.0).map(|s| s.number), Some(0));
        assert_eq!(state_of(&t.steps[2], true), ObjectStatus::HeldClosing);
        assert_eq!(state_of(&t.steps[2], false), ObjectStatus::AtPosition);
    }

    #[test]
    fn a_bad_table_or_wiring_names_the_field() {
        let field = |t: SmcConfig| match t.validate() {
            Err(CellError::Field { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut t = table();
        t.steps[1].number = 0;
        assert_eq!(field(t), "gripper.smc.steps[1].number");
        let mut t = table();
        t.steps[2].pushing = false;
        assert_eq!(field(t), "gripper.smc.steps[2].force_n");
        let mut t = table();
        t.steps.retain(|s| !s.pushing);
        assert_eq!(field(t), "gripper.smc.steps");
        let mut t = table();
        t.drive_output = 103;
        assert_eq!(field(t), "gripper.smc.drive_output");
        let mut t = table();
        t.inp_input = 101;
        assert_eq!(field(t), "gripper.smc.inp_input");
        let mut t = table();
        t.steps[0].speed_m_s = f64::NAN;
        assert_eq!(field(t), "gripper.smc.steps[0].speed_m_s");
    }

    /// A part of a fixed width between the fingers, or none.
    struct Part(Option<f64>);

    impl JawPhysics for Part {
        fn move_jaws(&self, width_m: f64, _speed_m_s: f64, _force_n: f64) -> Option<f64> {
            self.0.filter(|w| *w > width_m)
        }
        fn holds(&self) -> bool {
            self.0.is_some()
        }
    }

    fn drive(sim: &SmcIoSim, number: u8, now: Instant) {
        use crate::rmi::sim::IoDevice as _;
        for (bit, port) in sim.config.step_outputs.iter().enumerate() {
            sim.output(*port, number >> bit & 1 == 1, now);
        }
        sim.output(sim.config.drive_output, true, now);
        sim.output(sim.config.drive_output, false, now);
    }

    #[test]
    fn the_simulated_controller_runs_the_selected_step_for_its_travel_time() {
        use crate::rmi::sim::IoDevice as _;
        let t0 = Instant::now();
        let io = |sim: &SmcIoSim, port: u16, at_s: f64| {
            sim.input(port, t0 + Duration::from_secs_f64(at_s))
        };
        // A 20 mm part, real speed: the grip closes 32 → 20 mm at 20 mm/s, 0.6 s.
        let sim = SmcIoSim::new(table(), 1.0, Arc::new(Part(Some(0.020))));
        assert_eq!(io(&sim, 102, 0.0), Some(false), "no step driven yet");
        drive(&sim, 2, t0);
        assert_eq!(io(&sim, 101, 0.4), Some(true), "BUSY while closing");
        assert_eq!(io(&sim, 102, 0.4), Some(false));
        assert_eq!(io(&sim, 101, 0.7), Some(false));
        assert_eq!(io(&sim, 102, 0.7), Some(true), "pushing done on the part");
        assert_eq!(
            io(&sim, 200, 0.7),
            None,
            "other inputs are the controller's"
        );
        // Nothing between the fingers: the grip ends with INP off.
        let sim = SmcIoSim::new(table(), 0.0, Arc::new(Part(None)));
        drive(&sim, 2, t0);
        assert_eq!(
            (io(&sim, 101, 0.0), io(&sim, 102, 0.0)),
            (Some(false), Some(false))
        );
        // A positioning step ends in position; a step number not stored does nothing.
        drive(&sim, 1, t0);
        assert_eq!(io(&sim, 102, 0.0), Some(true));
        drive(&sim, 5, t0);
        assert_eq!(
            (io(&sim, 101, 0.0), io(&sim, 102, 0.0)),
            (Some(false), Some(true))
        );
    }
}
