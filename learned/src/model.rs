//! A trained explorer model: its metadata ([`ModelInfo`]) and inference through ort on its
//! pure-Rust tract backend.

use std::path::Path;
use std::sync::{Arc, Mutex, Once, OnceLock};

use grasp_planner::render::HeightMap;
use prost::Message;

use crate::input::{CHANNELS, input_channels};
use crate::net::Fcn;
use crate::onnx;
use rayon::prelude::*;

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
/// Row strips one image's inference is split into, run in parallel, one ort session each.
/// A fixed number, not the machine's thread count: each strip reads the input rows its
/// outputs' receptive fields cover, so its rows are exactly what the whole image gives, and
/// the answer does not depend on how many threads run the strips.
pub const INFERENCE_STRIPS: usize = 2;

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

/// Per-pixel start maps of one height map, row-major like it. A model whose receptive field is
/// known computes only the pixels whose field lies inside the image (those at least half the
/// field from its edges: the region [`crate::input::render_scene`] frames within its border);
/// nearer the edge every map is zero.
#[derive(Debug, Clone, PartialEq)]
pub struct Maps {
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Probability that an ISF run started at the pixel gives a new grasp that lifts.
    pub quality: Vec<f32>,
    /// The network's jaw outputs at each pixel, as it gives them: cos 2φ, sin 2φ and the width
    /// over the stroke. The explorer reads them at a few peaks, so they are turned into an
    /// angle and a width only there ([`Maps::angle_rad`], [`Maps::width_fraction`]).
    pub(crate) jaw: Vec<[f32; 3]>,
}

impl Maps {
    /// The jaw direction to start with at `pixel` (row-major), radians in the image plane from
    /// `+u` toward `+v` (defined modulo π).
    #[must_use]
    pub fn angle_rad(&self, pixel: usize) -> f32 {
        let [cos, sin, _] = self.jaw[pixel];
        0.5 * sin.atan2(cos)
    }

    /// The jaw width to start with at `pixel` (row-major), fraction of the stroke.
    #[must_use]
    pub fn width_fraction(&self, pixel: usize) -> f32 {
        self.jaw[pixel][2].clamp(0.0, 1.0)
    }
}

