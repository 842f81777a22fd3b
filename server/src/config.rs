//! Server configuration: defaults, overridden by environment variables, overridden by flags;
//! validated before anything binds.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
pub use grasp_ops::LogFormat;

/// The effective configuration of one server process.
#[derive(Debug, Clone, Parser)]
#[command(name = "grasp-server", about = "gRPC grasp planning service", version)]
pub struct Config {
    /// gRPC listen address (planner, health, reflection).
    #[arg(long, env = "GRASP_LISTEN", default_value = "0.0.0.0:50051")]
    pub listen: SocketAddr,
    /// Admin HTTP listen address (`/metrics`, `/live`, `/ready`).
    #[arg(long, env = "GRASP_METRICS_LISTEN", default_value = "0.0.0.0:9090")]
    pub metrics_listen: SocketAddr,
    /// Largest request message accepted, bytes (a 1M-point cloud with normals is 24 MB).
    #[arg(long, env = "GRASP_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Most bytes of planning-request bodies held at once by admitted calls, in all; a call
    /// whose body would go over is shed with `RESOURCE_EXHAUSTED`. At least
    /// `--max-message-bytes`.
    #[arg(long, env = "GRASP_MAX_INFLIGHT_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_inflight_bytes: usize,
    /// Most points accepted in one cloud.
    #[arg(long, env = "GRASP_MAX_POINTS", default_value_t = 2_000_000)]
    pub max_points: usize,
    /// Plans running at once; 0 means one per CPU core.
    #[arg(long, env = "GRASP_MAX_CONCURRENT_PLANS", default_value_t = 0)]
    pub max_concurrent_plans: usize,
    /// Plans that may wait for a slot; beyond these, requests are shed with `RESOURCE_EXHAUSTED`.
    #[arg(long, env = "GRASP_MAX_QUEUED_PLANS", default_value_t = 8)]
    pub max_queued_plans: usize,
    /// Longest a plan may run when the client sets no deadline or a longer one, seconds.
    #[arg(long, env = "GRASP_MAX_PLAN_TIME_S", default_value_t = 10.0)]
    pub max_plan_time_s: f64,
    /// Directory of extra gripper TOML files added to the built-in catalogue.
    #[arg(long, env = "GRASP_GRIPPERS_DIR")]
    pub grippers_dir: Option<PathBuf>,
    /// Directory of learned-explorer models, `GRIPPER.onnx` per gripper (from `grasp-train`);
    /// watched for replaced files.
    #[arg(long, env = "GRASP_MODELS_DIR")]
    pub models_dir: Option<PathBuf>,
    /// How often `--models-dir` is looked at for new or replaced models, seconds.
    #[arg(long, env = "GRASP_MODELS_POLL_S", default_value_t = 2.0)]
    pub models_poll_s: f64,
    /// After SIGTERM, how long to keep serving with health `NOT_SERVING` before refusing new
    /// connections (lets load balancers notice), seconds.
    #[arg(long, env = "GRASP_DRAIN_DELAY_S", default_value_t = 0.0)]
    pub drain_delay_s: f64,
    /// After the drain delay, how long in-flight calls may take to finish, seconds.
    #[arg(long, env = "GRASP_SHUTDOWN_GRACE_S", default_value_t = 10.0)]
    pub shutdown_grace_s: f64,
    /// PEM certificate chain the gRPC port presents; with `--tls-key`, gRPC is served over
    /// TLS only (the admin port stays plain HTTP).
    #[arg(long, env = "GRASP_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, env = "GRASP_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificates: clients must present a certificate one of them signed (mutual
    /// TLS); needs `--tls-cert`.
    #[arg(long, env = "GRASP_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Log format.
    #[arg(long, env = "GRASP_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Log filter, e.g. `info` or `warn,grasp_server=debug`.
    #[arg(long, env = "GRASP_LOG", default_value = "info")]
    pub log: String,
}

/// A configuration value out of range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid configuration: --{flag} = {value}: {why}")]
pub struct ConfigError {
    /// The flag (its environment variable is `GRASP_` + upper case).
    pub flag: &'static str,
    /// The value given.
    pub value: String,
    /// The valid range.
    pub why: &'static str,
}

impl Default for Config {
    fn default() -> Self {
        // Parsing no arguments yields the defaults (the environment is not read here).
        Self {
            listen: SocketAddr::from(([0, 0, 0, 0], 50051)),
            metrics_listen: SocketAddr::from(([0, 0, 0, 0], 9090)),
            max_message_bytes: 64 * 1024 * 1024,
            max_inflight_bytes: 256 * 1024 * 1024,
            max_points: 2_000_000,
            max_concurrent_plans: 0,
            max_queued_plans: 8,
            max_plan_time_s: 10.0,
            grippers_dir: None,
            models_dir: None,
            models_poll_s: 2.0,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            drain_delay_s: 0.0,
            shutdown_grace_s: 10.0,
            log_format: LogFormat::Text,
            log: "info".into(),
        }
    }
}

