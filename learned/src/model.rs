//! A trained explorer model: its metadata ([`ModelInfo`]) and inference through ort on its
//! pure-Rust tract backend.

use std::path::Path;
use std::sync::{Mutex, Once, OnceLock};

use grasp_planner::render::HeightMap;
use prost::Message;

use crate::input::{CHANNELS, input_channels};
use crate::onnx;

/// The graph's input tensor.
pub const INPUT_NAME: &str = "height_map";
/// The graph's output tensor.
pub const OUTPUT_NAME: &str = "maps";
/// Output maps: start quality (a logit), cos 2φ and sin 2φ of the jaw direction, and the jaw
/// width as a fraction of the stroke.
pub const OUTPUTS: usize = 4;
/// The format tag a model's metadata carries; a file without it is not an explorer model.
pub const FORMAT: &str = "grasp-explorer-1";
/// The largest model file read, bytes (checked before reading).
pub const MAX_MODEL_BYTES: u64 = 16 << 20;

const KEY_FORMAT: &str = "grasp.format";
const KEY_GRIPPER: &str = "grasp.gripper";
const KEY_PIXEL: &str = "grasp.pixel_m";
const KEY_HEIGHT_SCALE: &str = "grasp.height_scale_m";
const KEY_TRAINED_ON: &str = "grasp.trained_on";

/// What a model needs besides its weights, stored in the ONNX metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// The gripper it was trained for.
    pub gripper: String,
    /// The height map's pixel edge, metres.
    pub pixel_m: f64,
    /// Heights are divided by this before they enter the network, metres.
    pub height_scale_m: f32,
    /// What it was trained on (a line for people).
    pub trained_on: String,
}

impl ModelInfo {
    /// The metadata entries.
    #[must_use]
    pub fn to_metadata(&self) -> Vec<onnx::StringStringEntryProto> {
        [
            (KEY_FORMAT, FORMAT.to_owned()),
            (KEY_GRIPPER, self.gripper.clone()),
            (KEY_PIXEL, self.pixel_m.to_string()),
            (KEY_HEIGHT_SCALE, self.height_scale_m.to_string()),
            (KEY_TRAINED_ON, self.trained_on.clone()),
        ]
        .into_iter()
        .map(|(key, value)| onnx::StringStringEntryProto {
            key: key.into(),
            value,
        })
        .collect()
    }

    /// Reads the metadata of an ONNX model's bytes.
    pub fn from_onnx(bytes: &[u8]) -> Result<Self, ModelError> {
        let model =
            onnx::ModelProto::decode(bytes).map_err(|e| ModelError::NotOnnx(e.to_string()))?;
        let get = |key: &str| {
            model
                .metadata_props
                .iter()
                .find(|e| e.key == key)
                .map(|e| e.value.as_str())
        };
        if get(KEY_FORMAT) != Some(FORMAT) {
            return Err(ModelError::NotExplorer);
        }
        let number = |key: &'static str| -> Result<f64, ModelError> {
            get(key)
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v > 0.0)
                .ok_or(ModelError::BadMetadata(key))
        };
        Ok(Self {
            gripper: get(KEY_GRIPPER)
                .filter(|g| !g.is_empty())
                .ok_or(ModelError::BadMetadata(KEY_GRIPPER))?
                .to_owned(),
            pixel_m: number(KEY_PIXEL)?,
            height_scale_m: number(KEY_HEIGHT_SCALE)? as f32,
            trained_on: get(KEY_TRAINED_ON).unwrap_or_default().to_owned(),
        })
    }
}

/// Why a model could not be loaded or run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ModelError {
    /// The file could not be read.
    #[error("cannot read model file {path}: {reason}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        reason: String,
    },
    /// The file is larger than [`MAX_MODEL_BYTES`].
    #[error("model file of {0} bytes is larger than the {MAX_MODEL_BYTES}-byte limit")]
    TooLarge(u64),
    /// The bytes are not an ONNX model.
    #[error("not an ONNX model: {0}")]
    NotOnnx(String),
    /// An ONNX model, but not one of the explorer's.
    #[error("not an explorer model: its metadata has no {KEY_FORMAT} = {FORMAT}")]
    NotExplorer,
    /// A metadata entry is missing or not a positive number.
    #[error("explorer model metadata {0} is missing or invalid")]
    BadMetadata(&'static str),
    /// ort refused the graph or failed to run it.
    #[error("inference runtime: {0}")]
    Runtime(String),
    /// The scene could not be made into the network's input (a region too large for it).
    #[error("scene: {0}")]
    Scene(String),
    /// A model file named for one gripper holds a model trained for another.
    #[error("model file {file}.onnx holds a model trained for gripper {trained_for:?}")]
    WrongGripper {
        /// The file's gripper name.
        file: String,
        /// The gripper in its metadata.
        trained_for: String,
    },
    /// The graph's output is not `[1, OUTPUTS, H, W]` for an `H × W` input.
    #[error("model output has shape {0:?}, expected [1, {OUTPUTS}, H, W]")]
    BadOutput(Vec<i64>),
}

