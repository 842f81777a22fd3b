//! Fixtures shared by the integration tests: simulators on 127.0.0.1 with free ports, and a
//! raw RMI client that speaks JSON over a plain `TcpStream`.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::Duration;

use grasp_agent::rmi::sim::{RmiSim, RmiSimConfig};
use grasp_agent::rmi::wire::error_id;
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

/// How long any single reply may take in a test before it fails.
pub const REPLY_TIMEOUT: Duration = Duration::from_secs(5);

/// A simulator configuration on loopback with free ports, motions `time_scale` as long.
pub fn rmi_config(time_scale: f64) -> RmiSimConfig {
    RmiSimConfig {
        connect_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        session_port: 0,
        time_scale,
        ..RmiSimConfig::default()
    }
}

/// Starts the simulator with `rmi_config(time_scale)` changed by `change`.
pub async fn start_rmi_with(time_scale: f64, change: impl FnOnce(&mut RmiSimConfig)) -> RmiSim {
    let mut config = rmi_config(time_scale);
    change(&mut config);
    start_rmi(config).await
}

/// Starts the simulator.
pub async fn start_rmi(config: RmiSimConfig) -> RmiSim {
    RmiSim::start(config).await.expect("the simulator starts")
}

/// A raw RMI connection: packets are written and read as text.
pub struct Raw {
    reader: BufReader<tokio::net::tcp::OwnedReadHalf>,
    writer: tokio::net::tcp::OwnedWriteHalf,
}

impl Raw {
    /// Opens a TCP connection to `addr`.
    pub async fn connect(addr: SocketAddr) -> Self {
        let stream = TcpStream::connect(addr).await.expect("TCP connect");
        let (r, w) = stream.into_split();
        Self {
            reader: BufReader::new(r),
            writer: w,
        }
    }

    /// `FRC_Connect` on the connect port, then a connection to the session port it names.
    /// A controller still closing the previous client's session is asked again.
    pub async fn session(sim: &RmiSim) -> Self {
        let mut reply = Value::Null;
        for _ in 0..100 {
            let mut connect = Self::connect(sim.connect_addr()).await;
            reply = connect.call(r#"{"Communication":"FRC_Connect"}"#).await;
            if reply["ErrorID"] != error_id::ALREADY_CONNECTED {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert_eq!(reply["ErrorID"], 0, "{reply}");
        let port = reply["PortNumber"].as_u64().expect("PortNumber") as u16;
        Self::connect(SocketAddr::from(([127, 0, 0, 1], port))).await
    }

    /// A session that has sent `FRC_Initialize`.
    pub async fn initialized(sim: &RmiSim) -> Self {
        let mut raw = Self::session(sim).await;
        let reply = raw
            .call(r#"{"Command":"FRC_Initialize","GroupMask":1}"#)
            .await;
        assert_eq!(reply["ErrorID"], 0, "{reply}");
        raw
    }

    /// Sends `text` and its `\r\n`.
    pub async fn send(&mut self, text: &str) {
        self.send_bytes(format!("{text}\r\n").as_bytes()).await;
    }

    /// Sends bytes as they are.
    pub async fn send_bytes(&mut self, bytes: &[u8]) {
        self.writer.write_all(bytes).await.expect("send");
    }

    /// The next packet, or `None` when the peer closed the connection.
    pub async fn recv_or_closed(&mut self) -> Option<Value> {
        let mut line = Vec::new();
        let read = tokio::time::timeout(REPLY_TIMEOUT, self.reader.read_until(b'\n', &mut line))
            .await
            .expect("a reply within the timeout");
        match read {
            Ok(0) | Err(_) => None,
            Ok(_) => {
                assert!(line.ends_with(b"\r\n"), "packets end with \\r\\n: {line:?}");
                let family_first = [
                    &b"{\"Command\""[..],
                    b"{\"Communication\"",
                    b"{\"Instruction\"",
                ]
                .iter()
                .any(|key| line.starts_with(key));
                assert!(
                    family_first,
                    "the family key comes first: {}",
                    String::from_utf8_lossy(&line)
                );
                Some(serde_json::from_slice(&line).expect("a JSON reply"))
            }
        }
    }

    /// The next packet if one comes within `wait`.
    pub async fn recv_within(&mut self, wait: Duration) -> Option<Value> {
        let mut byte = [0u8; 1];
        let peeked = tokio::time::timeout(wait, self.reader.get_mut().peek(&mut byte)).await;
        match peeked {
            Ok(_) => self.recv_or_closed().await,
            Err(_) if !self.reader.buffer().is_empty() => self.recv_or_closed().await,
            Err(_) => None,
        }
    }

    /// The next packet.
    pub async fn recv(&mut self) -> Value {
        self.recv_or_closed()
            .await
            .expect("a packet, not a closed connection")
    }

    /// `FRC_GetStatus`, checked for `ErrorID` 0.
    pub async fn status(&mut self) -> Value {
        let status = self.call(r#"{"Command":"FRC_GetStatus"}"#).await;
        assert_eq!(status["ErrorID"], 0, "{status}");
        status
    }

    /// Sends `text` and returns the next packet.
    pub async fn call(&mut self, text: &str) -> Value {
        self.send(text).await;
        self.recv().await
    }
}

/// A `FRC_WaitTime` instruction of `seconds`.
pub fn wait_time(sequence_id: u32, seconds: f64) -> String {
    format!(r#"{{"Instruction":"FRC_WaitTime","SequenceID":{sequence_id},"Time":{seconds}}}"#)
}

/// A `FRC_LinearMotion` to XYZWPR at `speed_mm_s`, ending FINE.
pub fn linear(sequence_id: u32, xyzwpr: [f64; 6], speed_mm_s: u32) -> String {
    linear_ending(sequence_id, xyzwpr, speed_mm_s, "FINE")
}

/// A `FRC_LinearMotion` to XYZWPR at `speed_mm_s`, ending with `term_type`.
pub fn linear_ending(
    sequence_id: u32,
    xyzwpr: [f64; 6],
    speed_mm_s: u32,
    term_type: &str,
) -> String {
    let [x, y, z, w, p, r] = xyzwpr;
    format!(
        concat!(
            r#"{{"Instruction":"FRC_LinearMotion","SequenceID":{},"#,
            r#""Configuration":{{"UToolNumber":1,"UFrameNumber":0,"Front":1,"Up":1,"Left":0,"Flip":0,"Turn4":0,"Turn5":0,"Turn6":0}},"#,
            r#""Position":{{"X":{},"Y":{},"Z":{},"W":{},"P":{},"R":{},"Ext1":0.0,"Ext2":0.0,"Ext3":0.0}},"#,
            r#""SpeedType":"mmSec","Speed":{},"TermType":"{}","TermValue":0}}"#
        ),
        sequence_id, x, y, z, w, p, r, speed_mm_s, term_type
    )
}

/// The tool's XYZWPR as `FRC_ReadCartesianPosition` reports it.
pub async fn read_xyzwpr(raw: &mut Raw) -> [f64; 6] {
    let reply = raw
        .call(r#"{"Command":"FRC_ReadCartesianPosition","Group":1}"#)
        .await;
    assert_eq!(reply["ErrorID"], 0, "{reply}");
    ["X", "Y", "Z", "W", "P", "R"].map(|k| reply["Position"][k].as_f64().expect(k))
}
