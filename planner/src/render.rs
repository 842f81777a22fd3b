//! Depth rendering of a point cloud for a pinhole camera (the paper's Fig. 6: closer is
//! whiter), the jet colour map of the same image, and the orthographic height map the learned
//! explorer reads ([`render_height_map`]: a virtual camera looking along the approach over the
//! region of interest, so a model does not depend on where the real cameras are).
//!
//! Pure functions over plain buffers; image-file encoding lives with whoever writes files.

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

/// An orthographic height map of cloud points seen along an approach direction: the view of
/// a virtual camera that looks the way the tool moves, one pixel per `pixel_m` square.
///
/// Image axes: `+u` along [`HeightMap::axes`]`[0]`, `+v` along `axes[1]`; a pixel's height is
/// the highest point (against the approach) that falls in it.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightMap {
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Pixel edge, metres.
    pub pixel_m: f64,
    /// The approach direction (unit): the virtual camera's optical axis.
    pub approach: crate::math::Vector3,
    /// The image's `u` and `v` directions in the scene (unit, perpendicular to the approach
    /// and to each other).
    pub axes: [crate::math::Vector3; 2],
    /// The scene point at the corner of pixel (0, 0) in the image plane (height 0).
    pub origin: crate::math::Point3,
    /// Row-major heights against the approach, metres (`NaN` = nothing seen).
    pub height_m: Vec<f32>,
    /// Row-major index of the cloud point that set each pixel's height (`u32::MAX` = none).
    pub point: Vec<u32>,
    /// Row-major normal of that point in image coordinates (`u`, `v`, against the approach);
    /// zero where nothing was seen or the cloud has no normals.
    pub normal: Vec<[f32; 3]>,
}

/// Why a height map could not be rendered.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum HeightMapError {
    /// No points were given.
    #[error("no points to render")]
    Empty,
    /// The pixel edge is not a positive finite length.
    #[error("pixel edge {0} m is not a positive length")]
    BadPixel(f64),
    /// The points span more pixels than the caller's limit (at most
    /// [`HeightMap::MAX_PIXELS`]).
    #[error("the points span {pixels} pixels, more than the limit of {max}")]
    TooLarge {
        /// Pixels the image would need.
        pixels: u64,
        /// The limit.
        max: u64,
    },
}

impl HeightMap {
    /// The most pixels a height map holds (2048 × 2048), checked before allocating.
    pub const MAX_PIXELS: u64 = 1 << 22;

    /// The pixel `(u, v)` a scene point falls in, or `None` outside the image.
    #[must_use]
    pub fn pixel_of(&self, p: &crate::math::Point3) -> Option<(u32, u32)> {
        let d = p - self.origin;
        let (x, y) = (
            d.dot(&self.axes[0]) / self.pixel_m,
            d.dot(&self.axes[1]) / self.pixel_m,
        );
        let inside =
            x >= 0.0 && y >= 0.0 && x < f64::from(self.width_px) && y < f64::from(self.height_px);
        inside.then_some((x as u32, y as u32))
    }

    /// The angle of a scene direction in the image plane, radians from `+u` toward `+v`.
    #[must_use]
    pub fn angle_of(&self, dir: &crate::math::Vector3) -> f64 {
        dir.dot(&self.axes[1]).atan2(dir.dot(&self.axes[0]))
    }

    /// The scene direction (across the approach) at `angle` radians from `+u` toward `+v`.
    #[must_use]
    pub fn direction_at(&self, angle: f64) -> crate::math::Vector3 {
        self.axes[0] * angle.cos() + self.axes[1] * angle.sin()
    }
}

/// How [`render_height_map`] frames its image: named fields, so that the pixel counts and the
/// limit cannot be swapped at a call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Framing {
    /// The pixel edge, metres.
    pub pixel_m: f64,
    /// Empty pixels around the points' extent, each side.
    pub border_px: u32,
    /// The width and height are rounded up to a multiple of this, with empty pixels on the
    /// far side (0 or 1: no rounding).
    pub size_step_px: u32,
    /// The most pixels the caller accepts (never more than [`HeightMap::MAX_PIXELS`]).
    pub max_pixels: u64,
}