impl Config {
    /// Checks every value; called before binding.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |flag, value: String, why| Err(ConfigError { flag, value, why });
        if self.max_message_bytes < 1024 {
            return err(
                "max-message-bytes",
                self.max_message_bytes.to_string(),
                "must be at least 1024",
            );
        }
        if self.max_inflight_bytes < self.max_message_bytes
            || self.max_inflight_bytes > tokio::sync::Semaphore::MAX_PERMITS
        {
            return err(
                "max-inflight-bytes",
                self.max_inflight_bytes.to_string(),
                "must be at least --max-message-bytes (and at most 2^61 - 1)",
            );
        }
        if self.max_points == 0 {
            return err("max-points", "0".into(), "must be at least 1");
        }
        if self.listen == self.metrics_listen && self.listen.port() != 0 {
            return err(
                "metrics-listen",
                self.metrics_listen.to_string(),
                "must differ from --listen",
            );
        }
        for (flag, v) in [
            ("max-plan-time-s", self.max_plan_time_s),
            ("drain-delay-s", self.drain_delay_s),
            ("shutdown-grace-s", self.shutdown_grace_s),
        ] {
            if !(v.is_finite() && (0.0..=3600.0).contains(&v)) {
                return err(
                    flag,
                    v.to_string(),
                    "must be a number of seconds in [0, 3600]",
                );
            }
        }
        if !(self.models_poll_s.is_finite() && (0.01..=3600.0).contains(&self.models_poll_s)) {
            return err(
                "models-poll-s",
                self.models_poll_s.to_string(),
                "must be a number of seconds in [0.01, 3600]",
            );
        }
        if self.max_plan_time_s == 0.0 {
            return err("max-plan-time-s", "0".into(), "must be positive");
        }
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => {
                return err("tls-key", "(none)".into(), "is needed with --tls-cert");
            }
            (None, Some(_)) => {
                return err("tls-cert", "(none)".into(), "is needed with --tls-key");
            }
            _ => {}
        }
        if let (Some(ca), None) = (&self.tls_client_ca, &self.tls_cert) {
            return err(
                "tls-client-ca",
                ca.display().to_string(),
                "needs --tls-cert and --tls-key: mutual TLS is TLS with client certificates",
            );
        }
        if !grasp_ops::is_log_filter(&self.log) {
            return err(
                "log",
                self.log.clone(),
                "must be a filter such as `info` or `warn,grasp_server=debug`",
            );
        }
        Ok(())
    }

    /// Plans that may run at once.
    #[must_use]
    pub fn plan_slots(&self) -> usize {
        if self.max_concurrent_plans > 0 {
            self.max_concurrent_plans
        } else {
            std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
        }
    }

    /// The gRPC port's TLS settings, read from the PEM files; `None` without `--tls-cert`.
    pub fn tls(&self) -> anyhow::Result<Option<tonic::transport::ServerTlsConfig>> {
        use anyhow::Context;
        use tonic::transport::{Certificate, Identity, ServerTlsConfig};
        let read = |flag: &str, path: &PathBuf| {
            std::fs::read(path).with_context(|| format!("reading --{flag} {}", path.display()))
        };
        let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) else {
            return Ok(None);
        };
        let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(
            read("tls-cert", cert)?,
            read("tls-key", key)?,
        ));
        if let Some(ca) = &self.tls_client_ca {
            tls = tls.client_ca_root(Certificate::from_pem(read("tls-client-ca", ca)?));
        }
        Ok(Some(tls))
    }

    /// Cap on one plan's time budget (`--max-plan-time-s`).
    #[must_use]
    pub fn max_plan_time(&self) -> Duration {
        Duration::from_secs_f64(self.max_plan_time_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(args: &[&str], flag: Option<&str>) {
        let cfg =
            Config::try_parse_from(std::iter::once("grasp-server").chain(args.iter().copied()))
                .unwrap();
        match (cfg.validate(), flag) {
            (Ok(()), None) => {}
            (Err(e), Some(f)) => assert_eq!(e.flag, f, "{e}"),
            (got, want) => panic!("{args:?}: got {got:?}, wanted an error on {want:?}"),
        }
    }

    #[test]
    fn defaults_are_valid_and_match_the_parser() {
        let parsed = Config::try_parse_from(["grasp-server"]).unwrap();
        assert_eq!(parsed.listen, Config::default().listen);
        assert_eq!(parsed.metrics_listen.port(), 9090);
        assert_eq!(parsed.max_points, Config::default().max_points);
        check(&[], None);
    }

    #[test]
    fn bad_values_are_rejected_before_binding() {
        check(&["--max-message-bytes", "10"], Some("max-message-bytes"));
        check(&["--max-points", "0"], Some("max-points"));
        check(
            &[
                "--max-message-bytes",
                "2000000",
                "--max-inflight-bytes",
                "1000000",
            ],
            Some("max-inflight-bytes"),
        );
        check(&["--max-plan-time-s", "0"], Some("max-plan-time-s"));
        check(&["--shutdown-grace-s", "NaN"], Some("shutdown-grace-s"));
        check(
            &[
                "--listen",
                "127.0.0.1:7000",
                "--metrics-listen",
                "127.0.0.1:7000",
            ],
            Some("metrics-listen"),
        );
        check(&["--log", "info,=="], Some("log"));
        check(&["--tls-cert", "c.pem"], Some("tls-key"));
        check(&["--tls-key", "k.pem"], Some("tls-cert"));
        check(&["--tls-client-ca", "ca.pem"], Some("tls-client-ca"));
        check(
            &[
                "--tls-cert",
                "c.pem",
                "--tls-key",
                "k.pem",
                "--tls-client-ca",
                "ca.pem",
            ],
            None,
        );
        assert!(Config::try_parse_from(["grasp-server", "--listen", "nowhere"]).is_err());
    }
}