impl<R> From<ort::Error<R>> for ModelError {
    fn from(e: ort::Error<R>) -> Self {
        Self::Runtime(e.to_string())
    }
}

/// Per-pixel start maps of one height map, row-major like it.
#[derive(Debug, Clone, PartialEq)]
pub struct Maps {
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Probability that an ISF run started at the pixel gives a new grasp that lifts.
    pub quality: Vec<f32>,
    /// The jaw direction to start with, radians in the image plane from `+u` toward `+v`
    /// (defined modulo π).
    pub angle_rad: Vec<f32>,
    /// The jaw width to start with, fraction of the stroke.
    pub width_fraction: Vec<f32>,
}

/// A loaded model: its metadata and an ort session over its graph.
pub struct Model {
    info: ModelInfo,
    /// ort's sessions run one call at a time.
    session: Mutex<ort::session::Session>,
    bytes_len: usize,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("info", &self.info)
            .field("bytes", &self.bytes_len)
            .finish_non_exhaustive()
    }
}

/// The process's ort environment, on the tract backend (set once).
fn environment() -> Result<&'static ort::environment::Environment, ModelError> {
    static API: Once = Once::new();
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    API.call_once(|| {
        ort::set_api(ort_tract::api());
    });
    ENV.get_or_init(|| ort::init().build().map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| ModelError::Runtime(e.clone()))
}

impl Model {
    /// Loads a model from ONNX bytes: its metadata, then the graph through ort.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        if bytes.len() as u64 > MAX_MODEL_BYTES {
            return Err(ModelError::TooLarge(bytes.len() as u64));
        }
        let info = ModelInfo::from_onnx(bytes)?;
        // tract only optimises the graph (its fused, vectorised convolutions) when asked; the
        // plain typed graph runs several times slower.
        let session = ort::session::Session::builder(environment()?)?
            .with_optimization_level(ort::session::builder::GraphOptimizationLevel::Level3)?
            .with_intra_threads(1)?
            .commit_from_memory(bytes)?;
        Ok(Self {
            info,
            session: Mutex::new(session),
            bytes_len: bytes.len(),
        })
    }

    /// Loads a model file (its size checked before it is read).
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let read_error = |e: std::io::Error| ModelError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        };
        let len = std::fs::metadata(path).map_err(read_error)?.len();
        if len > MAX_MODEL_BYTES {
            return Err(ModelError::TooLarge(len));
        }
        Self::from_bytes(&std::fs::read(path).map_err(read_error)?)
    }

    /// Its metadata.
    #[must_use]
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The start maps of `map` (rendered at [`ModelInfo::pixel_m`]).
    pub fn predict(&self, map: &HeightMap) -> Result<Maps, ModelError> {
        let (w, h) = (map.width_px as usize, map.height_px as usize);
        let input = input_channels(map, self.info.height_scale_m);
        let tensor = ort::value::Tensor::from_array(([1usize, CHANNELS, h, w], input))?;
        let mut session = self
            .session
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let outputs = session.run(ort::inputs![tensor])?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>()?;
        let dims: Vec<i64> = shape.iter().copied().collect();
        if dims != [1, OUTPUTS as i64, h as i64, w as i64] {
            return Err(ModelError::BadOutput(dims));
        }
        let n = w * h;
        let quality = data[..n]
            .iter()
            .map(|&z| 1.0 / (1.0 + (-z).exp()))
            .collect();
        let angle_rad = (0..n)
            .map(|i| 0.5 * data[2 * n + i].atan2(data[n + i]))
            .collect();
        let width_fraction = data[3 * n..4 * n]
            .iter()
            .map(|v| v.clamp(0.0, 1.0))
            .collect();
        Ok(Maps {
            width_px: map.width_px,
            height_px: map.height_px,
            quality,
            angle_rad,
            width_fraction,
        })
    }
}
