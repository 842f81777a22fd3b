//! The RMI simulator from the wire up: raw JSON over TCP, as a controller's client sends it.

mod common;

use std::time::{Duration, Instant};

use common::{
    Raw, linear, linear_ending, read_xyzwpr, rmi_config, start_rmi, start_rmi_with, wait_time,
};
use grasp_agent::rmi::sim::RmiSim;
use grasp_agent::rmi::wire::error_id;

/// A simulator and a session executing a 30 s `FRC_WaitTime` (sequence ID 1).
async fn moving() -> (RmiSim, Raw) {
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut raw = Raw::initialized(&sim).await;
    raw.send(&wait_time(1, 30.0)).await;
    assert_eq!(raw.status().await["RMIMotionStatus"], 1);
    (sim, raw)
}

/// `xyzwpr` moved down by `mm`.
fn lowered(mut xyzwpr: [f64; 6], mm: f64) -> [f64; 6] {
    xyzwpr[2] -= mm;
    xyzwpr
}

/// Sends a zero-length `FRC_WaitTime` and checks that it is executed.
async fn assert_executes(raw: &mut Raw, sequence_id: u32) {
    let done = raw.call(&wait_time(sequence_id, 0.0)).await;
    assert_eq!(done["Instruction"], "FRC_WaitTime", "{done}");
    assert_eq!(done["ErrorID"], 0, "{done}");
    assert_eq!(done["SequenceID"], sequence_id, "{done}");
}

