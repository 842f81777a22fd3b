//! RMI on the wire, shared by the driver and the simulator: `\r\n` framing, packet
//! classification by its first key, and the error IDs.

use std::fmt;

use serde::de::{self, MapAccess, Visitor};
use serde_json::{Map, Value};
use tokio::io::{AsyncBufRead, AsyncBufReadExt, AsyncWrite, AsyncWriteExt};

/// The TCP port a controller listens on for `FRC_Connect`.
pub const CONNECT_PORT: u16 = 16001;

/// The longest packet either side accepts, bytes without the `\r\n`. Real packets are a few
/// hundred bytes; the bound keeps a peer that never sends `\r\n` from growing a buffer.
pub const MAX_PACKET_BYTES: usize = 16 * 1024;

/// The most instructions a controller holds at once; a 9th is refused with
/// [`error_id::BUFFER_FULL`].
pub const MAX_OUTSTANDING_INSTRUCTIONS: usize = 8;

/// Error IDs. A controller reports RMIT-nnn as `2556928 + nnn`
/// (the reference's inference from its table). The IDs the reference lists are marked as
/// such; the others follow the same rule for the RMIT numbers of FANUC's table, and only
/// the simulator raises them.
pub mod error_id {
    /// The offset of RMIT-nnn: `ErrorID = RMIT_BASE + nnn`.
    pub const RMIT_BASE: u32 = 2_556_928;
    /// RMIT-002: invalid UTool number.
    pub const INVALID_UTOOL: u32 = RMIT_BASE + 2;
    /// RMIT-003: invalid UFrame number.
    pub const INVALID_UFRAME: u32 = RMIT_BASE + 3;
    /// RMIT-005: invalid speed override.
    pub const INVALID_OVERRIDE: u32 = RMIT_BASE + 5;
    /// RMIT-007 (reference): servo is off.
    pub const SERVO_OFF: u32 = 2_556_935;
    /// RMIT-008 (reference): the teach pendant is enabled.
    pub const PENDANT_ENABLED: u32 = 2_556_936;
    /// RMIT-009: RMI is not running (no `FRC_Initialize` yet, or aborted).
    pub const NOT_RUNNING: u32 = RMIT_BASE + 9;
    /// RMIT-011: the program cannot be resumed (`FRC_Continue` when nothing is paused).
    pub const CANNOT_RESUME: u32 = RMIT_BASE + 11;
    /// RMIT-013: invalid RMI command (unparseable or unknown packets).
    pub const INVALID_COMMAND: u32 = RMIT_BASE + 13;
    /// RMIT-015: invalid controller state (`FRC_Initialize` while already running, an alarm
    /// still active).
    pub const INVALID_STATE: u32 = RMIT_BASE + 15;
    /// RMIT-020: invalid RMI instruction (an instruction the simulator does not execute).
    pub const INVALID_INSTRUCTION: u32 = RMIT_BASE + 20;
    /// RMIT-021: invalid value (a missing or out-of-range field).
    pub const INVALID_VALUE: u32 = RMIT_BASE + 21;
    /// RMIT-023: invalid position data (a target outside the robot's reach or joint limits).
    pub const INVALID_POSITION: u32 = RMIT_BASE + 23;
    /// RMIT-024 (reference): RMI is in HOLD; `FRC_Reset` clears it.
    pub const HOLD: u32 = 2_556_952;
    /// RMIT-026: a client is already connected.
    pub const ALREADY_CONNECTED: u32 = RMIT_BASE + 26;
    /// RMIT-028 (reference): the instruction buffer is full.
    pub const BUFFER_FULL: u32 = 2_556_956;
    /// RMIT-029 (reference): the sequence ID is not the next one.
    pub const BAD_SEQUENCE_ID: u32 = 2_556_957;
}

/// `ErrorID` in FANUC's notation, `RMIT-028`, or the bare number when it is not an RMIT ID.
#[must_use]
pub fn describe_error_id(error_id: u32) -> String {
    match error_id.checked_sub(error_id::RMIT_BASE) {
        Some(n @ 1..=999) => format!("RMIT-{n:03} (ErrorID {error_id})"),
        _ => format!("ErrorID {error_id}"),
    }
}

