//! Fuzzing what a client can send the simulated controller: `Controller::handle` (and with
//! it `Packet::parse`) on arbitrary bytes, on RMI packets of every family with known and
//! unknown names and fields of every JSON type at extreme values (huge and tiny numbers,
//! negative sequence IDs, speeds past 16 bits, positions at 1e308), and on such packets
//! damaged. Every case returns in time, allocates in proportion to its input, never panics,
//! answers with packets whose family key comes first, and leaves the controller answering
//! `FRC_GetStatus`.
//!
//! `GRASP_FUZZ_CASES=N` runs N cases per property instead of the default.
#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

#[path = "../../planner/tests/fuzz_support/mod.rs"]
mod fuzz_support;

use fuzz_support::{ByteEdit, bounded, byte_edits, config, damage};
use grasp_agent::rmi::sim::{Controller, RmiSimConfig};
use grasp_agent::rmi::wire::{self, Packet};
use proptest::prelude::*;
use serde_json::{Map, Value, json};
use tokio::time::Instant;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (each case is one small packet, but
/// motion packets run the inverse kinematics along a line).
const CASES: u32 = 1024;

/// Sends `packets` to a fresh, initialized controller within the bounds and checks what
/// comes back and that it still serves.
fn exchange(packets: &[Vec<u8>]) {
    let mut controller = Controller::new(RmiSimConfig {
        time_scale: 0.0,
        ..RmiSimConfig::default()
    });
    let init = controller.handle(
        br#"{"Command":"FRC_Initialize","GroupMask":1}"#,
        Instant::now(),
    );
    assert_eq!(init.packets[0]["ErrorID"], 0);
    for bytes in packets {
        let out = bounded("Controller::handle", bytes, || {
            controller.handle(bytes, Instant::now())
        });
        for packet in &out.packets {
            let encoded = wire::encode(packet);
            let parsed = Packet::parse(&encoded[..encoded.len() - 2]);
            assert!(parsed.is_ok(), "answered {packet}, not an RMI packet");
        }
    }
    let status = controller.handle(br#"{"Command":"FRC_GetStatus"}"#, Instant::now());
    assert_eq!(status.packets.last().unwrap()["ErrorID"], 0, "{status:?}");
}

/// Numbers a controller should never see: ordinary ones, 16-bit and 32-bit edges, huge,
/// tiny and negative ones.
fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        4 => (-1000.0..1000.0f64).prop_map(|v| json!(v)),
        2 => (0..20u64).prop_map(|v| json!(v)),
        2 => prop::sample::select(&[
            65535.0, 65536.0, 4_294_967_295.0, 4_294_967_296.0, -1.0, 1e308, -1e308, 1e-308,
            5e-324, 0.5, 1e19, 1.7e308,
        ][..]).prop_map(|v| json!(v)),
        1 => any::<i64>().prop_map(|v| json!(v)),
        1 => any::<u64>().prop_map(|v| json!(v)),
    ]
}

