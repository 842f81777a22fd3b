//! The simulated cell behind the device simulators: one [`SimCell`] (parts, bin, hand in
//! physics) that the RMI simulator's arm moves ([`ArmFollower`]) and the Modbus gripper
//! simulator's fingers close in ([`JawPhysics`]), and whose cameras the agent scans with.
//! [`SimulatedCell::start`] builds it from a cell description's `[sim]` section and serves
//! both simulators on loopback, so the agent drives it through the real drivers.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use grasp_planner::math::{Point3, Pose};
use grasp_planner::{CloudError, PointCloud};
use grasp_sim::{SceneConfig, SceneError, SimCell, StereoCamera};

use crate::cell::{CellConfig, SimConfig};
use crate::gripper::sim::{GripperSim, GripperSimConfig, JawPhysics};
use crate::gripper::smc::SmcIoSim;
use crate::rmi::sim::{ArmFollower, IoDevice, NumberedFrame, RmiSim, RmiSimConfig};
use crate::rmi::xyzwpr::{JointAngle, Position};
use crate::simulator::SimError;

/// How far above its closed width a jaw still touching a part counts as blocked open by it,
/// metres.
const BLOCKED_OPEN_M: f64 = 0.001;

/// A [`SimCell`] shared by the simulators.
pub struct PhysicsCell {
    cell: Mutex<SimCell>,
    /// The tool as mounted in the tool frame the controller knows (a calibration error).
    tool_from_mounted: Pose,
}

impl PhysicsCell {
    /// The cell, locked.
    pub fn lock(&self) -> MutexGuard<'_, SimCell> {
        self.cell.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Scans with the cell's cameras: the merged cloud, base frame.
    pub fn scan(&self) -> Result<PointCloud, CloudError> {
        Ok(self.lock().scan()?.1)
    }
}

impl ArmFollower for PhysicsCell {
    fn follow(&self, base_from_tool: &[Pose]) {
        let mounted: Vec<Pose> = base_from_tool
            .iter()
            .map(|p| p * self.tool_from_mounted)
            .collect();
        self.lock().move_tool(&mounted);
    }
}

impl JawPhysics for PhysicsCell {
    fn move_jaws(&self, width_m: f64, speed_m_s: f64, force_n: f64) -> Option<f64> {
        let jaw = self.lock().set_jaw(width_m, speed_m_s, force_n);
        jaw.held_part.map(|_| jaw.width_m)
    }

    /// Held: a part between all fingers, or the jaw still blocked open by a part that
    /// touches a finger (as a real gripper's object detection sees it: by where the fingers
    /// stopped).
    fn holds(&self) -> bool {
        let cell = self.lock();
        let jaw = cell.jaw();
        jaw.held_part.is_some()
            || (jaw.touches_part && jaw.width_m > cell.gripper().d_min_m() + BLOCKED_OPEN_M)
    }
}

