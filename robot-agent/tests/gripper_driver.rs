//! The Robotiq 2F driver against the simulated gripper, over Modbus TCP on loopback.

#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use grasp_agent::gripper::driver::Robotiq2fConfig;
use grasp_agent::gripper::robotiq::RegisterMap;
use grasp_agent::gripper::sim::{GripperSim, GripperSimConfig};
use grasp_agent::gripper::{Gripper, GripperError, JawMove, ObjectStatus, Robotiq2f, RobotiqModel};

const T: Duration = Duration::from_secs(5);

async fn pair(
    model: RobotiqModel,
    registers: RegisterMap,
    time_scale: f64,
) -> (GripperSim, Robotiq2f) {
    let sim = GripperSim::start(GripperSimConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        model,
        registers,
        time_scale,
        activation_s: 0.5,
    })
    .await
    .unwrap();
    let config = Robotiq2fConfig {
        addr: sim.addr(),
        unit_id: 9,
        registers,
        model,
    };
    let driver = Robotiq2f::connect(config, T).await.unwrap();
    (sim, driver)
}

/// A simulator and a driver that has activated it.
async fn activated(
    model: RobotiqModel,
    registers: RegisterMap,
    time_scale: f64,
) -> (GripperSim, Robotiq2f) {
    let (sim, mut driver) = pair(model, registers, time_scale).await;
    driver.activate(T).await.unwrap();
    (sim, driver)
}

/// A jaw move to `width_m` at `speed_m_s` with 50 N.
fn to_width(width_m: f64, speed_m_s: f64) -> JawMove {
    JawMove {
        width_m,
        speed_m_s,
        force_n: 50.0,
    }
}

/// Within one position count of `expected_m`.
fn assert_width(width_m: f64, expected_m: f64, model: RobotiqModel) {
    let count_m = model.stroke_m / 255.0;
    assert!(
        (width_m - expected_m).abs() <= count_m,
        "{width_m} m, {expected_m} m expected"
    );
}

#[tokio::test]
async fn closing_on_an_object_stops_at_its_width_and_detects_it() {
    let model = RobotiqModel::TWO_F_85;
    let (sim, mut gripper) = activated(model, RegisterMap::TCP, 0.05).await;
    let open = gripper.state(T).await.unwrap();
    assert!(open.active);
    assert_width(open.width_m, model.stroke_m, model);

    sim.set_object_width_m(Some(0.032));
    let held = gripper.close(0.15, 100.0, T).await.unwrap();
    assert!(held.holds_object(), "{held:?}");
    assert_width(held.width_m, 0.032, model);
    assert_width(sim.state().width_m, 0.032, model);

    // The object slips out: the fingers close on to the end.
    sim.set_object_width_m(None);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let after = gripper.state(T).await.unwrap();
    assert_eq!(after.object, ObjectStatus::AtPosition, "{after:?}");
    assert_width(after.width_m, 0.0, model);
}

#[tokio::test]
async fn closing_on_nothing_closes_fully_without_an_object() {
    let model = RobotiqModel::TWO_F_140;
    let (_sim, mut gripper) = activated(model, RegisterMap::TCP, 0.05).await;
    let closed = gripper.close(0.25, 50.0, T).await.unwrap();
    assert_eq!(closed.object, ObjectStatus::AtPosition);
    assert!(!closed.holds_object());
    assert_width(closed.width_m, 0.0, model);
    let half = to_width(0.07, 0.25);
    let opened = gripper.move_jaws(half, T).await.unwrap();
    assert_eq!(opened.object, ObjectStatus::AtPosition);
    assert_width(opened.width_m, 0.07, model);
}

#[tokio::test]
async fn the_fingers_move_at_the_commanded_speed() {
    // 85 mm at 150 mm/s is 0.57 s; at 20 mm/s 4.25 s. A fifth of that in wall time.
    let model = RobotiqModel::TWO_F_85;
    let (_sim, mut gripper) = activated(model, RegisterMap::TCP, 0.2).await;
    let started = Instant::now();
    gripper.close(0.150, 20.0, T).await.unwrap();
    let fast = started.elapsed();
    let started = Instant::now();
    gripper.open(0.020, 20.0, T).await.unwrap();
    let slow = started.elapsed();
    // Lower bounds are the physics; the upper bounds leave room for a loaded machine.
    assert!(fast >= Duration::from_millis(110), "{fast:?}");
    assert!(slow >= Duration::from_millis(840), "{slow:?}");
    assert!(
        fast < Duration::from_secs(1) && slow < Duration::from_secs(4),
        "{fast:?} {slow:?}"
    );
}

#[tokio::test]
async fn the_rtu_register_addresses_work_too() {
    let model = RobotiqModel::TWO_F_85;
    let (sim, mut gripper) = activated(model, RegisterMap::RTU, 0.01).await;
    sim.set_object_width_m(Some(0.05));
    assert!(gripper.close(0.1, 50.0, T).await.unwrap().holds_object());
}

#[tokio::test]
async fn bad_requests_are_refused_before_the_wire() {
    let model = RobotiqModel::TWO_F_85;
    let (_sim, mut gripper) = pair(model, RegisterMap::TCP, 0.01).await;
    let too_wide = to_width(0.1, 0.1);
    assert!(matches!(
        gripper.move_jaws(too_wide, T).await,
        Err(GripperError::InvalidArgument {
            field: "width_m",
            ..
        })
    ));
    // Before activation a move is refused by the driver, not sent.
    assert!(matches!(
        gripper.close(0.1, 50.0, T).await,
        Err(GripperError::NotActive { .. })
    ));
}

#[tokio::test]
async fn a_driver_on_the_wrong_addresses_gets_the_exception() {
    let model = RobotiqModel::TWO_F_85;
    let (sim, _right) = pair(model, RegisterMap::TCP, 0.01).await;
    let config = Robotiq2fConfig {
        addr: sim.addr(),
        unit_id: 9,
        registers: RegisterMap::RTU,
        model,
    };
    let mut wrong = Robotiq2f::connect(config, T).await.unwrap();
    let err = wrong.state(T).await.unwrap_err();
    assert!(
        matches!(
            err,
            GripperError::Exception {
                code: tokio_modbus::ExceptionCode::IllegalDataAddress,
                ..
            }
        ),
        "{err:?}"
    );
}

#[tokio::test]
async fn a_timed_out_move_leaves_the_driver_usable() {
    let model = RobotiqModel::TWO_F_85;
    let (_sim, mut gripper) = activated(model, RegisterMap::TCP, 1.0).await;
    // 85 mm at 20 mm/s takes over four seconds.
    let err = gripper
        .close(0.020, 20.0, Duration::from_millis(100))
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            GripperError::Timeout {
                operation: "moving the jaws",
                ..
            }
        ),
        "{err:?}"
    );
    let state = gripper.state(T).await.unwrap();
    assert_eq!(state.object, ObjectStatus::Moving);
    assert!(state.width_m < model.stroke_m);
}

#[tokio::test]
async fn an_object_wider_than_the_opening_is_not_between_the_fingers() {
    let model = RobotiqModel::TWO_F_85;
    let (sim, mut gripper) = activated(model, RegisterMap::TCP, 0.01).await;
    let narrow = to_width(0.02, 0.15);
    gripper.move_jaws(narrow, T).await.unwrap();
    sim.set_object_width_m(Some(0.05));
    let closed = gripper.close(0.15, 50.0, T).await.unwrap();
    assert_eq!(closed.object, ObjectStatus::AtPosition, "{closed:?}");
    assert_width(closed.width_m, 0.0, model);
}
