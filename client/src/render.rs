//! `graspctl plan --png`: the cloud seen from above (its frame's +z toward the viewer,
//! nearer is brighter) with each grasp drawn as its jaw line (the fingertips at the planned
//! width) and a dot at the TCP; the best grasp red, the others yellow.

use std::path::Path;

use grasp_planner::PointCloud;
use grasp_proto::v1;

/// Image width, pixels (the height follows the cloud's aspect ratio).
const WIDTH_PX: usize = 640;

/// Draws and writes the PNG.
pub fn write_png(path: &Path, cloud: &PointCloud, grasps: &[v1::Grasp]) -> anyhow::Result<()> {
    let pts = cloud.points();
    anyhow::ensure!(!pts.is_empty(), "the cloud is empty");
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in pts {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let span_x = (hi[0] - lo[0]).max(1e-6);
    let span_y = (hi[1] - lo[1]).max(1e-6);
    let scale = (WIDTH_PX - 1) as f32 / span_x;
    let height = ((span_y * scale) as usize + 1).clamp(1, 4 * WIDTH_PX);
    let to_px = |x: f64, y: f64| -> (i64, i64) {
        (
            ((x as f32 - lo[0]) * scale) as i64,
            (height as i64 - 1) - ((y as f32 - lo[1]) * scale) as i64,
        )
    };
    let mut rgb = vec![0u8; WIDTH_PX * height * 3];
    let mut top = vec![f32::NEG_INFINITY; WIDTH_PX * height];
    let dz = (hi[2] - lo[2]).max(1e-6);
    for p in pts {
        let (u, v) = to_px(f64::from(p.x), f64::from(p.y));
        if (0..WIDTH_PX as i64).contains(&u) && (0..height as i64).contains(&v) {
            let i = v as usize * WIDTH_PX + u as usize;
            if p.z > top[i] {
                top[i] = p.z;
                let g = (40.0 + 215.0 * (p.z - lo[2]) / dz) as u8;
                rgb[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
            }
        }
    }
    let mut put = |u: i64, v: i64, c: [u8; 3]| {
        if (0..WIDTH_PX as i64).contains(&u) && (0..height as i64).contains(&v) {
            let i = 3 * (v as usize * WIDTH_PX + u as usize);
            rgb[i..i + 3].copy_from_slice(&c);
        }
    };
    // Worst first, so the best grasp is drawn on top.
    for (rank, g) in grasps.iter().enumerate().rev() {
        let Some(pose) = g
            .scene_from_tool
            .as_ref()
            .and_then(|p| grasp_proto::convert::pose("grasp", p).ok())
        else {
            continue;
        };
        let colour = if rank == 0 {
            [255, 40, 40]
        } else {
            [255, 210, 0]
        };
        let tcp = pose.translation.vector;
        // The jaw's direction is the gripper's own jaw axis, which the server turns into the
        // scene frame for us (a spec may name any tool axis).
        let Some(axis) = g.jaw_axis else { continue };
        let jaw = grasp_planner::math::Vector3::new(axis.x, axis.y, axis.z) * (g.width_m / 2.0);
        let (a, b) = (
            to_px(tcp.x - jaw.x, tcp.y - jaw.y),
            to_px(tcp.x + jaw.x, tcp.y + jaw.y),
        );
        let steps = (a.0 - b.0).abs().max((a.1 - b.1).abs()).max(1);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (u, v) = (
                (a.0 as f64 + t * (b.0 - a.0) as f64) as i64,
                (a.1 as f64 + t * (b.1 - a.1) as f64) as i64,
            );
            put(u, v, colour);
            put(u, v + 1, colour);
        }
        let (u, v) = to_px(tcp.x, tcp.y);
        for du in -2..=2 {
            for dv in -2..=2 {
                put(u + du, v + dv, colour);
            }
        }
    }
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut encoder = png::Encoder::new(file, WIDTH_PX as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header()?.write_image_data(&rgb)?;
    Ok(())
}
