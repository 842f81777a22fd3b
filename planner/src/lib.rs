//! The grasp planner's core: point clouds, the gripper model and iterative surface fitting
//! (ISF, Fan et al., "A Learning Framework for Robust Bin Picking by Customized Grippers").
//!
//! This crate is pure computation. It must never depend on tonic, tokio, prometheus or any
//! other network, runtime or device crate: the server, client and robot agent wrap it.

pub mod cloud;
pub mod kdtree;
pub mod math;
pub mod catalogue;
pub mod gripper;
pub mod isf;
pub mod synthetic;

pub use cloud::{Aabb, CloudError, PointCloud};
pub use gripper::{Gripper, GripperError, GripperSpec};
pub use isf::{IsfError, IsfParams, IsfResult, IsfStart, ObjectSurface, StopReason, isf};
