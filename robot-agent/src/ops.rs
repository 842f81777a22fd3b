//! The agent's admin port ([`grasp_ops`]): `/metrics` (attempts by outcome, cycle and plan
//! times, faults by device, plus the process metrics), `/live`, and `/ready`, which is 200
//! only while the agent is picking (503 with the reason while it starts, recovers from a
//! fault, or once it has stopped).

use std::sync::Mutex;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// How an attempt ended, as a label.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct OutcomeLabels {
    outcome: String,
}

/// The device that faulted, as a label.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DeviceLabels {
    device: String,
}

/// What the loop is doing, for `/ready`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Phase {
    /// Connecting to the devices.
    Starting,
    /// Picking: ready.
    Picking,
    /// Recovering from a fault.
    Recovering,
    /// The loop ended, and why.
    Stopped(String),
}

/// The agent's metrics and phase, shared with its admin port.
#[derive(Debug)]
pub struct AgentStatus {
    registry: Registry,
    attempts: Family<OutcomeLabels, Counter>,
    faults: Family<DeviceLabels, Counter>,
    cycle_seconds: Histogram,
    plan_seconds: Histogram,
    phase: Mutex<Phase>,
}

/// The outcomes an attempt is counted under (present from the start).
pub const OUTCOMES: &[&str] = &["success", "failed", "fault"];
/// The devices a fault is counted under (present from the start).
pub const DEVICES: &[&str] = &["robot", "gripper", "cameras"];

impl Default for AgentStatus {
    fn default() -> Self {
        Self::new()
    }
}

impl AgentStatus {
    /// Every metric registered, at zero; the phase [`Phase::Starting`].
    #[must_use]
    pub fn new() -> Self {
        let mut registry = Registry::default();
        let attempts = Family::<OutcomeLabels, Counter>::default();
        registry.register(
            "grasp_agent_attempts",
            "Pick attempts, by outcome (success: the part delivered; failed; fault: a device fault, recovered)",
            attempts.clone(),
        );
        for outcome in OUTCOMES {
            drop(attempts.get_or_create(&OutcomeLabels {
                outcome: (*outcome).to_owned(),
            }));
        }
        let faults = Family::<DeviceLabels, Counter>::default();
        registry.register(
            "grasp_agent_faults",
            "Device faults during picks, by device",
            faults.clone(),
        );
        for device in DEVICES {
            drop(faults.get_or_create(&DeviceLabels {
                device: (*device).to_owned(),
            }));
        }
        let cycle_seconds = Histogram::new(exponential_buckets(0.25, 2.0, 10));
        registry.register(
            "grasp_agent_cycle_seconds",
            "Time from the capture a pick started with to its part delivered (failed attempts between included)",
            cycle_seconds.clone(),
        );
        let plan_seconds = Histogram::new(exponential_buckets(0.01, 2.0, 12));
        registry.register(
            "grasp_agent_plan_seconds",
            "Time from sending a plan request until the arm could move (the first reachable grasp when streaming)",
            plan_seconds.clone(),
        );
        registry.register_collector(Box::new(grasp_ops::ProcessCollector));
        Self {
            registry,
            attempts,
            faults,
            cycle_seconds,
            plan_seconds,
            phase: Mutex::new(Phase::Starting),
        }
    }

    /// Counts an attempt ending with `outcome` (one of [`OUTCOMES`]).
    pub fn attempt(&self, outcome: &str) {
        self.attempts
            .get_or_create(&OutcomeLabels {
                outcome: outcome.to_owned(),
            })
            .inc();
    }

    /// Counts a fault of `device` (one of [`DEVICES`]).
    pub fn fault(&self, device: &str) {
        self.faults
            .get_or_create(&DeviceLabels {
                device: device.to_owned(),
            })
            .inc();
    }

    /// Records a delivered pick's cycle time.
    pub fn cycle(&self, seconds: f64) {
        self.cycle_seconds.observe(seconds);
    }

    /// Records a plan's time.
    pub fn plan(&self, seconds: f64) {
        self.plan_seconds.observe(seconds);
    }

    /// Sets the phase.
    pub fn set_phase(&self, phase: Phase) {
        *self
            .phase
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = phase;
    }

    /// The phase.
    #[must_use]
    pub fn phase(&self) -> Phase {
        self.phase
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

impl grasp_ops::Admin for AgentStatus {
    fn exposition(&self) -> String {
        grasp_ops::encode(&self.registry)
    }

    fn ready(&self) -> Result<(), String> {
        match self.phase() {
            Phase::Picking => Ok(()),
            Phase::Starting => Err("starting".into()),
            Phase::Recovering => Err("recovering from a fault".into()),
            Phase::Stopped(why) => Err(format!("stopped: {why}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use grasp_ops::Admin as _;

    #[test]
    fn every_series_is_there_from_the_start_and_ready_follows_the_phase() {
        let status = AgentStatus::new();
        let text = status.exposition();
        for outcome in OUTCOMES {
            assert!(
                text.contains(&format!(
                    "grasp_agent_attempts_total{{outcome=\"{outcome}\"}} 0"
                )),
                "{text}"
            );
        }
        for device in DEVICES {
            assert!(
                text.contains(&format!(
                    "grasp_agent_faults_total{{device=\"{device}\"}} 0"
                )),
                "{text}"
            );
        }
        assert!(text.contains("grasp_agent_cycle_seconds_count 0"), "{text}");
        assert_eq!(status.ready(), Err("starting".into()));
        status.set_phase(Phase::Picking);
        assert_eq!(status.ready(), Ok(()));
        status.attempt("success");
        status.cycle(3.5);
        let text = status.exposition();
        assert!(text.contains("grasp_agent_attempts_total{outcome=\"success\"} 1"));
        assert!(text.contains("grasp_agent_cycle_seconds_count 1"));
        status.set_phase(Phase::Stopped("BinEmpty".into()));
        assert_eq!(status.ready(), Err("stopped: BinEmpty".into()));
    }
}
