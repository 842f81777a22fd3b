//! The robot agent: drivers for the cell's robot and gripper, each with a simulator that
//! speaks the device's own protocol over a real socket (so that everything above the drivers
//! runs unchanged against either), the cell description, the cameras, the pick loop and the
//! experience store.
//!
//! - [`cell`]: the cell description (TOML), validated before anything moves.
//! - [`pick`]: the pick loop ([`pick::Agent`]), planning through `grasp-client`.
//! - [`store`]: the SQLite experience store.
//! - [`ops`]: the admin port's metrics and readiness.
//! - [`camera`]: captures in the base frame (file replay, or the sim cameras).
//! - [`sim_cell`]: the physics cell (`grasp_sim::SimCell`) behind both simulators.
//! - [`robot`]: the [`robot::Robot`] trait the pick loop drives, and [`robot::Motion`].
//! - [`rmi`]: FANUC Remote Motion Interface (JSON over TCP), driver and simulated controller.
//! - [`gripper`]: the [`gripper::Gripper`] trait, the Robotiq 2F Modbus TCP driver and its
//!   simulator.
//! - [`simulator`]: what the simulators share: their start-up error, configuration files,
//!   the shutdown signal.
//!
//! Units are SI (metres, radians, seconds) everywhere except at a device's edge, and each
//! conversion lives in one place: `rmi::xyzwpr` for FANUC's millimetres and degrees,
//! `gripper::robotiq` for the gripper's position, speed and force bytes. The planner crate
//! supplies poses and the arm's kinematics; it never depends on this crate.

pub mod camera;
pub mod cell;
pub mod gripper;
pub mod ops;
pub mod pick;
pub mod rmi;
pub mod robot;
pub mod sim_cell;
pub mod simulator;
pub mod store;

/// The instant `timeout` from now; a timeout too long for the clock waits for ever in
/// practice (a century) instead of overflowing.
pub(crate) fn deadline_after(timeout: std::time::Duration) -> tokio::time::Instant {
    const CENTURY: std::time::Duration = std::time::Duration::from_hours(100 * 365 * 24);
    let now = tokio::time::Instant::now();
    now.checked_add(timeout.min(CENTURY)).unwrap_or(now)
}
