//! The cell description: one TOML file saying where everything is (bin, cameras, robot, drop
//! pose), what is mounted (the gripper and its driver), whom to ask for grasps (the server's
//! endpoints and deadlines) and where attempts are recorded. [`CellConfig::load`] parses and
//! validates it before anything connects or moves; every error names the field.
//!
//! Frames and units: every pose is in the robot base frame unless its name says otherwise
//! (`flange_from_tool`), written `{ position_m = [x, y, z], rotation_xyzw = [x, y, z, w] }`;
//! joint angles are the controller's, in degrees (`home_joints_deg`). A section `[sim]` runs
//! the simulated cell in the agent's process (the RMI and Modbus simulators on loopback, the
//! physics cell behind them, sim cameras), and the robot and gripper are then reached there.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use grasp_planner::math::Pose;
use grasp_planner::reach::{Joints, RobotModel};
use grasp_planner::render::PinholeIntrinsics;
use grasp_sim::{Bin, Preset};
use serde::{Deserialize, Serialize};

use crate::gripper::RobotiqModel;
use crate::gripper::smc::SmcConfig;
use crate::rmi::sim::motion::Arm;
use crate::rmi::xyzwpr::JointAngle;

/// A cell description that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CellError {
    /// The file cannot be read or is not valid TOML for the schema (unknown fields included).
    #[error("cell description {path}: {detail}")]
    File {
        /// The file.
        path: String,
        /// Why.
        detail: String,
    },
    /// A value is out of range.
    #[error("cell description: {field} = {value}: {expected}")]
    Field {
        /// The field's path in the file, e.g. `robot.approach_speed_m_s`.
        field: String,
        /// The value found.
        value: String,
        /// What is accepted.
        expected: String,
    },
}

/// A pose as the file writes it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseConfig {
    /// Translation, metres.
    pub position_m: [f64; 3],
    /// Rotation as a unit quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
}

impl PoseConfig {
    /// The pose (the quaternion renormalised; [`CellConfig::validate`] has checked it is
    /// within 1e-3 of unit length).
    #[must_use]
    pub fn pose(&self) -> Pose {
        grasp_sim::scene::pose_from_parts(self.position_m, self.rotation_xyzw)
    }

    /// The file form of `pose`.
    #[must_use]
    pub fn from_pose(pose: &Pose) -> Self {
        let (position_m, rotation_xyzw) = grasp_sim::scene::parts_from_pose(pose);
        Self {
            position_m,
            rotation_xyzw,
        }
    }

    fn check(&self, field: &str) -> Result<(), CellError> {
        if let Some(v) = self.position_m.iter().find(|v| !v.is_finite()) {
            return Err(bad(
                format!("{field}.position_m"),
                v,
                "finite metres".into(),
            ));
        }
        let norm = self.rotation_xyzw.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3) {
            return Err(bad(
                format!("{field}.rotation_xyzw"),
                format!("{:?}", self.rotation_xyzw),
                "a unit quaternion [x, y, z, w]".into(),
            ));
        }
        Ok(())
    }
}

/// One camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Its name in logs and the experience store.
    pub name: String,
    /// The hand–eye calibration: the camera's optical frame in the base frame.
    pub base_from_camera: PoseConfig,
    /// Pinhole intrinsics of the depth sensor.
    pub intrinsics: PinholeIntrinsics,
    /// A directory of PLY/PCD clouds in the camera frame, as vendor tools write them: each
    /// capture takes the next file in name order. Absent: the sim camera of `[sim]`.
    #[serde(default)]
    pub replay_dir: Option<PathBuf>,
}

