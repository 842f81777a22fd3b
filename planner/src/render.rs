//! Depth rendering of a point cloud for a pinhole camera (the paper's Fig. 6: closer is
//! whiter), and the jet colour map of the same image.
//!
//! Pure functions over plain buffers: the learned explorer consumes the depth image directly,
//! and image-file encoding lives with whoever writes files.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::math::{Pose, to_real};

/// A pinhole camera's intrinsics (no distortion), pixels. The camera frame is the optical
/// frame: `+z` along the optical axis, `+x` right and `+y` down in the image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeIntrinsics {
    /// Image width, pixels.
    pub width_px: u32,
    /// Image height, pixels.
    pub height_px: u32,
    /// Focal length along x, pixels.
    pub fx_px: f64,
    /// Focal length along y, pixels.
    pub fy_px: f64,
    /// Principal point x, pixels.
    pub cx_px: f64,
    /// Principal point y, pixels.
    pub cy_px: f64,
}

impl PinholeIntrinsics {
    /// The pixel `(u, v)` (continuous, pixel centres at `+0.5`) a camera-frame point projects
    /// to, or `None` behind the camera.
    #[must_use]
    pub fn project(&self, p: &crate::math::Point3) -> Option<(f64, f64)> {
        if p.z <= 0.0 {
            return None;
        }
        Some((
            self.fx_px * p.x / p.z + self.cx_px,
            self.fy_px * p.y / p.z + self.cy_px,
        ))
    }

    /// The camera-frame direction (not normalised, `z` = 1) through pixel `(u, v)`.
    #[must_use]
    pub fn ray_direction(&self, u: f64, v: f64) -> crate::math::Vector3 {
        crate::math::Vector3::new(
            (u - self.cx_px) / self.fx_px,
            (v - self.cy_px) / self.fy_px,
            1.0,
        )
    }
}

/// A depth image: `depth_m[v * width + u]` is the optical-axis depth of the nearest point
/// seen through that pixel, metres, or `NaN` where nothing was seen.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Row-major depths, metres (`NaN` = no data).
    pub depth_m: Vec<f32>,
}

/// Renders `points` (in the frame of `base_from_camera`'s target, e.g. the robot base) into a
/// depth image: each point splats a square of `2 * splat_radius_px + 1` pixels and the nearest
/// depth wins (a z-buffer), so a sparse cloud still gives a closed image.
#[must_use]
pub fn render_depth(
    points: &[Point3<f32>],
    intrinsics: &PinholeIntrinsics,
    base_from_camera: &Pose,
    splat_radius_px: u32,
) -> DepthImage {
    let (w, h) = (intrinsics.width_px as usize, intrinsics.height_px as usize);
    let mut depth_m = vec![f32::NAN; w * h];
    let camera_from_base = base_from_camera.inverse();
    let r = i64::from(splat_radius_px);
    for p in points {
        let q = camera_from_base * to_real(p);
        let Some((u, v)) = intrinsics.project(&q) else {
            continue;
        };
        let (u, v) = (u.floor() as i64, v.floor() as i64);
        let z = q.z as f32;
        for y in (v - r).max(0)..=(v + r).min(h as i64 - 1) {
            for x in (u - r).max(0)..=(u + r).min(w as i64 - 1) {
                let cell = &mut depth_m[y as usize * w + x as usize];
                // An empty pixel (NaN) takes the first depth, a filled one the nearer.
                if cell.is_nan() || z < *cell {
                    *cell = z;
                }
            }
        }
    }
    DepthImage {
        width_px: intrinsics.width_px,
        height_px: intrinsics.height_px,
        depth_m,
    }
}

/// The depth range `[near, far]` of the image's valid pixels, or `None` if it has none.
#[must_use]
pub fn depth_range_m(image: &DepthImage) -> Option<(f32, f32)> {
    let mut range: Option<(f32, f32)> = None;
    for &d in image.depth_m.iter().filter(|d| d.is_finite()) {
        range = Some(range.map_or((d, d), |(lo, hi)| (lo.min(d), hi.max(d))));
    }
    range
}

/// Where `d` lies in `[near_m, far_m]` as closeness: 1 at `near_m`, 0 at `far_m`, clamped.
fn closeness(d: f32, near_m: f32, far_m: f32) -> f32 {
    let span = (far_m - near_m).max(f32::EPSILON);
    (1.0 - (d - near_m) / span).clamp(0.0, 1.0)
}

