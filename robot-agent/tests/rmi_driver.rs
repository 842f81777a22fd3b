//! The RMI driver against the simulated controller, over TCP on loopback.

#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

mod common;

use std::time::{Duration, Instant};

use common::{REPLY_TIMEOUT, rmi_config, start_rmi, start_rmi_with};
use grasp_agent::rmi::sim::RmiSim;
use grasp_agent::rmi::wire::error_id;
use grasp_agent::rmi::{Motion, Recovery, RmiDriver, RmiError, Stop, Termination};
use grasp_agent::robot::Robot;
use grasp_planner::math::Pose;
use grasp_planner::reach::Joints;
use nalgebra::{UnitQuaternion, Vector3};

const T: Duration = REPLY_TIMEOUT;

async fn ready(sim: &RmiSim) -> RmiDriver {
    let mut driver = RmiDriver::connect(sim.connect_addr(), T).await.unwrap();
    driver.initialize(T).await.unwrap();
    driver.set_uframe_utool(0, 1, T).await.unwrap();
    driver
}

/// Queues `motion` to end FINE and waits for it; its sequence ID.
async fn run(driver: &mut RmiDriver, motion: &Motion) -> u32 {
    let id = driver.queue(motion, Termination::Fine, T).await.unwrap();
    driver.wait(id, T).await.unwrap();
    id
}

/// A joint move to the planner's `joints` at `speed_percent`.
fn to_joints(joints: Joints, speed_percent: u8) -> Motion {
    Motion::Joints {
        joints,
        speed_percent,
    }
}

/// `joints` with J1 turned by `degrees`.
fn turned(mut joints: Joints, degrees: f64) -> Joints {
    joints[0] += degrees.to_radians();
    joints
}

fn linear(uframe_from_tool: Pose) -> Motion {
    Motion::Linear {
        uframe_from_tool,
        speed_m_s: 0.5,
    }
}

#[tokio::test]
async fn a_linear_move_reads_back_as_the_pose_sent() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut driver = ready(&sim).await;
    let start = driver.read_cartesian(T).await.unwrap().uframe_from_tool;
    // Moved and turned about the tool's own axes, in metres and radians.
    let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.1, -0.15, 0.3));
    let target = Pose::from_parts(
        (start.translation.vector + Vector3::new(0.05, -0.03, -0.04)).into(),
        start.rotation * turn,
    );
    assert_eq!(run(&mut driver, &linear(target)).await, 1);

    let read = driver.read_cartesian(T).await.unwrap();
    assert_eq!(read.configuration.utool_number, 1);
    let offset_m = (read.uframe_from_tool.translation.vector - target.translation.vector).norm();
    let angle_rad = read.uframe_from_tool.rotation.angle_to(&target.rotation);
    assert!(offset_m < 1e-6, "{offset_m} m away");
    assert!(angle_rad < 1e-6, "{angle_rad} rad away");

    // The joints the controller reports put the tool there, by the planner's kinematics.
    let joints = driver.read_joints(T).await.unwrap();
    let model = grasp_planner::RobotModel::lr_mate_200id_7l(Pose::identity(), 0.15);
    let forward = model.forward_flange(&joints) * model.flange_from_tool;
    assert!((forward.translation.vector - target.translation.vector).norm() < 1e-6);
    driver.close(T).await.unwrap();
}

#[tokio::test]
async fn the_driver_waits_rather_than_send_a_ninth_instruction() {
    // Each joint move of 10° at 10 % of J1's 370 °/s takes 0.27 s, 27 ms of wall time.
    let sim = start_rmi(rmi_config(0.1)).await;
    let mut driver = ready(&sim).await;
    let home = driver.read_joints(T).await.unwrap();
    let started = Instant::now();
    let mut ids = Vec::new();
    for k in 1..=12 {
        let joints = turned(home, 10.0 * f64::from(k % 2));
        let motion = to_joints(joints, 10);
        ids.push(driver.queue(&motion, Termination::Fine, T).await.unwrap());
        assert!(
            driver.outstanding() <= 8,
            "{} outstanding",
            driver.outstanding()
        );
        if k == 9 {
            // The ninth waited for the first to finish.
            assert!(
                started.elapsed() >= Duration::from_millis(25),
                "{:?}",
                started.elapsed()
            );
        }
    }
    assert_eq!(ids, (1..=12).collect::<Vec<_>>());
    driver.wait_idle(T).await.unwrap();
    assert_eq!(driver.outstanding(), 0);
}