/// The arm configuration of a Cartesian position (`Configuration` on the wire): which of the
/// inverse-kinematic solutions is meant, and the frames the position is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "PascalCase")]
pub struct Configuration {
    /// The tool frame number.
    #[serde(rename = "UToolNumber")]
    pub utool_number: u8,
    /// The user frame number.
    #[serde(rename = "UFrameNumber")]
    pub uframe_number: u8,
    /// 1 = front (T), 0 = back (B).
    pub front: u8,
    /// 1 = elbow up (U), 0 = down (D).
    pub up: u8,
    /// 1 = left, 0 = right.
    pub left: u8,
    /// 1 = wrist flipped (F), 0 = not flipped (N).
    pub flip: u8,
    /// Turn count of J4.
    pub turn4: i8,
    /// Turn count of J5.
    pub turn5: i8,
    /// Turn count of J6.
    pub turn6: i8,
}

impl Configuration {
    /// "N U T, 0, 0, 0" in the given frames: the usual picking configuration.
    #[must_use]
    pub fn nut(uframe_number: u8, utool_number: u8) -> Self {
        Self {
            utool_number,
            uframe_number,
            front: 1,
            up: 1,
            left: 0,
            flip: 0,
            turn4: 0,
            turn5: 0,
            turn6: 0,
        }
    }
}

/// Why a packet could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The socket failed.
    #[error("reading an RMI packet: {0}")]
    Io(#[from] std::io::Error),
    /// No `\r\n` within [`MAX_PACKET_BYTES`].
    #[error("an RMI packet exceeded {MAX_PACKET_BYTES} bytes without a \\r\\n terminator")]
    TooLong,
}

/// Reads the next `\r\n`-terminated packet, without the terminator; `None` at a clean end of
/// stream. A lone `\n` is part of the packet (JSON whitespace), not a terminator. Not
/// cancel-safe: call it from one task that owns the reader.
pub async fn read_packet<R: AsyncBufRead + Unpin>(
    reader: &mut R,
) -> Result<Option<Vec<u8>>, FrameError> {
    let mut packet = Vec::new();
    loop {
        let budget = (MAX_PACKET_BYTES + 2).saturating_sub(packet.len());
        let read = tokio::io::AsyncReadExt::take(&mut *reader, budget as u64)
            .read_until(b'\n', &mut packet)
            .await?;
        if packet.ends_with(b"\r\n") {
            packet.truncate(packet.len() - 2);
            return Ok(Some(packet));
        }
        if packet.len() > MAX_PACKET_BYTES {
            return Err(FrameError::TooLong);
        }
        if read == 0 {
            return if packet.iter().all(u8::is_ascii_whitespace) {
                Ok(None)
            } else {
                Err(FrameError::Io(std::io::ErrorKind::UnexpectedEof.into()))
            };
        }
    }
}

/// The bytes of `packet` with its `\r\n`. The family key (`Command`, `Communication` or
/// `Instruction`) goes first, as RMI requires; `serde_json` would sort it among the others.
#[must_use]
pub fn encode(packet: &Value) -> Vec<u8> {
    let mut text = String::from("{");
    if let Value::Object(fields) = packet {
        let family = [Kind::Command, Kind::Communication, Kind::Instruction]
            .into_iter()
            .find_map(|k| fields.get_key_value(k.key()));
        let rest = fields
            .iter()
            .filter(|(k, _)| Some(*k) != family.map(|(f, _)| f));
        for (n, (key, value)) in family.into_iter().chain(rest).enumerate() {
            if n > 0 {
                text.push(',');
            }
            text.push_str(&Value::String(key.clone()).to_string());
            text.push(':');
            text.push_str(&value.to_string());
        }
    }
    text.push_str("}\r\n");
    text.into_bytes()
}

/// Writes `packet` (see [`encode`]).
pub async fn write_packet<W: AsyncWrite + Unpin>(
    writer: &mut W,
    packet: &Value,
) -> std::io::Result<()> {
    writer.write_all(&encode(packet)).await?;
    writer.flush().await
}

/// Which of the three packet families a packet belongs to, named by its key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `"Command"`: answered at once.
    Command,
    /// `"Communication"`: connection management and the controller's pushes.
    Communication,
    /// `"Instruction"`: queued motion, answered when executed.
    Instruction,
}