/// The arm and its controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// The arm: `lr_mate_200id_7l` (the planner's kinematics).
    pub kind: String,
    /// The controller's address.
    pub host: String,
    /// Its RMI connect port (16001 on a controller; 0 with `[sim]`: any free port).
    pub rmi_port: u16,
    /// The user frame poses are sent in (0: the base frame).
    pub uframe_number: u8,
    /// The tool frame number on the controller (1–10), holding `flange_from_tool`.
    pub utool_number: u8,
    /// User frame `uframe_number` in the base frame, as taught on the controller (identity
    /// for UFrame 0).
    #[serde(default = "identity_pose")]
    pub base_from_uframe: PoseConfig,
    /// The TCP in the flange frame: the gripper's mounting (tool `+z` = approach).
    pub flange_from_tool: PoseConfig,
    /// Where the arm parks and scans from, controller joint angles J1–J6, degrees.
    pub home_joints_deg: [f64; 6],
    /// Where parts are released, tool pose.
    pub drop_pose: PoseConfig,
    /// Joint motions (home, to the pre-grasp, to the drop pose), percent of the joints' top
    /// speeds.
    pub transit_speed_percent: u8,
    /// The linear approach from the pre-grasp pose and the retreat, m/s.
    pub approach_speed_m_s: f64,
    /// The lift, m/s.
    pub lift_speed_m_s: f64,
    /// How far the part is lifted straight up before the transit, metres.
    pub lift_m: f64,
    /// The longest one motion may take, seconds.
    pub motion_timeout_s: f64,
    /// The longest a connection or a command may take, seconds.
    pub command_timeout_s: f64,
}

fn identity_pose() -> PoseConfig {
    PoseConfig::from_pose(&Pose::identity())
}

/// Gripper drivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum GripperDriver {
    /// Robotiq 2F-85 on Modbus TCP.
    #[serde(rename = "robotiq_2f85")]
    Robotiq2f85,
    /// Robotiq 2F-140 on Modbus TCP.
    #[serde(rename = "robotiq_2f140")]
    Robotiq2f140,
    /// SMC LEHF on a JXC/LECP6 controller, by step data over the robot's digital I/O
    /// (`[gripper.smc]`).
    #[serde(rename = "smc_lehf")]
    SmcLehf,
}

impl GripperDriver {
    /// The Robotiq model driven, if a Robotiq.
    #[must_use]
    pub fn robotiq(self) -> Option<RobotiqModel> {
        match self {
            Self::Robotiq2f85 => Some(RobotiqModel::TWO_F_85),
            Self::Robotiq2f140 => Some(RobotiqModel::TWO_F_140),
            Self::SmcLehf => None,
        }
    }
}

/// The gripper: its model for planning and its driver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    /// A built-in gripper model by name (`default`, `flat`, `vgroove`, `wide85`)…
    #[serde(default)]
    pub catalogue: Option<String>,
    /// …or a gripper TOML file (relative paths from the cell description's folder).
    #[serde(default)]
    pub file: Option<PathBuf>,
    /// The driver.
    pub driver: GripperDriver,
    /// A Robotiq's Modbus TCP address (port 0 with `[sim]`: any free port).
    #[serde(default)]
    pub address: Option<SocketAddr>,
    /// The SMC jaw's wiring to the robot's I/O and its stored steps (with `smc_lehf`).
    #[serde(default)]
    pub smc: Option<SmcConfig>,
    /// Modbus unit ID (9 on a Robotiq).
    #[serde(default = "robotiq_unit_id")]
    pub unit_id: u8,
    /// Finger speed, m/s.
    pub speed_m_s: f64,
    /// Grip force, newtons.
    pub force_n: f64,
    /// The longest a jaw motion may take, seconds.
    pub timeout_s: f64,
}

fn robotiq_unit_id() -> u8 {
    9
}

impl GripperConfig {
    /// The widest opening the driver commands, metres.
    #[must_use]
    pub fn stroke_m(&self) -> f64 {
        match (self.driver.robotiq(), &self.smc) {
            (Some(model), _) => model.stroke_m,
            (None, Some(smc)) => smc.max_width_m(),
            (None, None) => 0.0,
        }
    }
}

/// The planning service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// Endpoints (`http://host:port`, `host:port`, `dns://name:port`), balanced over.
    pub endpoints: Vec<String>,
    /// One connection attempt, seconds.
    pub connect_timeout_s: f64,
    /// Deadline of one plan, seconds, all retries on other endpoints together.
    pub plan_deadline_s: f64,
    /// Grasps asked for per plan.
    pub max_grasps: u32,
    /// Most ISF runs per plan (0: the server's default).
    #[serde(default)]
    pub max_isf_runs: u32,
    /// Clearance of the gripper from the cloud and the bin, metres (absent: the server's).
    #[serde(default)]
    pub clearance_m: Option<f64>,
    /// Plan over `StreamGrasps` and start moving on the first grasp the arm reaches, the rest
    /// of the plan arriving meanwhile (default); `false` waits for the ranked result of
    /// `PlanGrasps`. A stream cut short by the deadline leaves the grasps it sent.
    #[serde(default = "yes")]
    pub stream_plans: bool,
}

