//! The network's input: the channels made from a height map, the one conversion training and
//! inference share.
//!
//! Channel 0 is the height against the image's median height over [`ModelInfo`]'s height
//! scale, clamped to ±[`HEIGHT_CLAMP`]; channel 1 whether the pixel saw a point; channels 2 and
//! 3 the point's normal along the image's `u` and `v` axes. Empty pixels are zero in every
//! channel. Relative heights keep the input the same wherever the bin stands.
//!
//! [`ModelInfo`]: crate::model::ModelInfo

use grasp_planner::render::HeightMap;

/// Input channels.
pub const CHANNELS: usize = 4;
/// Empty pixels rendered around the region of interest, each side: half the network's
/// receptive field ([`crate::net::Fcn::receptive_field_px`]), so that every pixel of the
/// region is computed from inputs inside the image, exactly as training computes it on
/// patches (zero padding beyond the image would differ from the patches' zeros after the
/// first layer's biases).
pub const BORDER_PX: u32 = 15;
/// The most pixels of a height map the network is run on (320 × 320, some six times a heavy
/// bin at the default gripper's pixel): a larger region is left to the bandit, so that
/// inference stays a few tens of milliseconds. Training renders under the same limit.
pub const MAX_PIXELS: u64 = 320 * 320;
/// A height map's width and height are rounded up to a multiple of this many pixels (empty
/// ones on the far side). The network runs through a session planned for each image size
/// ([`crate::model::MAX_PLANNED_SIZES`] kept), and planning one costs about as much as a run:
/// a cell's regions of interest differ by a few pixels from scan to scan as its bin empties,
/// and rounded they share a few sizes. The added pixels change no output over the region:
/// they lie beyond its border, outside every region pixel's receptive field.
pub const SIZE_STEP_PX: u32 = 16;
/// Normalised heights are clamped to this magnitude.
pub const HEIGHT_CLAMP: f32 = 3.0;

/// The height map of a prepared scene as the network sees it: the region of interest viewed
/// along the approach at `pixel_m` a pixel, with the rendered border, its size rounded up to
/// [`SIZE_STEP_PX`], within [`MAX_PIXELS`].
/// Inference, the training set and experience all render through this.
pub fn render_scene(
    scene: &grasp_planner::plan::Scene<'_>,
    pixel_m: f64,
) -> Result<HeightMap, grasp_planner::render::HeightMapError> {
    grasp_planner::render::render_height_map(
        scene.surface.cloud(),
        &scene.region,
        &scene.request.approach.direction,
        &grasp_planner::render::Framing {
            pixel_m,
            border_px: BORDER_PX,
            size_step_px: SIZE_STEP_PX,
            max_pixels: MAX_PIXELS,
        },
    )
}

/// The input channels of `map`, `[CHANNELS][height][width]` row-major, heights divided by
/// `height_scale_m`.
#[must_use]
pub fn input_channels(map: &HeightMap, height_scale_m: f32) -> Vec<f32> {
    let n = map.height_m.len();
    let mut valid: Vec<f32> = map
        .height_m
        .iter()
        .copied()
        .filter(|h| h.is_finite())
        .collect();
    let median = if valid.is_empty() {
        0.0
    } else {
        let mid = valid.len() / 2;
        *valid.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let mut out = vec![0.0f32; CHANNELS * n];
    for (i, &h) in map.height_m.iter().enumerate() {
        if !h.is_finite() {
            continue;
        }
        out[i] = ((h - median) / height_scale_m).clamp(-HEIGHT_CLAMP, HEIGHT_CLAMP);
        out[n + i] = 1.0;
        out[2 * n + i] = map.normal[i][0];
        out[3 * n + i] = map.normal[i][1];
    }
    out
}