impl Kind {
    /// The JSON key.
    #[must_use]
    pub fn key(self) -> &'static str {
        match self {
            Self::Command => "Command",
            Self::Communication => "Communication",
            Self::Instruction => "Instruction",
        }
    }

    fn from_key(key: &str) -> Option<Self> {
        [Self::Command, Self::Communication, Self::Instruction]
            .into_iter()
            .find(|k| k.key().eq_ignore_ascii_case(key))
    }
}

/// One parsed packet.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    /// The family, from the packet's first key.
    pub kind: Kind,
    /// The value of that key, e.g. `FRC_Initialize`.
    pub name: String,
    /// Every field, the first key included.
    pub fields: Map<String, Value>,
}

/// Why a packet is not an RMI packet.
#[derive(Debug, thiserror::Error)]
pub enum PacketError {
    /// Not a JSON object.
    #[error("not a JSON object: {0}")]
    Json(#[from] serde_json::Error),
    /// The first key is not `Command`, `Communication` or `Instruction`.
    #[error("the first key is {found:?}, not Command, Communication or Instruction")]
    FirstKey {
        /// The first key found (empty for `{}`).
        found: String,
    },
    /// The first key's value is not a string.
    #[error("the value of {key} is not a string")]
    Name {
        /// The key.
        key: &'static str,
    },
}

impl Packet {
    /// Parses one packet (without its `\r\n`).
    pub fn parse(bytes: &[u8]) -> Result<Self, PacketError> {
        let OrderedObject { first_key, fields } = serde_json::from_slice(bytes)?;
        let kind = Kind::from_key(&first_key).ok_or(PacketError::FirstKey { found: first_key })?;
        let name = match Self::lookup(&fields, kind.key()) {
            Some(Value::String(name)) => name.clone(),
            _ => return Err(PacketError::Name { key: kind.key() }),
        };
        Ok(Self { kind, name, fields })
    }

    /// Parses a controller's reply: as [`Packet::parse`], but a reply whose family key is
    /// not first is still classified by the key it has.
    pub fn parse_reply(bytes: &[u8]) -> Result<Self, PacketError> {
        match Self::parse(bytes) {
            Err(PacketError::FirstKey { found }) => {
                let fields: Map<String, Value> = serde_json::from_slice(bytes)?;
                [Kind::Command, Kind::Communication, Kind::Instruction]
                    .into_iter()
                    .find_map(|kind| match Self::lookup(&fields, kind.key()) {
                        Some(Value::String(name)) => Some(Self {
                            kind,
                            name: name.clone(),
                            fields: fields.clone(),
                        }),
                        _ => None,
                    })
                    .ok_or(PacketError::FirstKey { found })
            }
            other => other,
        }
    }

    /// Whether this is the packet `name`, compared case-insensitively (controllers spell
    /// some names with other case, `FRC_GetUFrameUtool`).
    #[must_use]
    pub fn is(&self, name: &str) -> bool {
        self.name.eq_ignore_ascii_case(name)
    }

    /// The field `key`, matched exactly or else case-insensitively.
    #[must_use]
    pub fn field(&self, key: &str) -> Option<&Value> {
        Self::lookup(&self.fields, key)
    }

    fn lookup<'a>(fields: &'a Map<String, Value>, key: &str) -> Option<&'a Value> {
        fields.get(key).or_else(|| {
            fields
                .iter()
                .find(|(k, _)| k.eq_ignore_ascii_case(key))
                .map(|(_, v)| v)
        })
    }

    /// The field `key` as an unsigned integer (controllers may print integers as floats).
    #[must_use]
    pub fn uint(&self, key: &str) -> Option<u64> {
        let value = self.field(key)?;
        value.as_u64().or_else(|| {
            value
                .as_f64()
                .filter(|v| v.fract() == 0.0 && (0.0..=u64::MAX as f64).contains(v))
                .map(|v| v as u64)
        })
    }

    /// `ErrorID`, 0 when absent. When it is not 0 nothing else in the packet is meaningful.
    #[must_use]
    pub fn error_id(&self) -> u32 {
        match self.field("ErrorID") {
            None => 0,
            Some(_) => self
                .uint("ErrorID")
                .and_then(|v| u32::try_from(v).ok())
                .unwrap_or(u32::MAX),
        }
    }

    /// `SequenceID`, when present and a valid unsigned 32-bit number.
    #[must_use]
    pub fn sequence_id(&self) -> Option<u32> {
        self.uint("SequenceID").and_then(|v| u32::try_from(v).ok())
    }
}

