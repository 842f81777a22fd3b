//! The gripper simulator from the wire up: Modbus TCP frames built by hand (MBAP header,
//! function 16 writes and function 4 reads) over a plain `TcpStream`.

use std::net::SocketAddr;
use std::time::Duration;

use grasp_agent::gripper::RobotiqModel;
use grasp_agent::gripper::sim::{GripperSim, GripperSimConfig};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const UNIT_ID: u8 = 9;

async fn start(time_scale: f64) -> GripperSim {
    GripperSim::start(GripperSimConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        time_scale,
        activation_s: 0.5,
        ..GripperSimConfig::default()
    })
    .await
    .expect("the simulator starts")
}

struct Raw {
    stream: TcpStream,
    transaction: u16,
}

impl Raw {
    async fn connect(sim: &GripperSim) -> Self {
        Self {
            stream: TcpStream::connect(sim.addr()).await.expect("connect"),
            transaction: 0,
        }
    }

    /// Sends one request PDU in an MBAP frame; the response PDU.
    async fn call(&mut self, pdu: &[u8]) -> Vec<u8> {
        self.transaction += 1;
        let length = u16::try_from(pdu.len() + 1).expect("short PDU");
        let mut frame = Vec::new();
        frame.extend_from_slice(&self.transaction.to_be_bytes());
        frame.extend_from_slice(&[0, 0]); // protocol 0: Modbus
        frame.extend_from_slice(&length.to_be_bytes());
        frame.push(UNIT_ID);
        frame.extend_from_slice(pdu);
        self.stream.write_all(&frame).await.expect("send");

        let mut header = [0u8; 7];
        let read =
            tokio::time::timeout(Duration::from_secs(5), self.stream.read_exact(&mut header));
        read.await.expect("a response in time").expect("read");
        assert_eq!(
            header[0..2],
            self.transaction.to_be_bytes(),
            "transaction echoed"
        );
        assert_eq!(header[2..4], [0, 0]);
        assert_eq!(header[6], UNIT_ID);
        let mut response = vec![0u8; usize::from(u16::from_be_bytes([header[4], header[5]])) - 1];
        self.stream.read_exact(&mut response).await.expect("read");
        response
    }

    /// Function 16 at `addr` with `words`; the response PDU.
    async fn write(&mut self, addr: u16, words: &[u16]) -> Vec<u8> {
        let count = u16::try_from(words.len()).expect("few words");
        let mut pdu = vec![0x10];
        pdu.extend_from_slice(&addr.to_be_bytes());
        pdu.extend_from_slice(&count.to_be_bytes());
        pdu.push(u8::try_from(words.len() * 2).expect("few words"));
        for w in words {
            pdu.extend_from_slice(&w.to_be_bytes());
        }
        self.call(&pdu).await
    }

    /// Function 4 at `addr`, `count` registers; the response PDU.
    async fn read(&mut self, addr: u16, count: u16) -> Vec<u8> {
        let mut pdu = vec![0x04];
        pdu.extend_from_slice(&addr.to_be_bytes());
        pdu.extend_from_slice(&count.to_be_bytes());
        self.call(&pdu).await
    }

    /// The six status bytes.
    async fn status(&mut self) -> [u8; 6] {
        let response = self.read(0, 3).await;
        assert_eq!(
            response[..2],
            [0x04, 6],
            "function 4, six bytes: {response:?}"
        );
        response[2..8].try_into().expect("six bytes")
    }

    /// Polls the status until `done`, within five seconds.
    async fn status_until(&mut self, done: impl Fn([u8; 6]) -> bool) -> [u8; 6] {
        for _ in 0..500 {
            let status = self.status().await;
            if done(status) {
                return status;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        panic!("the status never got there: {:?}", self.status().await);
    }
}

fn g_sta(status: [u8; 6]) -> u8 {
    (status[0] >> 4) & 0b11
}

fn g_obj(status: [u8; 6]) -> u8 {
    status[0] >> 6
}

#[tokio::test]
async fn activation_then_a_close_on_an_object_in_raw_frames() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    assert_eq!(g_sta(raw.status().await), 0, "reset at power-up");

    // Write zeros, then rACT: the response echoes address and count.
    assert_eq!(raw.write(0, &[0, 0, 0]).await, [0x10, 0, 0, 0, 3]);
    assert_eq!(raw.write(0, &[0x0100, 0, 0]).await, [0x10, 0, 0, 0, 3]);
    assert_eq!(g_sta(raw.status().await), 1, "activating");
    let active = raw.status_until(|s| g_sta(s) == 3).await;
    assert_eq!(active[0] & 1, 1, "gACT");

    // An object 40 mm wide; close fully (rPR 255) at full speed and force.
    sim.set_object_width_m(Some(0.040));
    raw.write(0, &[0x0900, 0x00FF, 0xFFFF]).await;
    let moving = raw.status().await;
    assert_eq!(g_obj(moving), 0, "moving: {moving:?}");
    assert_eq!(moving[3], 0xFF, "gPR echoes rPR");
    let held = raw.status_until(|s| g_obj(s) != 0).await;
    assert_eq!(g_obj(held), 2, "contact while closing: {held:?}");
    let expected = RobotiqModel::TWO_F_85.position_of_width(0.040).unwrap();
    assert!(
        held[4].abs_diff(expected) <= 1,
        "gPO {} at the object, {expected} expected",
        held[4]
    );
    assert!(held[5] > 0, "a held object draws current");
}

#[tokio::test]
async fn addresses_outside_the_blocks_are_modbus_exceptions() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    // Illegal data address (0x02): reads past the status block, writes past the command block.
    assert_eq!(raw.read(1, 3).await, [0x84, 0x02]);
    assert_eq!(raw.read(0x07D0, 3).await, [0x84, 0x02]);
    assert_eq!(raw.write(2, &[0, 0]).await, [0x90, 0x02]);
    assert_eq!(raw.write(100, &[0]).await, [0x90, 0x02]);
    // Illegal function (0x01): coils are not part of the map.
    assert_eq!(raw.call(&[0x01, 0, 0, 0, 1]).await, [0x81, 0x01]);
    // The connection still serves.
    assert_eq!(raw.read(1, 2).await[..2], [0x04, 4]);
}

#[tokio::test]
async fn go_before_activation_is_a_fault() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    raw.write(0, &[0x0800, 0x00FF, 0xFFFF]).await;
    assert_eq!(raw.status().await[2], 0x07, "gFLT: activation bit first");
}
