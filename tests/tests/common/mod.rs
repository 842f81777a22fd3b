//! The fixture the end-to-end tests share: the real `grasp-server` binary, built by cargo
//! and started on loopback, and the small synthetic pin they plan on.

// Each test binary (`e2e`, `failover`) uses its own part of the fixture.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use grasp_client::{ClientConfig, GraspClient};
use grasp_planner::PointCloud;
use grasp_proto::{convert, v1};

/// Where cargo put this profile's binaries (`target/debug`), building the two we run.
pub fn bin_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let exe = std::env::current_exe().expect("test executable path");
        let dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("target/<profile>")
            .to_path_buf();
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        // The whole workspace's binaries and tests: the same feature resolution as
        // `cargo test --workspace`, so the libraries the tests were built with are reused
        // and only the binaries themselves are compiled (building two packages alone
        // resolves features differently and rebuilds most dependencies).
        cmd.args(["build", "--workspace", "--bins", "--tests"]);
        // Without the variables cargo sets for this test process: build scripts that watch
        // them (ring watches `CARGO_MANIFEST_DIR`) would otherwise see them change and
        // rebuild ring, rustls, tonic and everything above them, here and again in the next
        // build from a shell.
        for (name, _) in std::env::vars_os() {
            let name = name.to_string_lossy();
            let set_for_tests = [
                "CARGO_PKG_",
                "CARGO_BIN_",
                "CARGO_CRATE_",
                "CARGO_MANIFEST_",
            ]
            .iter()
            .any(|prefix| name.starts_with(prefix))
                || [
                    "CARGO_PRIMARY_PACKAGE",
                    "CARGO_TARGET_TMPDIR",
                    "CARGO_RUSTC_CURRENT_DIR",
                    "OUT_DIR",
                ]
                .contains(&name.as_ref());
            if set_for_tests {
                cmd.env_remove(name.as_ref());
            }
        }
        // The test profile (optimised planner, same target/debug folder) unless the tests
        // themselves run in release.
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        } else {
            cmd.args(["--profile", "test"]);
        }
        let status = cmd.status().expect("running cargo build");
        assert!(
            status.success(),
            "building grasp-server and graspctl failed"
        );
        dir
    })
}

/// A running server process; killed on drop.
pub struct Server {
    child: Child,
    /// The gRPC address it listens on.
    pub grpc: SocketAddr,
    /// The admin (HTTP) address it listens on.
    pub admin: SocketAddr,
}

impl Server {
    /// Starts a server on a free loopback port, with `extra` flags.
    pub fn start(extra: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", extra)
    }

    /// Starts a server listening for gRPC on `listen` (a replica back on its old port).
    pub fn start_on(listen: &str, extra: &[&str]) -> Self {
        let mut child = Command::new(bin_dir().join("grasp-server"))
            .args([
                "--listen",
                listen,
                "--metrics-listen",
                "127.0.0.1:0",
                "--log",
                "warn",
            ])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starting grasp-server");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("reading the listening line");
        let addr = |key: &str| -> SocketAddr {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .and_then(|a| a.parse().ok())
                .unwrap_or_else(|| panic!("no {key} in {line:?}"))
        };
        Self {
            grpc: addr("grpc="),
            admin: addr("admin="),
            child,
        }
    }

    /// A server with one plan slot, no queue and a 30 s plan cap: a single endless plan holds
    /// it.
    pub fn one_slot() -> Self {
        Self::start(&[
            "--max-concurrent-plans",
            "1",
            "--max-queued-plans",
            "0",
            "--max-plan-time-s",
            "30",
        ])
    }

    /// `http://` and the gRPC address.
    pub fn endpoint(&self) -> String {
        format!("http://{}", self.grpc)
    }

    /// A client of this server alone.
    pub async fn client(&self) -> GraspClient {
        let config = ClientConfig {
            endpoints: vec![self.endpoint()],
            ..ClientConfig::default()
        };
        GraspClient::connect(&config).await.expect("connecting")
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends SIGTERM: the server drains and exits.
    pub fn terminate(&self) {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(ok.success());
    }

    /// Sends SIGKILL and reaps the process: a replica lost without notice.
    pub fn kill(&mut self) {
        self.child.kill().expect("SIGKILL");
        self.child.wait().expect("reaping the server");
    }

    /// Waits (bounded) for the process to exit, returning whether it exited cleanly.
    pub fn wait_exit(&mut self, limit: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < limit {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("server did not exit within {limit:?}");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A small exact pin (for the load and bad-input tests, where the plan itself is not the point).
pub fn pin_cloud() -> PointCloud {
    let pin = grasp_planner::synthetic::cylinder(0.01, 0.08, 0.002, false);
    let down = grasp_planner::math::Pose::from_parts(
        nalgebra::Translation3::new(0.0, 0.0, 0.0),
        nalgebra::UnitQuaternion::identity(),
    );
    grasp_planner::synthetic::transformed(&pin, &down)
}

/// Makes the second point's `y` coordinate NaN, as a sensor's missing pixel left in a cloud.
pub fn poison_second_point(cloud: &mut v1::PointCloud) {
    let mut xyz = cloud.xyz.to_vec();
    xyz[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    cloud.xyz = xyz.into();
}

/// A plan that runs until it is stopped: many more grasps and runs than exist.
pub fn endless_plan() -> v1::PlanGraspsRequest {
    plan_request(&pin_cloud(), 1000, 1_000_000, 1)
}

/// A plan of `cloud` with the default gripper.
pub fn plan_request(
    cloud: &PointCloud,
    max_grasps: u32,
    max_isf_runs: u32,
    seed: u64,
) -> v1::PlanGraspsRequest {
    v1::PlanGraspsRequest {
        cloud: Some(convert::encode_cloud(cloud, "base")),
        gripper: Some(v1::GripperRef {
            source: Some(v1::gripper_ref::Source::Name("default".into())),
        }),
        max_grasps,
        max_isf_runs,
        seed,
        ..Default::default()
    }
}

/// A minimal HTTP/1.1 GET (the admin ports speak HTTP/1.1) with an `Accept` header: status,
/// content type and body.
pub fn http_get_accept(addr: SocketAddr, path: &str, accept: &str) -> (u16, String, String) {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).expect("connecting");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("setting a timeout");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: {accept}\r\nConnection: close\r\n\r\n"
    )
    .expect("sending the request");
    let mut text = String::new();
    s.read_to_string(&mut text).expect("reading the reply");
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let content_type = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type: ")
                .map(str::to_owned)
        })
        .unwrap_or_default();
    (code, content_type, body.to_owned())
}

/// The value of the text-format sample `series` (its name and labels, exactly), if present.
pub fn sample(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}