/// Any JSON value, shallow.
fn value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        4 => number(),
        1 => Just(Value::Null),
        1 => any::<bool>().prop_map(Value::Bool),
        2 => prop::sample::select(&["ON", "OFF", "mmSec", "Percent", "CNT", "FINE", "", "x"][..])
            .prop_map(|s| json!(s)),
    ];
    leaf.prop_recursive(2, 16, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(Value::Array),
            prop::collection::btree_map(field_name(), inner, 0..10)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Field names RMI uses, and others.
fn field_name() -> impl Strategy<Value = String> {
    prop_oneof![
        8 => prop::sample::select(&[
            "SequenceID", "Position", "Configuration", "JointAngle", "X", "Y", "Z", "W", "P", "R",
            "J1", "J5", "Speed", "SpeedType", "TermType", "TermValue", "Time", "PortNumber",
            "PortValue", "Value", "UFrameNumber", "UToolNumber", "GroupMask", "Group", "Count",
            "Front", "Up", "Flip",
        ][..]).prop_map(str::to_owned),
        1 => "[A-Za-z]{0,8}",
    ]
}

/// A packet of a family (or none) with a known or unknown name and random fields; position
/// and joint bodies are filled with numbers often enough to reach the kinematics.
fn packet() -> impl Strategy<Value = Vec<u8>> {
    let family = prop::sample::select(&["Command", "Instruction", "Communication", "Other"][..]);
    let name = prop_oneof![
        8 => prop::sample::select(&[
            "FRC_Initialize", "FRC_Abort", "FRC_Pause", "FRC_Continue", "FRC_Reset",
            "FRC_GetStatus", "FRC_ReadError", "FRC_SetUFrameUTool", "FRC_GetUFrameUTool",
            "FRC_ReadCartesianPosition", "FRC_ReadJointAngles", "FRC_ReadDIN", "FRC_WriteDOUT",
            "FRC_SetOverRide", "FRC_LinearMotion", "FRC_JointMotion", "FRC_JointMotionJRep",
            "FRC_WaitTime", "FRC_LinearRelative", "FRC_Disconnect", "FRC_Connect",
        ][..]).prop_map(str::to_owned),
        1 => "[A-Za-z_]{0,12}",
    ];
    let xyzwpr = prop::collection::vec(number(), 6);
    (
        family,
        name,
        prop::collection::btree_map(field_name(), value(), 0..8),
        xyzwpr,
    )
        .prop_map(|(family, name, fields, xyzwpr)| {
            let mut body: Map<String, Value> = fields.into_iter().collect();
            let keys = ["X", "Y", "Z", "W", "P", "R"];
            let position: Map<String, Value> = keys
                .iter()
                .map(|k| (*k).to_owned())
                .zip(xyzwpr.clone())
                .collect();
            body.insert("Position".into(), Value::Object(position));
            let joints = ["J1", "J2", "J3", "J4", "J5", "J6"];
            let angles: Map<String, Value> =
                joints.iter().map(|k| (*k).to_owned()).zip(xyzwpr).collect();
            body.insert("JointAngle".into(), Value::Object(angles));
            let mut packet = Map::new();
            packet.insert(family.to_owned(), json!(name));
            packet.extend(body);
            let bytes = wire::encode(&Value::Object(packet));
            bytes[..bytes.len() - 2].to_vec()
        })
}

/// A well-formed motion instruction (sequence ID 1, a valid speed) to any target: what
/// reaches the kinematics and the timing.
fn motion() -> impl Strategy<Value = Vec<u8>> {
    let kind = prop::sample::select(
        &[
            ("FRC_LinearMotion", "mmSec"),
            ("FRC_LinearMotion", "InchMin"),
            ("FRC_LinearMotion", "mSec"),
            ("FRC_JointMotion", "Percent"),
            ("FRC_JointMotionJRep", "Percent"),
            ("FRC_JointMotionJRep", "Time"),
        ][..],
    );
    let coordinate = prop_oneof![
        6 => -900.0..900.0f64,
        1 => prop::sample::select(&[0.0, 1e308, -1e308, 5e-324, 180.0, -180.0, 90.0][..]),
    ];
    (
        kind,
        prop::collection::vec(coordinate, 6),
        1..=100u16,
        prop::sample::select(&["FINE", "CNT", "CR"][..]),
    )
        .prop_map(|((name, speed_type), c, speed, term)| {
            let packet = json!({
                "Instruction": name, "SequenceID": 1,
                "Configuration": {"UToolNumber": 1, "UFrameNumber": 0, "Front": 1, "Up": 1,
                    "Left": 0, "Flip": 0, "Turn4": 0, "Turn5": 0, "Turn6": 0},
                "Position": {"X": c[0], "Y": c[1], "Z": c[2], "W": c[3], "P": c[4], "R": c[5]},
                "JointAngle": {"J1": c[0] / 5.0, "J2": c[1] / 10.0, "J3": c[2] / 10.0,
                    "J4": c[3], "J5": c[4] / 8.0, "J6": c[5]},
                "SpeedType": speed_type, "Speed": speed, "TermType": term, "TermValue": 50,
            });
            let bytes = wire::encode(&packet);
            bytes[..bytes.len() - 2].to_vec()
        })
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn motions_to_any_target_are_executed_or_refused(bytes in motion()) {
        let mut controller = Controller::new(RmiSimConfig {
            time_scale: 0.0,
            ..RmiSimConfig::default()
        });
        controller.handle(br#"{"Command":"FRC_Initialize","GroupMask":1}"#, Instant::now());
        let out = bounded("Controller::handle", &bytes, || {
            controller.handle(&bytes, Instant::now())
        });
        // At time scale 0 a FINE motion is answered at once; a blending one that is last in
        // the queue waits, and a refusal is answered at once.
        let answers: Vec<&Value> = out.packets.iter().filter(|p| p["SequenceID"] == 1).collect();
        prop_assert!(answers.len() <= 1, "{answers:?}");
        let blends = !bytes.windows(6).any(|w| w == b"\"FINE\"");
        prop_assert!(answers.len() == 1 || blends, "a FINE motion went unanswered");
        let joints = controller.joints(Instant::now());
        prop_assert!(joints.iter().all(|q| q.is_finite()), "{joints:?}");
    }

    #[test]
    fn arbitrary_bytes_are_answered(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        exchange(&[bytes]);
    }

    #[test]
    fn packets_of_every_shape_are_answered(packets in prop::collection::vec(packet(), 1..12)) {
        exchange(&packets);
    }

    #[test]
    fn damaged_packets_are_answered(
        packets in prop::collection::vec((packet(), byte_edits()), 1..6),
    ) {
        let damaged: Vec<Vec<u8>> = packets
            .into_iter()
            .map(|(bytes, edits): (Vec<u8>, Vec<ByteEdit>)| damage(bytes, &edits))
            .collect();
        exchange(&damaged);
    }
}
