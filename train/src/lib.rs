//! Training the learned explorer: the dataset from seeded sim scenes planned by the baseline
//! (`dataset`) and from the robot agent's attempts (`experience`), the network's training on patches (`fcn`, `train`), and export to the ONNX
//! file the server loads (`grasp_learned::net::Fcn::to_onnx`).
//!
//! The network is trained here in Rust rather than in a deep-learning framework: it is a few
//! thousand weights of plain convolutions, whose forward and backward passes are an im2col
//! and a matrix product each (checked against finite differences), and the frameworks
//! available from the registries either cannot write ONNX or bring a Python runtime. The one
//! `unsafe` call is the matrix product's (a measured hot path).

pub mod dataset;
pub mod experience;
pub mod fcn;
pub mod train;