/// The bytes of a model file, its size checked against [`MAX_MODEL_BYTES`] before it is read.
pub fn read_model_file(path: &Path) -> Result<Vec<u8>, ModelError> {
    let read_error = |e: std::io::Error| ModelError::Read {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    let len = std::fs::metadata(path).map_err(read_error)?.len();
    if len > MAX_MODEL_BYTES {
        return Err(ModelError::TooLarge(len));
    }
    std::fs::read(path).map_err(read_error)
}

/// Image sizes whose fixed-size sessions one model keeps (the least recently used goes
/// first). A cell's region of interest is the same scan after scan, so its one or two strip
/// sizes stay planned; a size met for the first time costs a plan of about 4 ms.
pub const MAX_PLANNED_SIZES: usize = 8;

/// A loaded model: its metadata and ort sessions over its graph.
pub struct Model {
    info: ModelInfo,
    graph: Graph,
    bytes_len: usize,
}

/// How a model's graph runs.
enum Graph {
    /// A chain of convolutions ([`Fcn::from_onnx`]), whose receptive field is known: an image's
    /// interior runs in row strips, and each strip size gets sessions over the graph
    /// re-exported for that size without padding ([`Fcn::to_onnx_interior`]), which tract
    /// plans about three times faster to run than the symbolic graph.
    Chain {
        net: Fcn,
        /// Half the receptive field, pixels.
        halo_px: usize,
        sizes: Mutex<PlannedSizes>,
    },
    /// Any other graph ort runs: one session over the file's symbolic graph, each image whole.
    Other(Mutex<ort::session::Session>),
}

/// One session slot per strip (ort's sessions run one call at a time), filled when the strip
/// first runs at that size.
type Slots = Arc<[Mutex<Option<ort::session::Session>>]>;

/// The fixed-size sessions of a chain, by image size.
#[derive(Default)]
struct PlannedSizes {
    /// `(rows, cols)`, when it was last used, and its slots.
    entries: Vec<((usize, usize), u64, Slots)>,
    clock: u64,
}

impl PlannedSizes {
    /// The session slots for `rows × cols`, made (and the least recently used size dropped)
    /// if it is new.
    fn slots(&mut self, rows: usize, cols: usize) -> Slots {
        self.clock += 1;
        let clock = self.clock;
        if let Some(entry) = self.entries.iter_mut().find(|e| e.0 == (rows, cols)) {
            entry.1 = clock;
            return Arc::clone(&entry.2);
        }
        if self.entries.len() >= MAX_PLANNED_SIZES
            && let Some(oldest) = (0..self.entries.len()).min_by_key(|&i| self.entries[i].1)
        {
            self.entries.swap_remove(oldest);
        }
        let slots: Slots = (0..INFERENCE_STRIPS).map(|_| Mutex::new(None)).collect();
        self.entries.push(((rows, cols), clock, Arc::clone(&slots)));
        slots
    }
}

/// Locks `m`, taking the value of a poisoned lock (a panic elsewhere does not stop inference).
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// An ort session over an ONNX graph: tract's optimised plan (its fused, vectorised
/// convolutions; the plain typed graph runs several times slower), one thread.
fn session(bytes: &[u8]) -> Result<ort::session::Session, ModelError> {
    Ok(ort::session::Session::builder(environment()?)?
        .with_optimization_level(ort::session::builder::GraphOptimizationLevel::Level3)?
        .with_intra_threads(1)?
        .commit_from_memory(bytes)?)
}

/// Runs `session` on `[1, CHANNELS, rows, cols]` (`input` sized), giving
/// `[OUTPUTS][rows][cols]` (`output` sized).
fn run_session(
    session: &mut ort::session::Session,
    input: Vec<f32>,
    (rows, cols): (usize, usize),
    output: (usize, usize),
) -> Result<Vec<f32>, ModelError> {
    let tensor = ort::value::Tensor::from_array(([1usize, CHANNELS, rows, cols], input))?;
    let outputs = session.run(ort::inputs![tensor])?;
    let (shape, data) = outputs[0].try_extract_tensor::<f32>()?;
    let dims: Vec<i64> = shape.iter().copied().collect();
    if dims != [1, OUTPUTS as i64, output.0 as i64, output.1 as i64] {
        return Err(ModelError::BadOutput(dims));
    }
    Ok(data.to_vec())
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
    /// Loads a model from ONNX bytes: its metadata, then the graph through ort, run once on
    /// a small image so a graph ort cannot run is refused here rather than on a request.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        if bytes.len() as u64 > MAX_MODEL_BYTES {
            return Err(ModelError::TooLarge(bytes.len() as u64));
        }
        let info = ModelInfo::from_onnx(bytes)?;
        let graph = match Fcn::from_onnx(bytes) {
            Ok(net) => Graph::Chain {
                halo_px: net.receptive_field_px() / 2,
                net,
                sizes: Mutex::new(PlannedSizes::default()),
            },
            Err(_) => Graph::Other(Mutex::new(session(bytes)?)),
        };
        let model = Self {
            info,
            graph,
            bytes_len: bytes.len(),
        };
        match &model.graph {
            Graph::Chain { net, .. } => {
                // The smallest image with an interior: one output pixel.
                let side = net.receptive_field_px();
                let zeros = vec![0.0; CHANNELS * side * side];
                let bytes = net.to_onnx_interior(&model.info, side, side);
                run_session(&mut session(&bytes)?, zeros, (side, side), (1, 1))?
            }
            Graph::Other(_) => {
                let side = 3;
                model.run(0, vec![0.0; CHANNELS * side * side], side, side)?
            }
        };
        Ok(model)
    }

    /// Loads a model file (its size checked before it is read).
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        Self::from_bytes(&read_model_file(path)?)
    }

    /// Its metadata.
    #[must_use]
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The strips an interior of `rows` rows is run in: its rows `[start, end)`, each strip at
    /// least a halo high (a smaller interior runs whole).
    fn strips(&self, rows: usize) -> Vec<(usize, usize)> {
        let count = INFERENCE_STRIPS;
        match self.halo_px() {
            Some(halo) if count > 1 && rows >= count * halo.max(1) => (0..count)
                .map(|k| (k * rows / count, (k + 1) * rows / count))
                .collect(),
            _ => vec![(0, rows)],
        }
    }

    /// Half the receptive field, pixels, when the graph is a chain whose field is known.
    fn halo_px(&self) -> Option<usize> {
        match &self.graph {
            Graph::Chain { halo_px, .. } => Some(*halo_px),
            Graph::Other(_) => None,
        }
    }

    /// The start maps of `map` (rendered at [`ModelInfo::pixel_m`]).
    pub fn predict(&self, map: &HeightMap) -> Result<Maps, ModelError> {
        let (w, h) = (map.width_px as usize, map.height_px as usize);
        let input = input_channels(map, self.info.height_scale_m);
        // The outputs over the pixels at least `margin` inside every edge.
        let (data, margin) = match self.halo_px() {
            Some(halo) => (self.interior(input, h, w)?, halo),
            None => (self.run(0, input, h, w)?, 0),
        };
        let (iw, ih) = (w.saturating_sub(2 * margin), h.saturating_sub(2 * margin));
        let (n, ni) = (w * h, iw * ih);
        let mut maps = Maps {
            width_px: map.width_px,
            height_px: map.height_px,
            quality: vec![0.0; n],
            jaw: vec![[0.0; 3]; n],
        };
        for y in 0..ih {
            for x in 0..iw {
                let (i, j) = (y * iw + x, (y + margin) * w + x + margin);
                maps.quality[j] = 1.0 / (1.0 + (-data[i]).exp());
                maps.jaw[j] = [data[ni + i], data[2 * ni + i], data[3 * ni + i]];
            }
        }
        Ok(maps)
    }

    /// A chain's raw outputs over the interior of `input` (`[CHANNELS][h][w]`), the pixels at
    /// least a halo inside every edge, `[OUTPUTS][h − 2 halo][w − 2 halo]` (empty when there
    /// are none): its row strips ([`INFERENCE_STRIPS`]) run in parallel, each on the input
    /// rows its outputs read, and put together.
    fn interior(&self, input: Vec<f32>, h: usize, w: usize) -> Result<Vec<f32>, ModelError> {
        let halo = self.halo_px().unwrap_or(0);
        let (iw, ih) = (w.saturating_sub(2 * halo), h.saturating_sub(2 * halo));
        if iw == 0 || ih == 0 {
            return Ok(Vec::new());
        }
        let strips = self.strips(ih);
        if strips.len() == 1 {
            return self.run(0, input, h, w);
        }
        // Interior rows `[start, end)` read the input rows `[start, end + 2 halo)`.
        let ran: Vec<_> = strips
            .par_iter()
            .enumerate()
            .map(|(k, &(start, end))| {
                let to = end + 2 * halo;
                let mut strip = Vec::with_capacity(CHANNELS * (to - start) * w);
                for c in 0..CHANNELS {
                    strip.extend_from_slice(&input[(c * h + start) * w..(c * h + to) * w]);
                }
                self.run(k, strip, to - start, w)
            })
            .collect();
        let ni = iw * ih;
        let mut data = vec![0.0f32; OUTPUTS * ni];
        for (&(start, end), out) in strips.iter().zip(ran) {
            let out = out?;
            let kept = (end - start) * iw;
            for c in 0..OUTPUTS {
                data[c * ni + start * iw..c * ni + end * iw]
                    .copy_from_slice(&out[c * kept..(c + 1) * kept]);
            }
        }
        Ok(data)
    }

    /// Runs strip `k`'s session on `[1, CHANNELS, rows, w]`: for a chain, its interior
    /// export for that size (made on first use), giving `[OUTPUTS][rows − 2 halo][w − 2
    /// halo]`; any other graph, whole, giving `[OUTPUTS][rows][w]`.
    fn run(
        &self,
        k: usize,
        input: Vec<f32>,
        rows: usize,
        w: usize,
    ) -> Result<Vec<f32>, ModelError> {
        match &self.graph {
            Graph::Other(session) => run_session(&mut lock(session), input, (rows, w), (rows, w)),
            Graph::Chain {
                net,
                sizes,
                halo_px,
            } => {
                let slots = lock(sizes).slots(rows, w);
                let mut slot = lock(&slots[k]);
                let session = match &mut *slot {
                    Some(session) => session,
                    empty => empty.insert(session(&net.to_onnx_interior(&self.info, rows, w))?),
                };
                let lost = 2 * halo_px;
                run_session(session, input, (rows, w), (rows - lost, w - lost))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, reason = "test set-up")]

    use super::*;

    /// The strips, each on the rows its outputs read, give exactly the whole image's outputs
    /// over its interior.
    #[test]
    fn strips_give_the_whole_image_outputs_over_its_interior() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
        let model = Model::load(&path).unwrap();
        let halo = model.halo_px().unwrap();
        assert_eq!(halo, Fcn::RECEPTIVE_FIELD_PX / 2);
        let (h, w) = (97usize, 61usize);
        let (ih, iw) = (h - 2 * halo, w - 2 * halo);
        assert_eq!(model.strips(ih).len(), INFERENCE_STRIPS);
        let mut state = 7u64;
        let input: Vec<f32> = (0..CHANNELS * h * w)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect();
        // The file's own graph, symbolic in its size, run whole.
        let bytes = read_model_file(&path).unwrap();
        let whole = run_session(&mut session(&bytes).unwrap(), input.clone(), (h, w), (h, w));
        let whole = whole.unwrap();
        let split = model.interior(input, h, w).unwrap();
        assert_eq!(split.len(), OUTPUTS * ih * iw);
        let mut worst = 0.0f32;
        for c in 0..OUTPUTS {
            for y in 0..ih {
                for x in 0..iw {
                    let a = whole[(c * h + y + halo) * w + x + halo];
                    let b = split[(c * ih + y) * iw + x];
                    worst = worst.max((a - b).abs());
                }
            }
        }
        assert!(
            worst <= 1e-5,
            "strips differ from the whole image by {worst}"
        );
        // Too short an interior for its strips runs whole; an image without one runs nothing.
        assert_eq!(model.strips(halo), vec![(0, halo)]);
        assert!(
            model
                .interior(vec![0.0; CHANNELS * 30 * 90], 30, 90)
                .unwrap()
                .is_empty()
        );
    }

    /// Pixels nearer the edge than half the receptive field get zero maps; the interior's
    /// are the network's.
    #[test]
    fn only_the_interior_is_predicted() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
        let model = Model::load(&path).unwrap();
        let halo = model.halo_px().unwrap();
        let (w, h) = (40usize, 36usize);
        let mut map = HeightMap {
            width_px: w as u32,
            height_px: h as u32,
            pixel_m: model.info().pixel_m,
            approach: grasp_planner::math::Vector3::new(0.0, 0.0, -1.0),
            axes: [
                grasp_planner::math::Vector3::x(),
                grasp_planner::math::Vector3::new(0.0, -1.0, 0.0),
            ],
            origin: grasp_planner::math::Point3::origin(),
            height_m: vec![0.01; w * h],
            point: vec![0; w * h],
            normal: vec![[0.0, 0.0, 1.0]; w * h],
        };
        map.height_m[h / 2 * w + w / 2] = 0.03;
        let maps = model.predict(&map).unwrap();
        let inside =
            |u: usize, v: usize| (halo..w - halo).contains(&u) && (halo..h - halo).contains(&v);
        let mut computed = 0;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                if inside(u, v) {
                    // A sigmoid is never exactly zero.
                    assert!(maps.quality[i] > 0.0, "({u}, {v})");
                    computed += 1;
                } else {
                    let maps = [maps.quality[i], maps.angle_rad(i), maps.width_fraction(i)];
                    assert!(maps.iter().all(|&m| m == 0.0), "({u}, {v}): {maps:?}");
                }
            }
        }
        assert_eq!(computed, (w - 2 * halo) * (h - 2 * halo));
    }

    /// Sizes past [`MAX_PLANNED_SIZES`] push out the least recently used, and a size planned
    /// again gives the same outputs.
    #[test]
    fn planned_sizes_are_bounded_and_replanned_the_same() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
        let model = Model::load(&path).unwrap();
        let image = |h: usize, w: usize| -> Vec<f32> {
            (0..CHANNELS * h * w)
                .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
                .collect()
        };
        let first = model.interior(image(70, 33), 70, 33).unwrap();
        let Graph::Chain { sizes, .. } = &model.graph else {
            panic!("the shipped model is a chain");
        };
        let planned = || lock(sizes).entries.iter().map(|e| e.0).collect::<Vec<_>>();
        // An interior of 40 rows in two strips of 20, each reading 50 input rows.
        assert_eq!(planned(), [(50, 33)]);
        // Interiors too short for strips run whole, each a new size.
        for w in 0..MAX_PLANNED_SIZES {
            model.interior(image(40, 33 + w), 40, 33 + w).unwrap();
        }
        assert_eq!(planned().len(), MAX_PLANNED_SIZES);
        assert!(!planned().contains(&(50, 33)), "{:?}", planned());
        assert_eq!(model.interior(image(70, 33), 70, 33).unwrap(), first);
    }
}
