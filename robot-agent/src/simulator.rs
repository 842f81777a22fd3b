//! What the device simulators share: the error of a simulator that cannot start, loading
//! its configuration (defaults, then a TOML file), and the signal that stops a simulator
//! binary.

use std::net::SocketAddr;
use std::path::Path;

/// The longest simulated duration a simulator accepts, seconds (an `FRC_WaitTime`, an idle
/// timeout, an activation): about 11.6 days, so that scaled durations stay far inside the
/// clock's range.
pub const MAX_DURATION_S: f64 = 1e6;

/// The largest time scale a simulator accepts (wall seconds per simulated second).
pub const MAX_TIME_SCALE: f64 = 1e3;

/// The slowest speed limit a simulator accepts, in its unit per second (°/s, m/s): slower
/// ones would make motions outlast [`MAX_DURATION_S`] many times over.
pub const MIN_SPEED_LIMIT: f64 = 1e-3;

/// Why a simulator cannot start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A port could not be bound.
    #[error("binding {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The socket error.
        source: std::io::Error,
    },
    /// A configuration value is out of range.
    #[error("{field} = {value} is invalid: expected {expected}")]
    Config {
        /// The field, as the configuration file names it.
        field: &'static str,
        /// Its value.
        value: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// The configuration file cannot be read or parsed.
    #[error("configuration file {path}: {detail}")]
    File {
        /// The file.
        path: String,
        /// Why.
        detail: String,
    },
}

/// The defaults overlaid with the TOML file at `path`, when there is one (unknown fields are
/// refused by the configuration types).
pub fn load_config<T: serde::de::DeserializeOwned + Default>(
    path: Option<&Path>,
) -> Result<T, SimError> {
    let Some(path) = path else {
        return Ok(T::default());
    };
    let file_error = |detail: String| SimError::File {
        path: path.display().to_string(),
        detail,
    };
    let text = std::fs::read_to_string(path).map_err(|e| file_error(e.to_string()))?;
    toml::from_str(&text).map_err(|e| file_error(e.to_string()))
}

/// Resolves on Ctrl-C or, on Unix, SIGTERM: how the simulator binaries stop.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut terminate =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(signal) => signal,
                Err(error) => {
                    tracing::warn!(%error, "SIGTERM handler unavailable; Ctrl-C only");
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = terminate.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gripper::sim::GripperSimConfig;
    use crate::rmi::sim::RmiSimConfig;

    #[test]
    fn the_default_configurations_round_trip_through_toml() {
        let rmi = RmiSimConfig::default();
        let text = toml::to_string(&rmi).unwrap();
        assert_eq!(toml::from_str::<RmiSimConfig>(&text).unwrap(), rmi);
        let gripper = GripperSimConfig::default();
        let text = toml::to_string(&gripper).unwrap();
        assert_eq!(toml::from_str::<GripperSimConfig>(&text).unwrap(), gripper);
    }

    /// `text` loaded from a file of its own.
    fn load(text: &str) -> Result<RmiSimConfig, SimError> {
        static FILES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = FILES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = format!("grasp-agent-{}-{n}.toml", std::process::id());
        let path = std::env::temp_dir().join(name);
        std::fs::write(&path, text).unwrap();
        let config = load_config(Some(&path));
        std::fs::remove_file(&path).unwrap();
        config
    }

    #[test]
    fn a_file_overrides_defaults_and_bad_fields_are_named() {
        let config = load("time_scale = 0.5\n[faults]\ndrop_after_instructions = 3\n").unwrap();
        assert!((config.time_scale - 0.5).abs() < f64::EPSILON);
        assert_eq!(config.faults.drop_after_instructions, Some(3));
        assert_eq!(config.session_port, RmiSimConfig::default().session_port);

        let err = load("time_scael = 0.5\n").unwrap_err();
        assert!(err.to_string().contains("time_scael"), "{err}");
        let err = load("time_scale = -1.0\n").unwrap().validate().unwrap_err();
        assert!(err.to_string().starts_with("time_scale = -1"), "{err}");
        assert!(load_config::<RmiSimConfig>(None).unwrap() == RmiSimConfig::default());
    }
}
