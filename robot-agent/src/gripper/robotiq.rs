//! The Robotiq 2F-85 / 2F-140 register map and the one place where metres, metres per second
//! and newtons become the gripper's bytes.
//!
//! Modbus TCP carries the same bytes as Modbus RTU, at register 0 (RTU: command at 0x03E8,
//! status at 0x07D0). Bytes are packed high byte first, two to a register.
//! Command (3 registers): byte 0 = rACT (bit 0), rGTO (bit 3), rATR (bit 4), rARD (bit 5);
//! bytes 1–2 reserved; byte 3 = rPR (0 open … 255 closed); byte 4 = rSP; byte 5 = rFR.
//! Status (3 registers): byte 0 = gACT (bit 0), gGTO (bit 3), gSTA (bits 4–5), gOBJ
//! (bits 6–7); byte 2 = gFLT (low nibble); byte 3 = gPR; byte 4 = gPO; byte 5 = gCU.
//!
//! Position bytes map linearly onto the stroke: 0 is fully open, 255 fully closed. Speed and
//! force bytes map linearly onto the model's ranges ([`RobotiqModel`]).

use serde::{Deserialize, Serialize};

/// Registers of each block.
pub const BLOCK_REGISTERS: u16 = 3;

/// Where the two blocks are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegisterMap {
    /// First register of the command block (written with function 16).
    pub command: u16,
    /// First register of the status block (read with function 4).
    pub status: u16,
}

impl RegisterMap {
    /// Modbus TCP: both blocks at register 0.
    pub const TCP: Self = Self {
        command: 0,
        status: 0,
    };
    /// The Modbus RTU addresses, as some gateways expose them over TCP.
    pub const RTU: Self = Self {
        command: 0x03E8,
        status: 0x07D0,
    };
}

/// A gripper model's mechanical ranges (Robotiq datasheets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotiqModel {
    /// The stroke: the opening at position 0, metres.
    pub stroke_m: f64,
    /// Finger speed at speed byte 0, m/s.
    pub min_speed_m_s: f64,
    /// Finger speed at speed byte 255, m/s.
    pub max_speed_m_s: f64,
    /// Grip force at force byte 0, N.
    pub min_force_n: f64,
    /// Grip force at force byte 255, N.
    pub max_force_n: f64,
}

impl RobotiqModel {
    /// 2F-85: 85 mm stroke, 20–150 mm/s, 20–235 N.
    pub const TWO_F_85: Self = Self {
        stroke_m: 0.085,
        min_speed_m_s: 0.020,
        max_speed_m_s: 0.150,
        min_force_n: 20.0,
        max_force_n: 235.0,
    };
    /// 2F-140: 140 mm stroke, 30–250 mm/s, 10–125 N.
    pub const TWO_F_140: Self = Self {
        stroke_m: 0.140,
        min_speed_m_s: 0.030,
        max_speed_m_s: 0.250,
        min_force_n: 10.0,
        max_force_n: 125.0,
    };

    /// The model of a stroke in millimetres (85 or 140).
    #[must_use]
    pub fn from_stroke_mm(stroke_mm: u32) -> Option<Self> {
        match stroke_mm {
            85 => Some(Self::TWO_F_85),
            140 => Some(Self::TWO_F_140),
            _ => None,
        }
    }

    /// The position byte of an opening, `None` outside `[0, stroke_m]` or not finite.
    #[must_use]
    pub fn position_of_width(&self, width_m: f64) -> Option<u8> {
        (width_m.is_finite() && (0.0..=self.stroke_m).contains(&width_m))
            .then(|| (255.0 * (1.0 - width_m / self.stroke_m)).round() as u8)
    }

    /// The opening of a position byte, metres.
    #[must_use]
    pub fn width_of_position(&self, position: u8) -> f64 {
        self.stroke_m * (1.0 - f64::from(position) / 255.0)
    }

    /// The speed byte for `speed_m_s`, clamped to the model's range.
    #[must_use]
    pub fn speed_byte(&self, speed_m_s: f64) -> u8 {
        to_byte(speed_m_s, self.min_speed_m_s, self.max_speed_m_s)
    }

