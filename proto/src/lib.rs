//! The `grasp.v1` gRPC API: the code generated from `proto/grasp/v1/*.proto` (compiled with
//! protox, so no system `protoc`), the encoded descriptor set for server reflection, and the
//! conversions between the wire messages and the planner's types.
//!
//! Conversions from the wire are `TryFrom`/`decode_*` functions that return a
//! [`ConversionError`] naming the offending field (`cloud.xyz`, `gripper.spec.d_min_m`); the
//! server maps that to `INVALID_ARGUMENT` in one place. This crate depends on tonic only for
//! the generated service code; the planner never sees any of it.

pub mod convert;
pub mod plan;

/// The generated `grasp.v1` messages, client and server.
#[allow(missing_docs, clippy::pedantic, clippy::all)]
pub mod v1 {
    tonic::include_proto!("grasp.v1");
}

/// The encoded `FileDescriptorSet` of `grasp.v1`, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/grasp_v1_descriptor.bin"));

/// The fully qualified service name, as health checks and reflection list it.
pub const SERVICE_NAME: &str = "grasp.v1.GraspPlanner";

/// HTTP/2 stream flow-control window both ends use, bytes: a whole typical cloud (≈ 5 MB for
/// 220k points with normals) fits in flight, where the protocol's 64 KiB default stalls the
/// sender on a window update every 64 KiB.
pub const H2_STREAM_WINDOW_BYTES: u32 = 8 * 1024 * 1024;
/// HTTP/2 connection flow-control window both ends use, bytes (several concurrent calls).
pub const H2_CONNECTION_WINDOW_BYTES: u32 = 32 * 1024 * 1024;

/// The metadata key of a shed call's retry pushback (gRPC's own, in milliseconds): when the
/// server would have a place for the call.
pub const RETRY_PUSHBACK_KEY: &str = "grpc-retry-pushback-ms";

pub use convert::ConversionError;