/// A JSON object with the name of its first key kept: `serde_json`'s map is sorted, and RMI
/// defines a packet's family by its first key.
struct OrderedObject {
    first_key: String,
    fields: Map<String, Value>,
}

impl<'de> de::Deserialize<'de> for OrderedObject {
    fn deserialize<D: de::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct ObjectVisitor;
        impl<'de> Visitor<'de> for ObjectVisitor {
            type Value = OrderedObject;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<OrderedObject, A::Error> {
                let mut first_key = None;
                let mut fields = Map::new();
                while let Some((key, value)) = map.next_entry::<String, Value>()? {
                    if first_key.is_none() {
                        first_key = Some(key.clone());
                    }
                    fields.insert(key, value);
                }
                Ok(OrderedObject {
                    first_key: first_key.unwrap_or_default(),
                    fields,
                })
            }
        }
        deserializer.deserialize_map(ObjectVisitor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn frames_on_crlf_only() {
        let bytes: &[u8] = b"{\"Command\":\n\"FRC_Reset\"}\r\n{\"Command\":\"FRC_Pause\"}\r\n";
        let mut reader = bytes;
        let first = read_packet(&mut reader).await.unwrap().unwrap();
        assert_eq!(first, b"{\"Command\":\n\"FRC_Reset\"}");
        let second = read_packet(&mut reader).await.unwrap().unwrap();
        assert_eq!(second, b"{\"Command\":\"FRC_Pause\"}");
        assert!(read_packet(&mut reader).await.unwrap().is_none());
    }

    #[tokio::test]
    async fn refuses_an_endless_packet() {
        let bytes = vec![b'x'; MAX_PACKET_BYTES + 10];
        let mut reader = bytes.as_slice();
        assert!(matches!(
            read_packet(&mut reader).await,
            Err(FrameError::TooLong)
        ));
    }

    #[test]
    fn reads_controller_style_replies() {
        // Spaces around colons, exponent floats, and a name in other case.
        let packet = Packet::parse(
            br#"{ "Command" : "FRC_GetUFrameUtool", "ErrorID" : 0.0e0, "UFrameNumber" : 1.0E0 }"#,
        )
        .unwrap();
        assert_eq!(packet.kind, Kind::Command);
        assert!(packet.is("FRC_GetUFrameUTool"));
        assert_eq!(packet.error_id(), 0);
        assert_eq!(packet.uint("uframenumber"), Some(1));
    }

    #[test]
    fn the_first_key_decides_the_family() {
        let err = Packet::parse(br#"{"ErrorID":0,"Command":"FRC_Reset"}"#).unwrap_err();
        assert!(matches!(err, PacketError::FirstKey { found } if found == "ErrorID"));
        assert!(Packet::parse(b"[1,2]").is_err());
        assert!(Packet::parse(br#"{"Instruction":5}"#).is_err());
    }

    #[test]
    fn the_family_key_is_written_first() {
        let packet =
            serde_json::json!({"SequenceID": 3, "ErrorID": 0, "Instruction": "FRC_WaitTime"});
        let bytes = encode(&packet);
        assert!(
            bytes.starts_with(br#"{"Instruction":"FRC_WaitTime","#),
            "{bytes:?}"
        );
        assert!(bytes.ends_with(b"}\r\n"));
        let parsed = Packet::parse(&bytes[..bytes.len() - 2]).unwrap();
        assert_eq!(parsed.kind, Kind::Instruction);
        assert_eq!(parsed.sequence_id(), Some(3));
        let late = br#"{"ErrorID":0,"Instruction":"FRC_WaitTime","SequenceID":3}"#;
        assert!(Packet::parse(late).is_err());
        assert_eq!(Packet::parse_reply(late).unwrap().kind, Kind::Instruction);
    }

    #[test]
    fn error_ids_read_as_rmit_numbers() {
        assert_eq!(
            describe_error_id(error_id::BUFFER_FULL),
            "RMIT-028 (ErrorID 2556956)"
        );
        assert_eq!(error_id::HOLD, error_id::RMIT_BASE + 24);
        assert_eq!(error_id::SERVO_OFF, error_id::RMIT_BASE + 7);
        assert_eq!(describe_error_id(7), "ErrorID 7");
    }
}