    /// The finger speed of a speed byte, m/s.
    #[must_use]
    pub fn speed_of_byte(&self, byte: u8) -> f64 {
        from_byte(byte, self.min_speed_m_s, self.max_speed_m_s)
    }

    /// The force byte for `force_n`, clamped to the model's range.
    #[must_use]
    pub fn force_byte(&self, force_n: f64) -> u8 {
        to_byte(force_n, self.min_force_n, self.max_force_n)
    }

    /// The grip force of a force byte, newtons.
    #[must_use]
    pub fn force_of_byte(&self, byte: u8) -> f64 {
        from_byte(byte, self.min_force_n, self.max_force_n)
    }

    /// Position bytes per second at a speed byte: the stroke is 255 bytes.
    #[must_use]
    pub fn position_rate_per_s(&self, speed: u8) -> f64 {
        self.speed_of_byte(speed) / self.stroke_m * 255.0
    }
}

fn to_byte(value: f64, lo: f64, hi: f64) -> u8 {
    (255.0 * ((value - lo) / (hi - lo)).clamp(0.0, 1.0)).round() as u8
}

fn from_byte(byte: u8, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * f64::from(byte) / 255.0
}

/// gOBJ: what stopped the fingers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectStatus {
    /// 0: moving toward the requested position.
    Moving,
    /// 1: stopped on contact while opening.
    ContactOpening,
    /// 2: stopped on contact while closing: an object is held.
    HeldClosing,
    /// 3: at the requested position, no object.
    AtPosition,
}

impl ObjectStatus {
    /// The status of gOBJ's two bits.
    #[must_use]
    pub fn from_bits(bits: u8) -> Self {
        match bits & 0b11 {
            0 => Self::Moving,
            1 => Self::ContactOpening,
            2 => Self::HeldClosing,
            _ => Self::AtPosition,
        }
    }

    /// gOBJ's two bits.
    #[must_use]
    pub fn bits(self) -> u8 {
        match self {
            Self::Moving => 0,
            Self::ContactOpening => 1,
            Self::HeldClosing => 2,
            Self::AtPosition => 3,
        }
    }
}

/// The command block.
// One bool per bit of the action request byte, as Robotiq names them.
#[allow(clippy::struct_excessive_bools)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Command {
    /// rACT: activate.
    pub activate: bool,
    /// rGTO: go to the requested position.
    pub go: bool,
    /// rATR: automatic release (emergency).
    pub auto_release: bool,
    /// rARD: automatic release direction, true = opening.
    pub release_opening: bool,
    /// rPR.
    pub position: u8,
    /// rSP.
    pub speed: u8,
    /// rFR.
    pub force: u8,
}

impl Command {
    /// The six bytes.
    #[must_use]
    pub fn to_bytes(self) -> [u8; 6] {
        let action = u8::from(self.activate)
            | u8::from(self.go) << 3
            | u8::from(self.auto_release) << 4
            | u8::from(self.release_opening) << 5;
        [action, 0, 0, self.position, self.speed, self.force]
    }

    /// The command of six bytes.
    #[must_use]
    pub fn from_bytes(b: [u8; 6]) -> Self {
        Self {
            activate: b[0] & 1 != 0,
            go: b[0] & (1 << 3) != 0,
            auto_release: b[0] & (1 << 4) != 0,
            release_opening: b[0] & (1 << 5) != 0,
            position: b[3],
            speed: b[4],
            force: b[5],
        }
    }
}

/// gSTA: activation status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// 0: reset (or automatic release).
    Reset,
    /// 1: activation in progress.
    Activating,
    /// 3: activated.
    Active,
}

/// The status block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status {
    /// gACT: echo of rACT.
    pub activate: bool,
    /// gGTO: echo of rGTO.
    pub go: bool,
    /// gSTA.
    pub activation: Activation,
    /// gOBJ.
    pub object: ObjectStatus,
    /// gFLT.
    pub fault: u8,
    /// gPR: echo of rPR.
    pub requested: u8,
    /// gPO: the fingers' position.
    pub position: u8,
    /// gCU: motor current, about 10 mA per count.
    pub current: u8,
}

