//! Fuzzing what a Modbus client can send the simulated gripper: request PDUs of every
//! function code (the map's 3, 4, 6 and 16, and others), at addresses in and around both
//! register blocks and anywhere, with quantities from 0 past Modbus's 125, register values
//! of every bit pattern, and arbitrary bytes. Every case returns in time and allocates in
//! proportion to its requests; every answer is the request's function with a normal
//! response, or its exception (0x01 illegal function, 0x02 illegal data address, 0x03
//! illegal data value); and the simulator still serves a status read afterwards.
//!
//! `GRASP_FUZZ_CASES=N` runs N cases per property instead of the default.
#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

#[path = "../../planner/tests/fuzz_support/mod.rs"]
mod fuzz_support;
mod modbus_raw;

use fuzz_support::{bounded, config};
use modbus_raw::{Raw, start};
use proptest::prelude::*;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (each starts a simulator).
const CASES: u32 = 256;

/// An address in a block, at its edges, or anywhere.
fn address() -> impl Strategy<Value = u16> {
    prop_oneof![
        4 => 0..6u16,
        1 => 995..1006u16,
        1 => 1995..2006u16,
        1 => any::<u16>(),
    ]
}

/// One request PDU.
fn request() -> impl Strategy<Value = Vec<u8>> {
    let read = (
        prop::sample::select(&[1u8, 2, 3, 4][..]),
        address(),
        0..130u16,
    )
        .prop_map(|(function, addr, count)| {
            let mut pdu = vec![function];
            pdu.extend_from_slice(&addr.to_be_bytes());
            pdu.extend_from_slice(&count.to_be_bytes());
            pdu
        });
    let write_one = (address(), any::<u16>()).prop_map(|(addr, value)| {
        let mut pdu = vec![0x06];
        pdu.extend_from_slice(&addr.to_be_bytes());
        pdu.extend_from_slice(&value.to_be_bytes());
        pdu
    });
    let write_many =
        (address(), prop::collection::vec(any::<u16>(), 1..8)).prop_map(|(addr, words)| {
            let mut pdu = vec![0x10];
            pdu.extend_from_slice(&addr.to_be_bytes());
            pdu.extend_from_slice(&(words.len() as u16).to_be_bytes());
            pdu.push((words.len() * 2) as u8);
            for w in words {
                pdu.extend_from_slice(&w.to_be_bytes());
            }
            pdu
        });
    prop_oneof![
        3 => read,
        2 => write_one,
        3 => write_many,
        1 => prop::collection::vec(any::<u8>(), 1..12),
    ]
}

/// Sends `requests` to a fresh simulator and checks every answer and that it still serves.
fn exchange(requests: &[Vec<u8>]) {
    let input: Vec<u8> = requests.concat();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    bounded("GripperSim", &input, || {
        runtime.block_on(async {
            let sim = start(0.0).await;
            let mut raw = Raw::connect(&sim).await;
            for pdu in requests {
                let Some(answer) = raw.try_call(pdu).await else {
                    // A frame the codec cannot decode closes the connection.
                    raw = Raw::connect(&sim).await;
                    continue;
                };
                let function = pdu[0];
                if answer[0] == function | 0x80 {
                    assert_eq!(answer.len(), 2, "{pdu:?} → {answer:?}");
                    assert!((1..=3).contains(&answer[1]), "{pdu:?} → {answer:?}");
                } else {
                    assert_eq!(answer[0], function, "{pdu:?} → {answer:?}");
                }
            }
            let status = raw.read(0, 3).await;
            assert_eq!(status[..2], [0x04, 6], "{status:?}");
        });
    });
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn requests_of_every_kind_are_answered_or_refused(
        requests in prop::collection::vec(request(), 1..24),
    ) {
        exchange(&requests);
    }
}
