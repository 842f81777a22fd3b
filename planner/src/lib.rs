//! The grasp planner's core: point clouds, the gripper model, iterative surface fitting
//! (ISF, Fan et al., "A Learning Framework for Robust Bin Picking by Customized Grippers") and
//! the planning pipeline around it (guided sampling, collision, reachability, ranking).
//!
//! This crate is pure computation. It must never depend on tonic, tokio, prometheus or any
//! other network, runtime or device crate: the server, client and robot agent wrap it.

pub mod cancel;
pub mod catalogue;
pub mod cloud;
pub mod collision;
pub mod gripper;
pub mod isf;
pub mod kdtree;
pub mod kmeans;
pub mod math;
pub mod plan;
pub mod reach;
pub mod render;
pub mod synthetic;

pub use cancel::{Cancel, Stopped};
pub use cloud::{Aabb, CloudError, PointCloud};
pub use collision::BinSpec;
pub use gripper::{Gripper, GripperError, GripperSpec};
pub use isf::{IsfError, IsfParams, IsfResult, IsfStart, ObjectSurface, StopReason, isf};
pub use plan::{
    ApproachConstraint, Bandit, Explorer, Grasp, Mode, PlanError, PlanRequest, PlanResult,
    PlanStats, PlanStop, ScoreParts, plan, plan_streaming, plan_with_explorer,
};
pub use reach::RobotModel;