/// Renders the cloud points `indices` into a [`HeightMap`] looking along `approach` (unit),
/// framed as `framing` says: its pixel edge, the points' extent across the approach plus its
/// border each side, the width and height then rounded up to its size step. The image axes
/// are fixed by the approach alone (the scene's `x` projected, or `y` when the approach is
/// along `x`), so one scene gives one image. An image over the framing's `max_pixels` (and
/// always one over [`HeightMap::MAX_PIXELS`]) is refused before anything is allocated.
pub fn render_height_map(
    cloud: &crate::PointCloud,
    indices: &[usize],
    approach: &crate::math::Vector3,
    framing: &Framing,
) -> Result<HeightMap, HeightMapError> {
    use crate::math::Vector3;
    let Framing {
        pixel_m,
        border_px,
        size_step_px,
        max_pixels,
    } = *framing;
    if indices.is_empty() {
        return Err(HeightMapError::Empty);
    }
    if !(pixel_m.is_finite() && pixel_m > 0.0) {
        return Err(HeightMapError::BadPixel(pixel_m));
    }
    let approach = approach.normalize();
    let seed = if approach.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u_axis = (seed - approach * approach.dot(&seed)).normalize();
    let v_axis = approach.cross(&u_axis);
    let points = cloud.points();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for &i in indices {
        let p = to_real(&points[i]).coords;
        for (k, axis) in [u_axis, v_axis].iter().enumerate() {
            let c = p.dot(axis);
            lo[k] = lo[k].min(c);
            hi[k] = hi[k].max(c);
        }
    }
    let border = f64::from(border_px);
    let step = f64::from(size_step_px.max(1));
    let size = |k: usize| {
        let framed = ((hi[k] - lo[k]) / pixel_m).floor() + 1.0 + 2.0 * border;
        (framed / step).ceil() * step
    };
    let (w, h) = (size(0), size(1));
    let max = max_pixels.min(HeightMap::MAX_PIXELS);
    if w * h > max as f64 {
        return Err(HeightMapError::TooLarge {
            pixels: (w * h) as u64,
            max,
        });
    }
    let (w, h) = (w as u32, h as u32);
    let origin = crate::math::Point3::from(
        u_axis * (lo[0] - border * pixel_m) + v_axis * (lo[1] - border * pixel_m),
    );
    let n = w as usize * h as usize;
    let mut map = HeightMap {
        width_px: w,
        height_px: h,
        pixel_m,
        approach,
        axes: [u_axis, v_axis],
        origin,
        height_m: vec![f32::NAN; n],
        point: vec![u32::MAX; n],
        normal: vec![[0.0; 3]; n],
    };
    let normals = cloud.normals();
    for &i in indices {
        let p = to_real(&points[i]);
        let Some((u, v)) = map.pixel_of(&p) else {
            continue;
        };
        let cell = v as usize * w as usize + u as usize;
        let height = (-approach.dot(&p.coords)) as f32;
        if map.height_m[cell].is_nan() || height > map.height_m[cell] {
            map.height_m[cell] = height;
            map.point[cell] = i as u32;
            if let Some(normals) = normals {
                let nrm = normals[i].cast::<f64>();
                map.normal[cell] = [
                    nrm.dot(&u_axis) as f32,
                    nrm.dot(&v_axis) as f32,
                    (-nrm.dot(&approach)) as f32,
                ];
            }
        }
    }
    Ok(map)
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

    /// 1 mm pixels, a 2-pixel border, no rounding, the largest limit.
    const FINE: Framing = Framing {
        pixel_m: 0.001,
        border_px: 2,
        size_step_px: 1,
        max_pixels: HeightMap::MAX_PIXELS,
    };

    /// Two points in one pixel, 20 × 10 mm from a third, and the view straight down.
    fn three_points() -> (crate::PointCloud, Vector3) {
        let pts = vec![
            Point3::new(0.0f32, 0.0, 0.01),
            Point3::new(0.0005, 0.0005, 0.03),
            Point3::new(0.02, 0.01, 0.0),
        ];
        (
            crate::PointCloud::new(pts).unwrap(),
            Vector3::new(0.0, 0.0, -1.0),
        )
    }

    #[test]
    fn a_height_map_keeps_the_highest_point_and_round_trips_pixels_and_angles() {
        let (cloud, down) = three_points();
        let map = render_height_map(&cloud, &[0, 1, 2], &down, &FINE).unwrap();
        // 20 × 10 mm at 1 mm a pixel, one more for the far edge, two each side (the f32
        // coordinates may fall a hair short of the edge).
        assert!((24..=25).contains(&map.width_px) && (14..=15).contains(&map.height_px));
        let (u, v) = map.pixel_of(&P::new(0.0, 0.0, 0.0)).unwrap();
        let cell = (v * map.width_px + u) as usize;
        assert_eq!(map.point[cell], 1, "the higher point wins its pixel");
        assert!((map.height_m[cell] - 0.03).abs() < 1e-6);
        assert_eq!(map.height_m.iter().filter(|h| h.is_finite()).count(), 2);
        let dir = Vector3::new(0.6, 0.8, 0.0);
        assert!((map.direction_at(map.angle_of(&dir)) - dir).norm() < 1e-12);
        // Rounded up to 16 pixels: the same points in the same pixels, the added pixels empty
        // on the far side.
        let step = Framing {
            size_step_px: 16,
            ..FINE
        };
        let rounded = render_height_map(&cloud, &[0, 1, 2], &down, &step).unwrap();
        assert_eq!((rounded.width_px, rounded.height_px), (32, 16));
        assert_eq!(rounded.origin, map.origin);
        assert_eq!(rounded.pixel_of(&P::new(0.0, 0.0, 0.0)), Some((u, v)));
        assert_eq!(rounded.height_m.iter().filter(|h| h.is_finite()).count(), 2);
    }

    #[test]
    fn a_height_map_over_its_limit_or_of_no_points_is_refused() {
        let (cloud, down) = three_points();
        let all = [0, 1, 2];
        // The rounded size is what the limit checks.
        let rounded = Framing {
            size_step_px: 16,
            max_pixels: 32 * 16 - 1,
            ..FINE
        };
        assert_eq!(
            render_height_map(&cloud, &all, &down, &rounded).err(),
            Some(HeightMapError::TooLarge {
                pixels: 32 * 16,
                max: 32 * 16 - 1
            })
        );
        // Never over the map's own limit, whatever the caller's.
        let tiny = Framing {
            pixel_m: 1e-9,
            border_px: 0,
            max_pixels: u64::MAX,
            ..FINE
        };
        assert!(matches!(
            render_height_map(&cloud, &[0, 2], &down, &tiny),
            Err(HeightMapError::TooLarge {
                max: HeightMap::MAX_PIXELS,
                ..
            })
        ));
        // The caller's own limit, below the image's size.
        let map = render_height_map(&cloud, &all, &down, &FINE).unwrap();
        let pixels = u64::from(map.width_px * map.height_px);
        let below = Framing {
            max_pixels: pixels - 1,
            ..FINE
        };
        assert_eq!(
            render_height_map(&cloud, &all, &down, &below).err(),
            Some(HeightMapError::TooLarge {
                pixels,
                max: pixels - 1
            })
        );
        assert_eq!(
            render_height_map(&cloud, &[], &down, &FINE),
            Err(HeightMapError::Empty)
        );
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