#[tokio::test]
async fn connect_names_the_session_port_then_closes_and_one_client_at_a_time() {
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut connect = Raw::connect(sim.connect_addr()).await;
    let reply = connect.call(r#"{"Communication":"FRC_Connect"}"#).await;
    assert_eq!(reply["Communication"], "FRC_Connect");
    assert_eq!(reply["ErrorID"], 0);
    assert_eq!(reply["PortNumber"], sim.session_addr().port());
    assert!(reply["MajorVersion"].is_u64());
    assert!(
        connect.recv_or_closed().await.is_none(),
        "the connect port closes"
    );

    let mut session = Raw::connect(sim.session_addr()).await;
    let status = session.call(r#"{"Command":"FRC_GetStatus"}"#).await;
    assert_eq!(status["ErrorID"], 0, "{status}");
    assert_eq!(status["NextSequenceID"], 1);

    // While a session is open, a second client is turned away on both ports.
    let mut second = Raw::connect(sim.connect_addr()).await;
    let refused = second.call(r#"{"Communication":"FRC_Connect"}"#).await;
    assert_eq!(refused["ErrorID"], error_id::ALREADY_CONNECTED);
    let mut intruder = Raw::connect(sim.session_addr()).await;
    intruder.send(r#"{"Command":"FRC_GetStatus"}"#).await;
    assert!(intruder.recv_or_closed().await.is_none());

    let bye = session.call(r#"{"Communication":"FRC_Disconnect"}"#).await;
    assert_eq!(bye["ErrorID"], 0);
    assert!(session.recv_or_closed().await.is_none());
}

#[tokio::test]
async fn initialize_needs_the_pendant_off_servo_on_and_comes_before_motion() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut raw = Raw::session(&sim).await;
    let init = r#"{"Command":"FRC_Initialize","GroupMask":1}"#;

    let early = raw.call(&wait_time(1, 0.0)).await;
    assert_eq!(early["ErrorID"], error_id::NOT_RUNNING, "{early}");

    sim.with_controller(|c, _| c.pendant_enabled = true);
    assert_eq!(raw.call(init).await["ErrorID"], error_id::PENDANT_ENABLED);
    sim.with_controller(|c, _| {
        c.pendant_enabled = false;
        c.servo_ready = false;
    });
    assert_eq!(raw.call(init).await["ErrorID"], error_id::SERVO_OFF);
    sim.with_controller(|c, _| c.servo_ready = true);
    let reply = raw.call(init).await;
    assert_eq!(reply["ErrorID"], 0);
    assert_eq!(reply["GroupMask"], 1);

    assert_executes(&mut raw, 1).await;
}

#[tokio::test]
async fn a_motion_is_answered_when_it_has_been_executed() {
    // 100 mm at 200 mm/s is 0.5 s of motion, 0.25 s of wall time at this scale.
    let sim = start_rmi(rmi_config(0.5)).await;
    let mut raw = Raw::initialized(&sim).await;
    let target = lowered(read_xyzwpr(&mut raw).await, 100.0);

    let sent = Instant::now();
    raw.send(&linear(1, target, 200)).await;
    // Commands are answered while the motion runs.
    let status = raw.status().await;
    assert_eq!(status["Command"], "FRC_GetStatus");
    assert_eq!(status["RMIMotionStatus"], 1);
    assert_eq!(status["NextSequenceID"], 2);
    let reply = raw.recv().await;
    let elapsed = sent.elapsed();
    assert_eq!(reply["Instruction"], "FRC_LinearMotion");
    assert_eq!(reply["ErrorID"], 0);
    assert_eq!(reply["SequenceID"], 1);
    assert!(
        elapsed >= Duration::from_millis(240),
        "answered after {elapsed:?}"
    );
    assert!(
        elapsed < Duration::from_secs(2),
        "answered after {elapsed:?}"
    );

    let end = read_xyzwpr(&mut raw).await;
    for (got, want) in end.iter().zip(target) {
        assert!(
            (got - want).abs() < 1e-3,
            "ended at {end:?}, not {target:?}"
        );
    }
}

#[tokio::test]
async fn a_sequence_gap_holds_until_reset_and_continue() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut raw = Raw::initialized(&sim).await;

    let gap = raw.call(&wait_time(2, 0.0)).await;
    assert_eq!(gap["ErrorID"], error_id::BAD_SEQUENCE_ID, "{gap}");
    let held = raw.call(&wait_time(1, 0.0)).await;
    assert_eq!(held["ErrorID"], error_id::HOLD, "{held}");
    let status = raw.status().await;
    assert_eq!(status["ProgramStatus"], 1, "paused in HOLD: {status}");

    assert_eq!(raw.call(r#"{"Command":"FRC_Reset"}"#).await["ErrorID"], 0);
    assert_eq!(
        raw.call(r#"{"Command":"FRC_Continue"}"#).await["ErrorID"],
        0
    );
    assert_executes(&mut raw, 1).await;
}

#[tokio::test]
async fn a_ninth_outstanding_instruction_is_refused_buffer_full() {
    let sim = start_rmi(rmi_config(1.0)).await;
    let mut raw = Raw::initialized(&sim).await;
    for sequence_id in 1..=8 {
        raw.send(&wait_time(sequence_id, 30.0)).await;
    }
    let sent = Instant::now();
    let ninth = raw.call(&wait_time(9, 30.0)).await;
    assert_eq!(ninth["ErrorID"], error_id::BUFFER_FULL, "{ninth}");
    assert!(sent.elapsed() < Duration::from_secs(2), "refused at once");
    // The eight still run; aborting drops them without replies.
    assert_eq!(raw.call(r#"{"Command":"FRC_Abort"}"#).await["ErrorID"], 0);
    assert_eq!(raw.status().await["ProgramStatus"], 2, "aborted");
}

#[tokio::test]
async fn unreachable_targets_are_refused() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut raw = Raw::initialized(&sim).await;
    let far = raw
        .call(&linear(1, [3000.0, 0.0, 300.0, 180.0, 0.0, 0.0], 200))
        .await;
    assert_eq!(far["ErrorID"], error_id::INVALID_POSITION, "{far}");
    let absurd = raw
        .call(&linear(
            1,
            [1e308, -1e308, 1e300, 1e308, -1e300, 7e307],
            200,
        ))
        .await;
    assert_eq!(absurd["ErrorID"], error_id::INVALID_POSITION, "{absurd}");
    let joints = r#"{"Instruction":"FRC_JointMotionJRep","SequenceID":1,"JointAngle":{"J1":200.0,"J2":0.0,"J3":0.0,"J4":0.0,"J5":-90.0,"J6":0.0},"SpeedType":"Percent","Speed":50,"TermType":"FINE","TermValue":0}"#;
    let beyond = raw.call(joints).await;
    assert_eq!(beyond["ErrorID"], error_id::INVALID_POSITION, "{beyond}");
    // A refused target does not use up its sequence ID.
    let status = raw.status().await;
    assert_eq!(status["NextSequenceID"], 1, "{status}");
}

#[tokio::test]
async fn malformed_packets_are_answered_and_the_session_goes_on() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut raw = Raw::initialized(&sim).await;
    for bad in [
        "{not json",
        r#"{"ErrorID":0,"Command":"FRC_Reset"}"#,
        "[1, 2, 3]",
        r#"{"Command":17}"#,
    ] {
        let reply = raw.call(bad).await;
        assert_eq!(reply["Command"], "Unknown", "{bad} → {reply}");
        assert_eq!(reply["ErrorID"], error_id::INVALID_COMMAND);
    }
    // Values a clock cannot hold are refused, not fatal.
    let forever = raw.call(&wait_time(1, 1e300)).await;
    assert_eq!(forever["ErrorID"], error_id::INVALID_VALUE, "{forever}");
    let unknown = raw.call(r#"{"Command":"FRC_MakeCoffee"}"#).await;
    assert_eq!(unknown["ErrorID"], error_id::INVALID_COMMAND);
    // Spaces around colons and a name in other case are still RMI.
    let status = raw.call(r#"{ "Command" : "frc_getstatus" }"#).await;
    assert_eq!(status["ErrorID"], 0, "{status}");
    assert_executes(&mut raw, 1).await;
}

#[tokio::test]
async fn an_injected_drop_closes_the_connection_and_the_controller_serves_again() {
    let sim = start_rmi_with(0.01, |c| c.faults.drop_after_instructions = Some(2)).await;
    let mut raw = Raw::initialized(&sim).await;
    assert_eq!(raw.call(&wait_time(1, 0.0)).await["ErrorID"], 0);
    raw.send(&wait_time(2, 0.0)).await;
    assert!(
        raw.recv_or_closed().await.is_none(),
        "dropped on the second"
    );

    // The controller stopped RMI with the connection; a new session initializes again.
    let mut again = Raw::initialized(&sim).await;
    assert_executes(&mut again, 1).await;
}

#[tokio::test]
async fn an_alarm_mid_motion_pushes_a_system_fault_and_needs_reset() {
    let sim = start_rmi_with(0.2, |c| c.faults.alarm_during_sequence_id = Some(1)).await;
    let mut raw = Raw::initialized(&sim).await;
    let sent = Instant::now();
    raw.send(&wait_time(1, 1.0)).await;
    raw.send(&wait_time(2, 1.0)).await;
    let fault = raw.recv().await;
    assert_eq!(fault["Communication"], "FRC_SystemFault", "{fault}");
    assert_eq!(fault["SequenceID"], 1);
    let elapsed = sent.elapsed();
    // Halfway through the first 0.2 s of wall time, not at once.
    assert!(elapsed >= Duration::from_millis(100), "{elapsed:?}");

    let error = raw.call(r#"{"Command":"FRC_ReadError","Count":1}"#).await;
    assert!(
        error["ErrorData"].as_str().unwrap().starts_with("SRVO-"),
        "{error}"
    );
    let init = r#"{"Command":"FRC_Initialize","GroupMask":1}"#;
    assert_eq!(raw.call(init).await["ErrorID"], error_id::INVALID_STATE);
    assert_eq!(raw.call(r#"{"Command":"FRC_Reset"}"#).await["ErrorID"], 0);
    assert_eq!(raw.call(init).await["ErrorID"], 0);
    // The queued instruction was dropped: nothing but this reply comes.
    let done = raw.call(&wait_time(1, 0.0)).await;
    assert_eq!(done["Instruction"], "FRC_WaitTime", "{done}");
    assert_eq!(done["SequenceID"], 1);
}

#[tokio::test]
async fn an_idle_session_is_terminated() {
    let sim = start_rmi_with(0.01, |c| c.idle_timeout_s = 0.2).await;
    let mut raw = Raw::session(&sim).await;
    let push = raw.recv().await;
    assert_eq!(push["Communication"], "FRC_Terminate");
    assert!(raw.recv_or_closed().await.is_none());
}

#[tokio::test]
async fn digital_io_follows_the_cell() {
    let sim = start_rmi(rmi_config(0.01)).await;
    let mut raw = Raw::session(&sim).await;
    sim.with_controller(|c, _| c.set_din(81, true));
    let din = raw
        .call(r#"{"Command":"FRC_ReadDIN","PortNumber":81}"#)
        .await;
    assert_eq!(din["PortValue"], 1, "{din}");
    let dout = raw
        .call(r#"{"Command":"FRC_WriteDOUT","PortNumber":82,"PortValue":"ON"}"#)
        .await;
    assert_eq!(dout["ErrorID"], 0);
    assert!(sim.with_controller(|c, _| c.dout(82)));
    let bad = raw
        .call(r#"{"Command":"FRC_WriteDOUT","PortNumber":82,"PortValue":"MAYBE"}"#)
        .await;
    assert_eq!(bad["ErrorID"], error_id::INVALID_VALUE);
}

#[tokio::test]
async fn a_cnt_motion_last_in_the_queue_waits_for_the_next() {
    // 20 mm at 200 mm/s: 0.1 s of motion, 10 ms of wall time.
    let sim = start_rmi(rmi_config(0.1)).await;
    let mut raw = Raw::initialized(&sim).await;
    let start = read_xyzwpr(&mut raw).await;
    let down = lowered(start, 20.0);
    raw.send(&linear_ending(1, down, 200, "CNT")).await;
    let early = raw.recv_within(Duration::from_millis(200)).await;
    assert!(
        early.is_none(),
        "a trailing CNT motion completed: {early:?}"
    );
    raw.send(&linear(2, start, 200)).await;
    let first = raw.recv().await;
    assert_eq!(first["SequenceID"], 1, "{first}");
    let second = raw.recv().await;
    assert_eq!(second["SequenceID"], 2, "{second}");
    let bad = raw.call(&linear_ending(3, down, 200, "SOMETIMES")).await;
    assert_eq!(bad["ErrorID"], error_id::INVALID_VALUE, "{bad}");
}

#[tokio::test]
async fn an_alarm_raised_by_the_cell_reaches_the_client_and_only_that_client() {
    let (sim, mut raw) = moving().await;
    sim.raise_alarm("SRVO-001 Operator panel E-stop");
    let fault = raw.recv().await;
    assert_eq!(fault["Communication"], "FRC_SystemFault", "{fault}");
    assert_eq!(fault["SequenceID"], 1);
    assert_eq!(raw.status().await["ServoReady"], 0);
    drop(raw);

    // Raised with nobody connected, it is the controller's state, not a push.
    sim.raise_alarm("SRVO-002 Teach pendant E-stop");
    let mut next = Raw::session(&sim).await;
    assert!(next.recv_within(Duration::from_millis(100)).await.is_none());
    let error = next.call(r#"{"Command":"FRC_ReadError","Count":1}"#).await;
    assert_eq!(error["ErrorData"], "SRVO-002 Teach pendant E-stop");
}

#[tokio::test]
async fn dropping_the_simulator_ends_its_session() {
    let (sim, mut raw) = moving().await;
    drop(sim);
    assert!(raw.recv_or_closed().await.is_none());
}
