//! What the device simulators share: the error of a simulator that cannot start, loading
//! its configuration (defaults, then a TOML file), and the signal that stops a simulator
//! binary.

use std::net::SocketAddr;
use std::path::Path;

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