fn yes() -> bool {
    true
}

/// The experience store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// The SQLite file (relative paths from the cell description's folder).
    pub path: PathBuf,
    /// A folder to keep each planned cloud in (`HASH.ply`, the attempt's `cloud_hash`), so
    /// that `grasp-train experience` can learn from the attempts; unset: clouds are not kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clouds_dir: Option<PathBuf>,
    /// The newest this-many clouds stay in `clouds_dir` (24 bytes a point: 5.3 MB for the sim
    /// cameras' 220k points, 2.6 GB for the default 500).
    #[serde(default = "default_keep_clouds")]
    pub keep_clouds: usize,
}

fn default_keep_clouds() -> usize {
    500
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PickingConfig {
    /// Stop after this many failed attempts in a row.
    pub max_failures_in_a_row: u32,
    /// Stop after this many picks (0: no limit).
    pub max_picks: u32,
    /// The bin is empty when fewer points than this lie above its floor.
    pub empty_below_points: usize,
    /// Points within this height of the floor are the floor, metres.
    pub floor_margin_m: f64,
}

impl Default for PickingConfig {
    fn default() -> Self {
        Self {
            max_failures_in_a_row: 3,
            max_picks: 0,
            empty_below_points: 200,
            floor_margin_m: 0.004,
        }
    }
}

/// The simulated cell, run inside the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// How full the bin starts: `single`, `light` or `heavy`.
    pub preset: Preset,
    /// Seed of the parts, their drop and the sensor noise.
    pub seed: u64,
    /// Library parts to fill the bin with (empty: the whole library).
    #[serde(default)]
    pub parts: Vec<String>,
    /// Wall seconds per simulated second of the robot's and the gripper's motions.
    pub time_scale: f64,
    /// Faults the RMI simulator injects (as its command line's).
    #[serde(default)]
    pub rmi_faults: crate::rmi::sim::Faults,
    /// How far the tool as mounted is off the described `flange_from_tool`, tool frame,
    /// metres: a calibration error the physics cell has and the controller does not know.
    #[serde(default)]
    pub tool_error_m: [f64; 3],
}

/// The whole cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellConfig {
    /// The bin, base frame: `inner_min_m` (`z` is the floor's top), `inner_max_m` (`z` is
    /// the rim), `wall_thickness_m`.
    pub bin: Bin,
    /// The cameras; their clouds are merged in the base frame.
    pub cameras: Vec<CameraConfig>,
    /// The robot.
    pub robot: RobotConfig,
    /// The gripper.
    pub gripper: GripperConfig,
    /// The planning service.
    pub server: ServerConfig,
    /// The experience store.
    pub store: StoreConfig,
    /// When to stop.
    #[serde(default)]
    pub picking: PickingConfig,
    /// Present: the cell is simulated in this process.
    #[serde(default)]
    pub sim: Option<SimConfig>,
}

fn bad(field: impl Into<String>, value: impl std::fmt::Display, expected: String) -> CellError {
    CellError::Field {
        field: field.into(),
        value: value.to_string(),
        expected,
    }
}

fn positive(field: &str, value: f64) -> Result<(), CellError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(bad(field, value, "a positive finite number".into()))
    }
}

impl CellConfig {
    /// Reads, parses and validates the file; relative paths in it are resolved from its
    /// folder.
    pub fn load(path: &Path) -> Result<Self, CellError> {
        let file_error = |detail: String| CellError::File {
            path: path.display().to_string(),
            detail,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file_error(e.to_string()))?;
        let mut config: Self = toml::from_str(&text).map_err(|e| file_error(e.to_string()))?;
        let folder = path.parent().unwrap_or_else(|| Path::new("."));
        config.resolve_paths(folder);
        config.validate()?;
        Ok(config)
    }

