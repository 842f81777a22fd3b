//! The learned explorer (RCNN-ISF, Fan et al. Sec. III-B): a small fully convolutional
//! network on an orthographic height map of the scene predicts, per pixel, how likely an ISF
//! run started there is to give a new grasp that lifts, and the jaw direction and width to
//! start with. [`LearnedExplorer`] proposes starts at the map's peaks, with that jaw (and,
//! where the model is sure, its opening and TCP), and falls back to the baseline bandit when
//! they stop paying.
//!
//! Models are ONNX files ([`net::Fcn::to_onnx`], written by `grasp-train`) run through ort
//! on its pure-Rust tract backend; the planner core stays free of both.

pub mod explorer;
pub mod input;
pub mod model;
pub mod net;
pub mod onnx;
pub mod registry;

pub use explorer::{LearnedExplorer, LearnedPlan, plan_learned};
pub use model::{Maps, Model, ModelError, ModelInfo};
pub use registry::ModelRegistry;