#[tokio::test]
async fn a_refused_target_stops_motion_until_recovered() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut driver = ready(&sim).await;
    let start = driver.read_cartesian(T).await.unwrap().uframe_from_tool;
    let far = Pose::translation(2.5, 0.0, 0.0) * start;
    let id = driver
        .queue(&linear(far), Termination::Fine, T)
        .await
        .unwrap();
    match driver.wait(id, T).await {
        Err(RmiError::Stopped(Stop::Refused { error_id, .. })) => {
            assert_eq!(error_id, error_id::INVALID_POSITION);
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(matches!(
        driver.queue(&linear(start), Termination::Fine, T).await,
        Err(RmiError::Stopped(_))
    ));
    assert_eq!(driver.recover(T).await.unwrap(), Recovery::Continued);
    let near = Pose::translation(0.0, 0.0, -0.02) * start;
    assert_eq!(
        run(&mut driver, &linear(near)).await,
        1,
        "the refused ID is the controller's next"
    );
}

#[tokio::test]
async fn a_system_fault_is_recovered_by_abort_and_initialize() {
    let sim = start_rmi_with(0.01, |c| c.faults.alarm_during_sequence_id = Some(2)).await;
    let mut driver = ready(&sim).await;
    let start = driver.read_cartesian(T).await.unwrap().uframe_from_tool;
    let down = Pose::translation(0.0, 0.0, -0.05) * start;
    let first = driver
        .queue(&linear(down), Termination::Fine, T)
        .await
        .unwrap();
    let second = driver
        .queue(&linear(start), Termination::Fine, T)
        .await
        .unwrap();
    driver.wait(first, T).await.unwrap();
    match driver.wait(second, T).await {
        Err(RmiError::Stopped(Stop::SystemFault { sequence_id })) => {
            assert_eq!(sequence_id, Some(2));
        }
        other => panic!("expected a system fault, got {other:?}"),
    }
    assert_eq!(driver.recover(T).await.unwrap(), Recovery::Reinitialized);
    assert_eq!(run(&mut driver, &linear(start)).await, 1);
}

#[tokio::test]
async fn a_dropped_connection_fails_the_wait_and_a_new_session_works() {
    let sim = start_rmi_with(0.01, |c| c.faults.drop_after_instructions = Some(1)).await;
    let mut driver = ready(&sim).await;
    let joints = driver.read_joints(T).await.unwrap();
    let motion = to_joints(joints, 50);
    let id = driver.queue(&motion, Termination::Fine, T).await.unwrap();
    assert!(matches!(
        driver.wait(id, T).await,
        Err(RmiError::Closed { .. } | RmiError::Stopped(Stop::Disconnected))
    ));
    assert!(matches!(
        driver.status(T).await,
        Err(RmiError::Closed { .. })
    ));

    let mut again = ready(&sim).await;
    run(&mut again, &motion).await;
}

#[tokio::test]
async fn refusals_name_the_command_and_error() {
    let sim = start_rmi_with(0.01, |c| c.pendant_enabled = true).await;
    let mut driver = RmiDriver::connect(sim.connect_addr(), T).await.unwrap();
    let err = driver.initialize(T).await.unwrap_err();
    assert!(
        matches!(err, RmiError::Rejected { command: "FRC_Initialize", error_id } if error_id == error_id::PENDANT_ENABLED),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "FRC_Initialize refused: RMIT-008 (ErrorID 2556936)"
    );
    let status = driver.status(T).await.unwrap();
    assert!(status.pendant_enabled);
    let bad_speed = Motion::Linear {
        uframe_from_tool: Pose::identity(),
        speed_m_s: f64::NAN,
    };
    assert!(matches!(
        driver.queue(&bad_speed, Termination::Fine, T).await,
        Err(RmiError::InvalidArgument {
            field: "speed_m_s",
            ..
        })
    ));
}

#[tokio::test]
async fn digital_io_and_override_go_through() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut driver = ready(&sim).await;
    sim.with_controller(|c, _| c.set_din(81, true));
    assert!(driver.read_din(81, T).await.unwrap());
    assert!(!driver.read_din(83, T).await.unwrap());
    driver.write_dout(82, true, T).await.unwrap();
    assert!(sim.with_controller(|c, _| c.dout(82)));
    driver.set_override(50, T).await.unwrap();
    assert_eq!(driver.status(T).await.unwrap().override_percent, 50);
}

#[tokio::test]
async fn closing_frees_the_controller_for_the_next_client() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let driver = ready(&sim).await;
    driver.close(T).await.unwrap();
    let mut next = ready(&sim).await;
    assert_eq!(next.status(T).await.unwrap().next_sequence_id, 1);
}