impl Status {
    /// The six bytes.
    #[must_use]
    pub fn to_bytes(self) -> [u8; 6] {
        let sta = match self.activation {
            Activation::Reset => 0,
            Activation::Activating => 1,
            Activation::Active => 3,
        };
        let byte0 =
            u8::from(self.activate) | u8::from(self.go) << 3 | sta << 4 | self.object.bits() << 6;
        [
            byte0,
            0,
            self.fault & 0x0F,
            self.requested,
            self.position,
            self.current,
        ]
    }

    /// The status of six bytes.
    #[must_use]
    pub fn from_bytes(b: [u8; 6]) -> Self {
        Self {
            activate: b[0] & 1 != 0,
            go: b[0] & (1 << 3) != 0,
            activation: match (b[0] >> 4) & 0b11 {
                3 => Activation::Active,
                1 | 2 => Activation::Activating,
                _ => Activation::Reset,
            },
            object: ObjectStatus::from_bits(b[0] >> 6),
            fault: b[2] & 0x0F,
            requested: b[3],
            position: b[4],
            current: b[5],
        }
    }
}

/// Registers of six bytes, high byte first.
#[must_use]
pub fn to_registers(b: [u8; 6]) -> [u16; 3] {
    [0, 2, 4].map(|i| u16::from_be_bytes([b[i], b[i + 1]]))
}

/// Six bytes of three registers.
#[must_use]
pub fn from_registers(r: [u16; 3]) -> [u8; 6] {
    let [a, b, c] = r.map(u16::to_be_bytes);
    [a[0], a[1], b[0], b[1], c[0], c[1]]
}

/// Robotiq's description of a gFLT code.
#[must_use]
pub fn describe_fault(code: u8) -> &'static str {
    match code {
        0x00 => "no fault",
        0x05 => "action delayed: activation must complete first",
        0x07 => "the activation bit must be set before the action",
        0x08 => "maximum operating temperature exceeded",
        0x09 => "no communication for at least one second",
        0x0A => "under minimum operating voltage",
        0x0B => "automatic release in progress",
        0x0C => "internal fault",
        0x0D => "activation fault",
        0x0E => "overcurrent triggered",
        0x0F => "automatic release completed",
        _ => "unknown fault",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_map_onto_the_stroke() {
        for model in [RobotiqModel::TWO_F_85, RobotiqModel::TWO_F_140] {
            assert_eq!(model.position_of_width(model.stroke_m), Some(0));
            assert_eq!(model.position_of_width(0.0), Some(255));
            assert_eq!(model.position_of_width(-0.001), None);
            assert_eq!(model.position_of_width(f64::NAN), None);
            assert_eq!(model.position_of_width(model.stroke_m + 0.001), None);
            for p in [0u8, 1, 100, 254, 255] {
                assert_eq!(model.position_of_width(model.width_of_position(p)), Some(p));
            }
        }
        // Half the 85 mm stroke is byte 127.5, rounded up.
        assert_eq!(RobotiqModel::TWO_F_85.position_of_width(0.0425), Some(128));
    }

    #[test]
    fn speed_and_force_clamp_to_the_model() {
        let m = RobotiqModel::TWO_F_85;
        assert_eq!(m.speed_byte(0.0), 0);
        assert_eq!(m.speed_byte(1.0), 255);
        assert_eq!(m.force_byte(235.0), 255);
        assert!((m.speed_of_byte(255) - 0.150).abs() < 1e-12);
    }

    #[test]
    fn blocks_pack_high_byte_first() {
        let command = Command {
            activate: true,
            go: true,
            position: 0xAB,
            speed: 0x12,
            force: 0x34,
            ..Command::default()
        };
        assert_eq!(to_registers(command.to_bytes()), [0x0900, 0x00AB, 0x1234]);
        assert_eq!(
            Command::from_bytes(from_registers([0x0900, 0x00AB, 0x1234])),
            command
        );
        let status = Status {
            activate: true,
            go: true,
            activation: Activation::Active,
            object: ObjectStatus::HeldClosing,
            fault: 0,
            requested: 0xFF,
            position: 0xC0,
            current: 0x20,
        };
        // gACT | gGTO | gSTA = 3 | gOBJ = 2 = 0b1011_1001.
        assert_eq!(to_registers(status.to_bytes()), [0xB900, 0x00FF, 0xC020]);
        assert_eq!(Status::from_bytes(status.to_bytes()), status);
    }
}