/// 16-bit grey levels, row-major: closer is whiter (`near_m` → 65535, `far_m` → 1), and a
/// pixel without data is 0 (black).
#[must_use]
pub fn to_gray16(image: &DepthImage, near_m: f32, far_m: f32) -> Vec<u16> {
    image
        .depth_m
        .iter()
        .map(|&d| {
            if d.is_finite() {
                1 + (closeness(d, near_m, far_m) * 65534.0).round() as u16
            } else {
                0
            }
        })
        .collect()
}

/// The jet colour map (blue far → red near) as row-major 8-bit RGB triples; a pixel without
/// data is black.
#[must_use]
pub fn to_jet_rgb(image: &DepthImage, near_m: f32, far_m: f32) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(image.depth_m.len() * 3);
    for &d in &image.depth_m {
        if d.is_finite() {
            rgb.extend_from_slice(&jet(closeness(d, near_m, far_m)));
        } else {
            rgb.extend_from_slice(&[0, 0, 0]);
        }
    }
    rgb
}

/// MATLAB's jet colour map at `t` in `[0, 1]`.
fn jet(t: f32) -> [u8; 3] {
    let channel =
        |offset: f32| ((1.5 - (4.0 * t - offset).abs()).clamp(0.0, 1.0) * 255.0).round() as u8;
    [channel(3.0), channel(2.0), channel(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{Point3 as P, Vector3};

    fn camera() -> PinholeIntrinsics {
        PinholeIntrinsics {
            width_px: 64,
            height_px: 48,
            fx_px: 50.0,
            fy_px: 50.0,
            cx_px: 32.0,
            cy_px: 24.0,
        }
    }

    /// A camera 1 m above the origin looking straight down (optical z = base −z).
    fn looking_down() -> Pose {
        crate::math::pose_from_axes(
            P::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 0.0, -1.0),
            Vector3::new(1.0, 0.0, 0.0),
        )
        .unwrap()
    }

    #[test]
    fn nearest_point_wins_and_empty_pixels_are_nan() {
        let pts = [
            Point3::new(0.0f32, 0.0, 0.2),
            Point3::new(0.0, 0.0, 0.5),
            Point3::new(0.0, 0.0, 0.1),
        ];
        let img = render_depth(&pts, &camera(), &looking_down(), 0);
        let centre = img.depth_m[24 * 64 + 32];
        assert!(
            (centre - 0.5).abs() < 1e-6,
            "nearest depth is 1 - 0.5 = 0.5, got {centre}"
        );
        assert_eq!(img.depth_m.iter().filter(|d| d.is_finite()).count(), 1);
    }

    #[test]
    fn projection_round_trips_through_the_ray_direction() {
        let cam = camera();
        let p = P::new(0.1, -0.05, 0.8);
        let (u, v) = cam.project(&p).unwrap();
        let dir = cam.ray_direction(u, v) * p.z;
        assert!((dir - p.coords).norm() < 1e-12);
        assert!(cam.project(&P::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn closer_is_whiter_and_jet_runs_blue_to_red() {
        let img = DepthImage {
            width_px: 3,
            height_px: 1,
            depth_m: vec![0.5, 1.0, f32::NAN],
        };
        assert_eq!(to_gray16(&img, 0.5, 1.0), vec![65535, 1, 0]);
        let rgb = to_jet_rgb(&img, 0.5, 1.0);
        assert_eq!(&rgb[0..3], &[128, 0, 0], "near is dark red");
        assert_eq!(&rgb[3..6], &[0, 0, 128], "far is dark blue");
        assert_eq!(&rgb[6..9], &[0, 0, 0]);
        assert_eq!(depth_range_m(&img), Some((0.5, 1.0)));
    }

    #[test]
    fn splats_cover_their_square_and_clip_at_the_border() {
        let pts = [Point3::new(0.0f32, 0.0, 0.0)];
        let img = render_depth(&pts, &camera(), &looking_down(), 2);
        assert_eq!(img.depth_m.iter().filter(|d| d.is_finite()).count(), 25);
        let corner = PinholeIntrinsics {
            cx_px: 0.0,
            cy_px: 0.0,
            ..camera()
        };
        let img = render_depth(&pts, &corner, &looking_down(), 2);
        assert_eq!(img.depth_m.iter().filter(|d| d.is_finite()).count(), 9);
    }
}