#[tokio::test]
async fn a_timeout_names_the_command() {
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut driver = ready(&sim).await;
    let joints = driver.read_joints(T).await.unwrap();
    let far = turned(joints, 57.0);
    let motion = to_joints(far, 1);
    let id = driver.queue(&motion, Termination::Fine, T).await.unwrap();
    let err = driver
        .wait(id, Duration::from_millis(50))
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            RmiError::Timeout {
                command: "instruction completion",
                ..
            }
        ),
        "{err:?}"
    );
}

#[tokio::test]
async fn a_pushed_terminate_ends_the_session() {
    let sim = start_rmi_with(0.01, |c| c.idle_timeout_s = 0.1).await;
    let mut driver = ready(&sim).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let err = driver.status(T).await.unwrap_err();
    match &err {
        RmiError::Closed { detail, .. } => assert!(detail.contains("FRC_Terminate"), "{err}"),
        other => panic!("expected a closed session, got {other:?}"),
    }
    // Closing an ended session is not an error; the controller takes the next client.
    driver.close(T).await.unwrap();
    ready(&sim).await.close(T).await.unwrap();
}

#[tokio::test]
async fn a_refusal_behind_running_motions_lets_them_finish() {
    // The first two moves take 0.27 s each; the third is refused at once.
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut driver = ready(&sim).await;
    let home = driver.read_joints(T).await.unwrap();
    let to = |joints| to_joints(joints, 10);
    let first = driver
        .queue(&to(turned(home, 10.0)), Termination::Fine, T)
        .await
        .unwrap();
    let second = driver.queue(&to(home), Termination::Fine, T).await.unwrap();
    let mut beyond = home;
    beyond[0] = 3.5;
    let third = driver
        .queue(&to(beyond), Termination::Fine, T)
        .await
        .unwrap();
    driver.wait(first, T).await.unwrap();
    driver.wait(second, T).await.unwrap();
    assert!(matches!(
        driver.wait(third, T).await,
        Err(RmiError::Stopped(Stop::Refused { error_id, .. })) if error_id == error_id::INVALID_POSITION
    ));
    assert_eq!(driver.recover(T).await.unwrap(), Recovery::Continued);
    assert_eq!(
        run(&mut driver, &to(turned(home, 10.0))).await,
        3,
        "the refused ID is sent again"
    );
}

/// Dips the tool by `depth_m` and comes back, through the trait alone, as the pick loop
/// will; the pose reached at the bottom.
async fn dip<R: Robot>(robot: &mut R, depth_m: f64) -> Result<Pose, R::Error> {
    let start = robot.tool_pose(T).await?;
    let below = Pose::translation(0.0, 0.0, -depth_m) * start;
    robot.move_to(&linear(below), T).await?;
    let reached = robot.tool_pose(T).await?;
    robot.set_digital_output(82, true, T).await?;
    robot.move_to(&linear(start), T).await?;
    Ok(reached)
}

#[tokio::test]
async fn the_driver_serves_the_robot_trait() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut driver = ready(&sim).await;
    let start = Robot::tool_pose(&mut driver, T).await.unwrap();
    let reached = dip(&mut driver, 0.08).await.unwrap();
    let depth_m = start.translation.vector.z - reached.translation.vector.z;
    assert!((depth_m - 0.08).abs() < 1e-6, "dipped {depth_m} m");
    assert!(sim.with_controller(|c, _| c.dout(82)));
    let back = Robot::tool_pose(&mut driver, T).await.unwrap();
    assert!((back.translation.vector - start.translation.vector).norm() < 1e-6);
}

#[tokio::test]
async fn a_fault_while_waiting_for_buffer_space_ends_the_wait() {
    // Eight slow moves fill the buffer; the cell's emergency stop then ends the ninth's wait.
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut driver = ready(&sim).await;
    let home = driver.read_joints(T).await.unwrap();
    for k in 1..=8 {
        let joints = turned(home, 5.0 * f64::from(k));
        driver
            .queue(&to_joints(joints, 1), Termination::Fine, T)
            .await
            .unwrap();
    }
    let started = Instant::now();
    let back = to_joints(home, 1);
    let ninth = driver.queue(&back, Termination::Fine, T);
    let (result, ()) = tokio::join!(ninth, async {
        tokio::time::sleep(Duration::from_millis(100)).await;
        sim.raise_alarm("SRVO-001 Operator panel E-stop");
    });
    assert!(
        matches!(
            result,
            Err(RmiError::Stopped(Stop::SystemFault {
                sequence_id: Some(1)
            }))
        ),
        "{result:?}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
}
