//! A raw Modbus TCP client for the tests: MBAP frames built by hand over a plain
//! `TcpStream`, and the gripper simulator on loopback.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::Duration;

use grasp_agent::gripper::sim::{GripperSim, GripperSimConfig};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// The unit ID the tests address (the simulator answers any).
pub const UNIT_ID: u8 = 9;

/// The simulator on a free loopback port, activation 0.5 s, motions `time_scale` as long.
pub async fn start(time_scale: f64) -> GripperSim {
    GripperSim::start(GripperSimConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        time_scale,
        activation_s: 0.5,
        ..GripperSimConfig::default()
    })
    .await
    .expect("the simulator starts")
}

/// One Modbus TCP connection.
pub struct Raw {
    stream: TcpStream,
    transaction: u16,
}

impl Raw {
    /// Connects to the simulator.
    pub async fn connect(sim: &GripperSim) -> Self {
        Self {
            stream: TcpStream::connect(sim.addr()).await.expect("connect"),
            transaction: 0,
        }
    }

    /// Sends one request PDU in an MBAP frame; the response PDU, or `None` when the
    /// simulator closed the connection (as it does on a frame it cannot decode).
    pub async fn try_call(&mut self, pdu: &[u8]) -> Option<Vec<u8>> {
        self.transaction = self.transaction.wrapping_add(1);
        let length = u16::try_from(pdu.len() + 1).ok()?;
        let mut frame = Vec::new();
        frame.extend_from_slice(&self.transaction.to_be_bytes());
        frame.extend_from_slice(&[0, 0, length.to_be_bytes()[0], length.to_be_bytes()[1]]);
        frame.push(UNIT_ID);
        frame.extend_from_slice(pdu);
        self.stream.write_all(&frame).await.ok()?;
        let mut header = [0u8; 7];
        let read =
            tokio::time::timeout(Duration::from_secs(5), self.stream.read_exact(&mut header));
        read.await.expect("a response or a close in time").ok()?;
        let length = usize::from(u16::from_be_bytes([header[4], header[5]]));
        let mut response = vec![0u8; length.checked_sub(1)?];
        self.stream.read_exact(&mut response).await.ok()?;
        Some(response)
    }

    /// Sends one request PDU in an MBAP frame; the response PDU.
    pub async fn call(&mut self, pdu: &[u8]) -> Vec<u8> {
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
    pub async fn write(&mut self, addr: u16, words: &[u16]) -> Vec<u8> {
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
    pub async fn read(&mut self, addr: u16, count: u16) -> Vec<u8> {
        let mut pdu = vec![0x04];
        pdu.extend_from_slice(&addr.to_be_bytes());
        pdu.extend_from_slice(&count.to_be_bytes());
        self.call(&pdu).await
    }

    /// The six status bytes.
    pub async fn status(&mut self) -> [u8; 6] {
        let response = self.read(0, 3).await;
        assert_eq!(
            response[..2],
            [0x04, 6],
            "function 4, six bytes: {response:?}"
        );
        response[2..8].try_into().expect("six bytes")
    }

    /// Polls the status until `done`, within five seconds.
    pub async fn status_until(&mut self, done: impl Fn([u8; 6]) -> bool) -> [u8; 6] {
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