/// Why the simulated cell cannot start.
#[derive(Debug, thiserror::Error)]
pub enum SimCellError {
    /// The bin could not be filled.
    #[error("filling the simulated bin: {0}")]
    Scene(#[from] SceneError),
    /// A simulator could not start.
    #[error(transparent)]
    Simulator(#[from] SimError),
    /// The cell description's gripper is unusable.
    #[error(transparent)]
    Cell(#[from] crate::cell::CellError),
}

/// The simulated cell and its simulators, serving until dropped.
pub struct SimulatedCell {
    /// The physics cell.
    pub physics: Arc<PhysicsCell>,
    /// The RMI simulator (with the SMC jaw's controller on its I/O for `smc_lehf`).
    pub rmi: RmiSim,
    /// The Modbus gripper simulator (a Robotiq driver).
    pub gripper: Option<GripperSim>,
}

impl SimulatedCell {
    /// Fills the bin from `sim`, puts the hand at the robot's home, and serves the RMI
    /// simulator at `robot.host:robot.rmi_port` and, for a Robotiq, the gripper simulator at
    /// `gripper.address` (port 0: any free one; see [`SimulatedCell::rmi_addr`]); an SMC jaw
    /// is simulated behind the RMI simulator's digital I/O.
    pub async fn start(cell: &CellConfig, sim: &SimConfig) -> Result<Self, SimCellError> {
        let mut scene_config = SceneConfig::new(sim.preset, sim.seed);
        scene_config.bin = cell.bin;
        if !sim.parts.is_empty() {
            scene_config.templates.clone_from(&sim.parts);
        }
        let mut scene = grasp_sim::settle_scene(&scene_config, &mut |_| {})?;
        scene.cameras = (0..cell.cameras.len())
            .map(|k| sim_camera(cell, k))
            .collect();
        let gripper = cell.planning_gripper()?;
        let [x, y, z] = sim.tool_error_m;
        let tool_from_mounted = Pose::translation(x, y, z);
        let home = cell.robot_model().forward_flange(&cell.home_joints())
            * cell.robot.flange_from_tool.pose()
            * tool_from_mounted;
        let physics = Arc::new(PhysicsCell {
            cell: Mutex::new(SimCell::new(&scene, gripper, &home)),
            tool_from_mounted,
        });
        let host = cell
            .robot
            .host
            .parse::<std::net::IpAddr>()
            .unwrap_or(std::net::Ipv4Addr::LOCALHOST.into());
        let rmi_config = RmiSimConfig {
            connect_addr: SocketAddr::new(host, cell.robot.rmi_port),
            session_port: 0,
            time_scale: sim.time_scale,
            home: JointAngle::from_joints(&cell.home_joints()),
            tools: vec![NumberedFrame {
                number: cell.robot.utool_number,
                frame: Position::from_pose(&cell.robot.flange_from_tool.pose()),
            }],
            faults: sim.rmi_faults.clone(),
            ..RmiSimConfig::default()
        };
        let follower: Arc<dyn ArmFollower> = physics.clone();
        let jaw: Arc<dyn JawPhysics> = physics.clone();
        let io: Option<Arc<dyn IoDevice>> = cell.gripper.smc.as_ref().map(|smc| {
            Arc::new(SmcIoSim::new(smc.clone(), sim.time_scale, jaw.clone())) as Arc<dyn IoDevice>
        });
        let rmi = RmiSim::start_in_cell(rmi_config, Some(follower), io).await?;
        let gripper = match (cell.gripper.driver.robotiq(), cell.gripper.address) {
            (Some(model), Some(addr)) => {
                let gripper_config = GripperSimConfig {
                    addr,
                    model,
                    time_scale: sim.time_scale,
                    ..GripperSimConfig::default()
                };
                Some(GripperSim::start_with_physics(gripper_config, Some(jaw)).await?)
            }
            _ => None,
        };
        Ok(Self {
            physics,
            rmi,
            gripper,
        })
    }

    /// Where the RMI simulator answers `FRC_Connect`.
    #[must_use]
    pub fn rmi_addr(&self) -> SocketAddr {
        self.rmi.connect_addr()
    }

    /// Where the gripper simulator serves Modbus TCP (none for an SMC jaw).
    #[must_use]
    pub fn gripper_addr(&self) -> Option<SocketAddr> {
        self.gripper.as_ref().map(GripperSim::addr)
    }
}

/// Camera `k` of the cell description as a sim stereo camera (the N35-class sensor model
/// at the calibrated pose, with the given intrinsics).
fn sim_camera(cell: &CellConfig, k: usize) -> StereoCamera {
    let c = &cell.cameras[k];
    let mut camera =
        StereoCamera::looking_at(&c.name, Point3::origin(), Point3::new(0.0, 0.0, -1.0));
    camera.intrinsics = c.intrinsics;
    camera.position_m = c.base_from_camera.position_m;
    camera.rotation_xyzw = c.base_from_camera.rotation_xyzw;
    camera
}