    /// Makes relative paths relative to `folder`.
    pub fn resolve_paths(&mut self, folder: &Path) {
        let resolve = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = folder.join(&*p);
            }
        };
        resolve(&mut self.store.path);
        if let Some(dir) = &mut self.store.clouds_dir {
            resolve(dir);
        }
        if let Some(file) = &mut self.gripper.file {
            resolve(file);
        }
        for camera in &mut self.cameras {
            if let Some(dir) = &mut camera.replay_dir {
                resolve(dir);
            }
        }
    }

    /// Checks every value; the first bad one is named.
    pub fn validate(&self) -> Result<(), CellError> {
        self.validate_bin()?;
        self.validate_cameras()?;
        self.validate_robot()?;
        self.validate_gripper()?;
        self.validate_server()?;
        if self.store.path.as_os_str().is_empty() {
            return Err(bad("store.path", "\"\"", "a file path".into()));
        }
        if self.store.clouds_dir.is_some() && self.store.keep_clouds == 0 {
            return Err(bad("store.keep_clouds", 0, "at least 1".into()));
        }
        let p = &self.picking;
        if p.max_failures_in_a_row == 0 {
            return Err(bad("picking.max_failures_in_a_row", 0, "at least 1".into()));
        }
        if !(p.floor_margin_m.is_finite() && p.floor_margin_m >= 0.0) {
            return Err(bad(
                "picking.floor_margin_m",
                p.floor_margin_m,
                "metres, 0 or more".into(),
            ));
        }
        if let Some(sim) = &self.sim {
            self.validate_sim(sim)?;
        }
        Ok(())
    }

    fn validate_bin(&self) -> Result<(), CellError> {
        let b = &self.bin;
        for (field, v) in [
            ("inner_min_m", b.inner_min_m),
            ("inner_max_m", b.inner_max_m),
        ] {
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(
                    format!("bin.{field}"),
                    format!("{v:?}"),
                    "finite metres".into(),
                ));
            }
        }
        if (0..3).any(|i| b.inner_max_m[i] <= b.inner_min_m[i]) {
            return Err(bad(
                "bin.inner_max_m",
                format!("{:?}", b.inner_max_m),
                format!("above bin.inner_min_m {:?} on every axis", b.inner_min_m),
            ));
        }
        positive("bin.wall_thickness_m", b.wall_thickness_m)
    }

    fn validate_cameras(&self) -> Result<(), CellError> {
        if self.cameras.is_empty() {
            return Err(bad("cameras", "[]", "at least one [[cameras]]".into()));
        }
        for (k, c) in self.cameras.iter().enumerate() {
            let field = |f: &str| format!("cameras[{k}].{f}");
            c.base_from_camera.check(&field("base_from_camera"))?;
            let i = &c.intrinsics;
            if i.width_px == 0 || i.height_px == 0 || i.width_px > 8192 || i.height_px > 8192 {
                return Err(bad(
                    field("intrinsics"),
                    format!("{} x {} px", i.width_px, i.height_px),
                    "1 to 8192 pixels each way".into(),
                ));
            }
            for (name, v) in [
                ("fx_px", i.fx_px),
                ("fy_px", i.fy_px),
                ("cx_px", i.cx_px + 1.0),
                ("cy_px", i.cy_px + 1.0),
            ] {
                positive(&field(&format!("intrinsics.{name}")), v)?;
            }
            match &c.replay_dir {
                Some(dir) if !dir.is_dir() => {
                    return Err(bad(
                        field("replay_dir"),
                        dir.display(),
                        "an existing directory of PLY/PCD clouds".into(),
                    ));
                }
                None if self.sim.is_none() => {
                    return Err(bad(
                        field("replay_dir"),
                        "(absent)",
                        "a directory of clouds, or a [sim] section for sim cameras".into(),
                    ));
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn validate_robot(&self) -> Result<(), CellError> {
        let r = &self.robot;
        if r.kind != "lr_mate_200id_7l" {
            return Err(bad("robot.kind", &r.kind, "lr_mate_200id_7l".into()));
        }
        if r.host.is_empty() {
            return Err(bad("robot.host", "\"\"", "a host name or address".into()));
        }
        if r.rmi_port == 0 && self.sim.is_none() {
            return Err(bad(
                "robot.rmi_port",
                0,
                "the controller's port (16001); 0 only with [sim]".into(),
            ));
        }
        if r.uframe_number > 9 {
            return Err(bad("robot.uframe_number", r.uframe_number, "0 to 9".into()));
        }
        if !(1..=10).contains(&r.utool_number) {
            return Err(bad("robot.utool_number", r.utool_number, "1 to 10".into()));
        }
        r.base_from_uframe.check("robot.base_from_uframe")?;
        if r.uframe_number == 0 && !is_identity(&r.base_from_uframe.pose()) {
            return Err(bad(
                "robot.base_from_uframe",
                format!("{:?}", r.base_from_uframe.position_m),
                "the identity for UFrame 0 (the base frame)".into(),
            ));
        }
        r.flange_from_tool.check("robot.flange_from_tool")?;
        r.drop_pose.check("robot.drop_pose")?;
        if let Some(v) = r.home_joints_deg.iter().find(|v| !v.is_finite()) {
            return Err(bad("robot.home_joints_deg", v, "finite degrees".into()));
        }
        Arm::check_limits(&self.home_joints()).map_err(|e| {
            bad(
                "robot.home_joints_deg",
                format!("{:?}", r.home_joints_deg),
                format!("joints within the arm's limits ({e})"),
            )
        })?;
        if self.robot_model().inverse(&r.drop_pose.pose()).is_empty() {
            return Err(bad(
                "robot.drop_pose",
                format!("{:?}", r.drop_pose.position_m),
                "a pose the arm reaches with this flange_from_tool".into(),
            ));
        }
        if !(1..=100).contains(&r.transit_speed_percent) {
            return Err(bad(
                "robot.transit_speed_percent",
                r.transit_speed_percent,
                "1 to 100".into(),
            ));
        }
        for (field, v) in [
            ("robot.approach_speed_m_s", r.approach_speed_m_s),
            ("robot.lift_speed_m_s", r.lift_speed_m_s),
            ("robot.lift_m", r.lift_m),
            ("robot.motion_timeout_s", r.motion_timeout_s),
            ("robot.command_timeout_s", r.command_timeout_s),
        ] {
            positive(field, v)?;
        }
        for (field, v) in [
            ("robot.approach_speed_m_s", r.approach_speed_m_s),
            ("robot.lift_speed_m_s", r.lift_speed_m_s),
        ] {
            // RMI sends linear speed in whole mm/s, 1–65535.
            if !(0.001..=65.535).contains(&v) {
                return Err(bad(field, v, "0.001 to 65.535 m/s".into()));
            }
        }
        Ok(())
    }

    fn validate_gripper(&self) -> Result<(), CellError> {
        let g = &self.gripper;
        match (&g.catalogue, &g.file) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(bad(
                    "gripper.catalogue",
                    format!("{:?} with file {:?}", g.catalogue, g.file),
                    "exactly one of gripper.catalogue and gripper.file".into(),
                ));
            }
            _ => {}
        }
        self.planning_gripper()?;
        match (g.driver.robotiq(), g.address, &g.smc) {
            (Some(_), None, _) => {
                return Err(bad(
                    "gripper.address",
                    "none",
                    "the Robotiq's Modbus TCP address".into(),
                ));
            }
            (Some(_), Some(address), _) if address.port() == 0 && self.sim.is_none() => {
                return Err(bad(
                    "gripper.address",
                    address,
                    "the gripper's Modbus TCP address; port 0 only with [sim]".into(),
                ));
            }
            (Some(_), _, Some(_)) => {
                return Err(bad(
                    "gripper.smc",
                    "a table",
                    "only with driver = \"smc_lehf\"".into(),
                ));
            }
            (None, _, None) => {
                return Err(bad(
                    "gripper.smc",
                    "none",
                    "the SMC jaw's wiring and steps with driver = \"smc_lehf\"".into(),
                ));
            }
            (None, Some(address), _) => {
                return Err(bad(
                    "gripper.address",
                    address,
                    "none: the SMC jaw is driven through the robot's I/O".into(),
                ));
            }
            (None, None, Some(smc)) => smc.validate()?,
            (Some(_), Some(_), None) => {}
        }
        positive("gripper.speed_m_s", g.speed_m_s)?;
        positive("gripper.force_n", g.force_n)?;
        positive("gripper.timeout_s", g.timeout_s)
    }

    fn validate_server(&self) -> Result<(), CellError> {
        let s = &self.server;
        if s.endpoints.is_empty() {
            return Err(bad(
                "server.endpoints",
                "[]",
                "at least one endpoint".into(),
            ));
        }
        positive("server.connect_timeout_s", s.connect_timeout_s)?;
        positive("server.plan_deadline_s", s.plan_deadline_s)?;
        if s.max_grasps == 0 {
            return Err(bad("server.max_grasps", 0, "at least 1".into()));
        }
        if let Some(c) = s.clearance_m
            && !(c.is_finite() && (0.0..=0.05).contains(&c))
        {
            return Err(bad("server.clearance_m", c, "0 to 0.05 metres".into()));
        }
        Ok(())
    }

    fn validate_sim(&self, sim: &SimConfig) -> Result<(), CellError> {
        let known = grasp_sim::parts::template_names();
        if let Some(p) = sim.parts.iter().find(|p| !known.contains(&p.as_str())) {
            return Err(bad(
                "sim.parts",
                p,
                format!("library parts: {}", known.join(", ")),
            ));
        }
        if let Some(v) = sim
            .tool_error_m
            .iter()
            .find(|v| !(v.is_finite() && v.abs() <= 0.1))
        {
            return Err(bad(
                "sim.tool_error_m",
                v,
                "metres, at most 0.1 each way".into(),
            ));
        }
        if !(sim.time_scale.is_finite()
            && (0.0..=crate::simulator::MAX_TIME_SCALE).contains(&sim.time_scale))
        {
            return Err(bad("sim.time_scale", sim.time_scale, "0 to 1000".into()));
        }
        let hosts = [
            Some(("robot.host", self.robot.host.clone())),
            self.gripper
                .address
                .map(|a| ("gripper.address", a.ip().to_string())),
        ];
        for (field, host) in hosts.into_iter().flatten() {
            let loopback = host
                .parse::<std::net::IpAddr>()
                .is_ok_and(|ip| ip.is_loopback());
            if !loopback {
                return Err(bad(
                    field,
                    host,
                    "a loopback address with [sim] (the simulators run here)".into(),
                ));
            }
        }
        if self.robot.uframe_number != 0 {
            return Err(bad(
                "robot.uframe_number",
                self.robot.uframe_number,
                "0 with [sim]".into(),
            ));
        }
        Ok(())
    }

    /// The gripper model the server plans with and the physics cell is made of.
    pub fn planning_gripper(&self) -> Result<grasp_planner::Gripper, CellError> {
        let g = &self.gripper;
        if let Some(name) = &g.catalogue {
            return grasp_planner::catalogue::builtin(name).ok_or_else(|| {
                bad(
                    "gripper.catalogue",
                    name,
                    format!(
                        "a built-in gripper: {}",
                        grasp_planner::catalogue::BUILTIN_NAMES.join(", ")
                    ),
                )
            });
        }
        let path = g.file.as_deref().unwrap_or_else(|| Path::new(""));
        let text = std::fs::read_to_string(path).map_err(|e| {
            bad(
                "gripper.file",
                path.display(),
                format!("a readable file ({e})"),
            )
        })?;
        grasp_planner::Gripper::from_toml(&text).map_err(|e| {
            bad(
                "gripper.file",
                path.display(),
                format!("a valid gripper ({e})"),
            )
        })
    }

    /// The home joints, planner convention, radians.
    #[must_use]
    pub fn home_joints(&self) -> Joints {
        let [j1, j2, j3, j4, j5, j6] = self.robot.home_joints_deg;
        JointAngle {
            j1_deg: j1,
            j2_deg: j2,
            j3_deg: j3,
            j4_deg: j4,
            j5_deg: j5,
            j6_deg: j6,
            ..JointAngle::default()
        }
        .to_joints()
    }

    /// The arm's kinematics with this tool, base frame = scene frame.
    #[must_use]
    pub fn robot_model(&self) -> RobotModel {
        RobotModel {
            scene_from_base: Pose::identity(),
            flange_from_tool: self.robot.flange_from_tool.pose(),
        }
    }
}

fn is_identity(pose: &Pose) -> bool {
    pose.translation.vector.norm() < 1e-9 && pose.rotation.angle() < 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim_cell() -> CellConfig {
        let text = include_str!("../examples/sim-cell.toml");
        let config: CellConfig = toml::from_str(text).unwrap();
        config.validate().unwrap();
        config
    }

    /// `edit` applied to the sim cell; the error it causes.
    fn error_of(edit: impl FnOnce(&mut CellConfig)) -> String {
        let mut config = sim_cell();
        edit(&mut config);
        config.validate().unwrap_err().to_string()
    }

    #[test]
    fn bad_values_are_refused_naming_the_field() {
        type Edit = Box<dyn FnOnce(&mut CellConfig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("bin.inner_max_m", Box::new(|c| c.bin.inner_max_m[2] = -1.0)),
            (
                "bin.wall_thickness_m",
                Box::new(|c| c.bin.wall_thickness_m = 0.0),
            ),
            ("cameras", Box::new(|c| c.cameras.clear())),
            (
                "cameras[1].base_from_camera.rotation_xyzw",
                Box::new(|c| c.cameras[1].base_from_camera.rotation_xyzw = [0.0; 4]),
            ),
            (
                "cameras[0].intrinsics.fx_px",
                Box::new(|c| c.cameras[0].intrinsics.fx_px = f64::NAN),
            ),
            ("robot.kind", Box::new(|c| c.robot.kind = "ur5".into())),
            ("robot.utool_number", Box::new(|c| c.robot.utool_number = 0)),
            (
                "robot.home_joints_deg",
                Box::new(|c| c.robot.home_joints_deg[1] = 170.0),
            ),
            (
                "robot.drop_pose",
                Box::new(|c| c.robot.drop_pose.position_m = [3.0, 0.0, 0.0]),
            ),
            (
                "robot.approach_speed_m_s",
                Box::new(|c| c.robot.approach_speed_m_s = -0.1),
            ),
            (
                "robot.transit_speed_percent",
                Box::new(|c| c.robot.transit_speed_percent = 0),
            ),
            ("robot.host", Box::new(|c| c.robot.host = "10.0.0.5".into())),
            (
                "gripper.catalogue",
                Box::new(|c| c.gripper.catalogue = Some("huge".into())),
            ),
            (
                "gripper.catalogue",
                Box::new(|c| c.gripper.file = Some("g.toml".into())),
            ),
            ("gripper.force_n", Box::new(|c| c.gripper.force_n = 0.0)),
            ("gripper.address", Box::new(|c| c.gripper.address = None)),
            (
                "gripper.smc",
                Box::new(|c| c.gripper.driver = GripperDriver::SmcLehf),
            ),
            ("server.endpoints", Box::new(|c| c.server.endpoints.clear())),
            (
                "server.plan_deadline_s",
                Box::new(|c| c.server.plan_deadline_s = f64::INFINITY),
            ),
            ("server.max_grasps", Box::new(|c| c.server.max_grasps = 0)),
            ("store.path", Box::new(|c| c.store.path = PathBuf::new())),
            (
                "store.keep_clouds",
                Box::new(|c| {
                    c.store.clouds_dir = Some(PathBuf::from("clouds"));
                    c.store.keep_clouds = 0;
                }),
            ),
            (
                "picking.max_failures_in_a_row",
                Box::new(|c| c.picking.max_failures_in_a_row = 0),
            ),
            (
                "sim.parts",
                Box::new(|c| c.sim.as_mut().unwrap().parts = vec!["pinn".into()]),
            ),
            ("cameras[0].replay_dir", Box::new(|c| c.sim = None)),
        ];
        assert!(!cases.is_empty());
        for (field, edit) in cases {
            let error = error_of(edit);
            assert!(
                error.starts_with(&format!("cell description: {field} = ")),
                "{field}: {error}"
            );
        }
    }

    #[test]
    fn the_examples_parse_and_unknown_fields_are_named() {
        let config = sim_cell();
        assert_eq!(config.cameras.len(), 2);
        assert!(config.sim.is_some());
        let real: CellConfig = toml::from_str(include_str!("../examples/real-cell.toml")).unwrap();
        assert!(real.sim.is_none());
        assert_eq!(real.robot.rmi_port, 16001);
        // Its replay directories are the cell's, not this machine's: only they may fail.
        let error = real.validate().unwrap_err().to_string();
        assert!(error.contains("replay_dir"), "{error}");

        let text = include_str!("../examples/sim-cell.toml").replace("lift_m", "lift_mm");
        let error = toml::from_str::<CellConfig>(&text).unwrap_err().to_string();
        assert!(error.contains("lift_mm"), "{error}");
    }
}
