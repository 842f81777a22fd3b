//! `graspctl plan --png`: the cloud seen from above (its frame's +z toward the viewer,
//! nearer is brighter) with each grasp drawn as its jaw line (the fingertips at the planned
//! width) and a dot at the TCP, labelled with its rank; the best grasp red, the others yellow.
//! A strip under the view holds the legend and a scale bar.

use std::path::Path;

use grasp_planner::PointCloud;
use grasp_proto::v1;

/// Image width, pixels (the height follows the cloud's aspect ratio).
const WIDTH_PX: usize = 640;
/// Height of the legend strip under the view, pixels.
const LEGEND_PX: usize = 36;
const BEST: [u8; 3] = [255, 40, 40];
const OTHER: [u8; 3] = [255, 210, 0];
const TEXT: [u8; 3] = [230, 230, 230];

/// A 5 × 7 bitmap font: each glyph is seven rows of five pixels, top row first.
const FONT: &[(char, [&str; 7])] = &[
    (
        '0',
        [
            "01110", "10001", "10011", "10101", "11001", "10001", "01110",
        ],
    ),
    (
        '1',
        [
            "00100", "01100", "00100", "00100", "00100", "00100", "01110",
        ],
    ),
    (
        '2',
        [
            "01110", "10001", "00001", "00010", "00100", "01000", "11111",
        ],
    ),
    (
        '3',
        [
            "11111", "00010", "00100", "00010", "00001", "10001", "01110",
        ],
    ),
    (
        '4',
        [
            "00010", "00110", "01010", "10010", "11111", "00010", "00010",
        ],
    ),
    (
        '5',
        [
            "11111", "10000", "11110", "00001", "00001", "10001", "01110",
        ],
    ),
    (
        '6',
        [
            "00110", "01000", "10000", "11110", "10001", "10001", "01110",
        ],
    ),
    (
        '7',
        [
            "11111", "00001", "00010", "00100", "01000", "01000", "01000",
        ],
    ),
    (
        '8',
        [
            "01110", "10001", "10001", "01110", "10001", "10001", "01110",
        ],
    ),
    (
        '9',
        [
            "01110", "10001", "10001", "01111", "00001", "00010", "01100",
        ],
    ),
    (
        'A',
        [
            "01110", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
    ),
    (
        'B',
        [
            "11110", "10001", "10001", "11110", "10001", "10001", "11110",
        ],
    ),
    (
        'C',
        [
            "01110", "10001", "10000", "10000", "10000", "10001", "01110",
        ],
    ),
    (
        'D',
        [
            "11100", "10010", "10001", "10001", "10001", "10010", "11100",
        ],
    ),
    (
        'E',
        [
            "11111", "10000", "10000", "11110", "10000", "10000", "11111",
        ],
    ),
    (
        'G',
        [
            "01110", "10001", "10000", "10111", "10001", "10001", "01111",
        ],
    ),
    (
        'H',
        [
            "10001", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
    ),
    (
        'I',
        [
            "01110", "00100", "00100", "00100", "00100", "00100", "01110",
        ],
    ),
    (
        'J',
        [
            "00111", "00010", "00010", "00010", "00010", "10010", "01100",
        ],
    ),
    (
        'K',
        [
            "10001", "10010", "10100", "11000", "10100", "10010", "10001",
        ],
    ),
    (
        'L',
        [
            "10000", "10000", "10000", "10000", "10000", "10000", "11111",
        ],
    ),
    (
        'M',
        [
            "10001", "11011", "10101", "10101", "10001", "10001", "10001",
        ],
    ),
    (
        'N',
        [
            "10001", "10001", "11001", "10101", "10011", "10001", "10001",
        ],
    ),
    (
        'O',
        [
            "01110", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
    ),
    (
        'P',
        [
            "11110", "10001", "10001", "11110", "10000", "10000", "10000",
        ],
    ),
    (
        'R',
        [
            "11110", "10001", "10001", "11110", "10100", "10010", "10001",
        ],
    ),
    (
        'S',
        [
            "01111", "10000", "10000", "01110", "00001", "00001", "11110",
        ],
    ),
    (
        'T',
        [
            "11111", "00100", "00100", "00100", "00100", "00100", "00100",
        ],
    ),
    (
        'U',
        [
            "10001", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
    ),
    (
        'V',
        [
            "10001", "10001", "10001", "10001", "10001", "01010", "00100",
        ],
    ),
    (
        'W',
        [
            "10001", "10001", "10001", "10101", "10101", "10101", "01010",
        ],
    ),
    (
        'Y',
        [
            "10001", "10001", "01010", "00100", "00100", "00100", "00100",
        ],
    ),
    (
        '-',
        [
            "00000", "00000", "00000", "11111", "00000", "00000", "00000",
        ],
    ),
    (
        '=',
        [
            "00000", "00000", "11111", "00000", "11111", "00000", "00000",
        ],
    ),
    (
        ':',
        [
            "00000", "01100", "01100", "00000", "01100", "01100", "00000",
        ],
    ),
    (
        '.',
        [
            "00000", "00000", "00000", "00000", "00000", "01100", "01100",
        ],
    ),
];

/// Horizontal advance of one character, pixels.
const CHAR_PX: i64 = 6;

/// An RGB image being drawn; pixels outside it are ignored.
struct Canvas {
    rgb: Vec<u8>,
    width: usize,
    height: usize,
}

impl Canvas {
    fn put(&mut self, u: i64, v: i64, c: [u8; 3]) {
        if (0..self.width as i64).contains(&u) && (0..self.height as i64).contains(&v) {
            let i = 3 * (v as usize * self.width + u as usize);
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn fill(&mut self, u: i64, v: i64, w: i64, h: i64, c: [u8; 3]) {
        for dv in 0..h {
            for du in 0..w {
                self.put(u + du, v + dv, c);
            }
        }
    }

    /// Writes `text` (upper case, digits, `-=:.`; anything else is a space) with its top
    /// left corner at (`u`, `v`); returns the column after it.
    fn text(&mut self, u: i64, v: i64, text: &str, c: [u8; 3]) -> i64 {
        let mut x = u;
        for ch in text.chars() {
            if let Some((_, rows)) = FONT.iter().find(|(g, _)| *g == ch.to_ascii_uppercase()) {
                for (dv, row) in rows.iter().enumerate() {
                    for (du, bit) in row.bytes().enumerate() {
                        if bit == b'1' {
                            self.put(x + du as i64, v + dv as i64, c);
                        }
                    }
                }
            }
            x += CHAR_PX;
        }
        x
    }
}

/// The scale bar's length: the longest round length up to a quarter of the view's width.
fn scale_bar_m(span_x_m: f64) -> f64 {
    [
        0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
    ]
    .into_iter()
    .rev()
    .find(|&l| l <= span_x_m / 4.0)
    .unwrap_or(0.001)
}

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
    let mut canvas = Canvas {
        rgb: vec![0u8; WIDTH_PX * (height + LEGEND_PX) * 3],
        width: WIDTH_PX,
        height: height + LEGEND_PX,
    };
    let mut top = vec![f32::NEG_INFINITY; WIDTH_PX * height];
    let dz = (hi[2] - lo[2]).max(1e-6);
    for p in pts {
        let (u, v) = to_px(f64::from(p.x), f64::from(p.y));
        if (0..WIDTH_PX as i64).contains(&u) && (0..height as i64).contains(&v) {
            let i = v as usize * WIDTH_PX + u as usize;
            if p.z > top[i] {
                top[i] = p.z;
                let g = (40.0 + 215.0 * (p.z - lo[2]) / dz) as u8;
                canvas.rgb[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
            }
        }
    }
    // The view's own pixels only: nothing of a grasp near the edge spills into the legend.
    let in_view = |v: i64| (0..height as i64).contains(&v);
    // Worst first, so the best grasp is drawn on top.
    for (rank, g) in grasps.iter().enumerate().rev() {
        let Some(pose) = g
            .scene_from_tool
            .as_ref()
            .and_then(|p| grasp_proto::convert::pose("grasp", p).ok())
        else {
            continue;
        };
        let colour = if rank == 0 { BEST } else { OTHER };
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
            for dv in 0..2 {
                if in_view(v + dv) {
                    canvas.put(u, v + dv, colour);
                }
            }
        }
        let (u, v) = to_px(tcp.x, tcp.y);
        for dv in -2..=2 {
            if in_view(v + dv) {
                canvas.fill(u - 2, v + dv, 5, 1, colour);
            }
        }
        if in_view(v - 10) && in_view(v - 4) {
            canvas.text(u + 4, v - 10, &(rank + 1).to_string(), colour);
        }
    }
    draw_legend(&mut canvas, height, f64::from(scale));
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut encoder = png::Encoder::new(file, WIDTH_PX as u32, canvas.height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header()?.write_image_data(&canvas.rgb)?;
    Ok(())
}

/// The strip under the view (which ends at row `top`): what the colours and marks mean, and
/// a scale bar; `px_per_m` is the view's scale.
fn draw_legend(canvas: &mut Canvas, top: usize, px_per_m: f64) {
    let (row1, row2) = (top as i64 + 6, top as i64 + 21);
    canvas.fill(6, row1, 10, 7, BEST);
    let mut x = canvas.text(20, row1, "RANK 1", TEXT);
    canvas.fill(x + 12, row1, 10, 7, OTHER);
    x = canvas.text(x + 26, row1, "OTHER RANKS", TEXT);
    canvas.text(
        x + 18,
        row1,
        "LINE: JAW AT GRASP WIDTH. DOT: TCP. BRIGHTER = HIGHER",
        TEXT,
    );
    let bar_m = scale_bar_m((WIDTH_PX - 1) as f64 / px_per_m);
    let bar_px = (bar_m * px_per_m).round() as i64;
    canvas.fill(6, row2 + 2, bar_px, 3, TEXT);
    canvas.fill(6, row2, 1, 7, TEXT);
    canvas.fill(6 + bar_px - 1, row2, 1, 7, TEXT);
    let label = if bar_m < 1.0 {
        format!("{} MM", (bar_m * 1e3).round())
    } else {
        format!("{bar_m} M")
    };
    canvas.text(6 + bar_px + 8, row2, &label, TEXT);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_glyph_is_five_by_seven_and_listed_once() {
        let mut seen = std::collections::HashSet::new();
        for (ch, rows) in FONT {
            assert!(seen.insert(*ch), "{ch} twice");
            assert!(
                rows.iter()
                    .all(|r| r.len() == 5 && r.bytes().all(|b| b == b'0' || b == b'1'))
            );
        }
    }

    #[test]
    fn the_scale_bar_is_a_round_length_up_to_a_quarter_of_the_view() {
        assert!((scale_bar_m(0.3) - 0.05).abs() < 1e-12);
        assert!((scale_bar_m(0.04) - 0.01).abs() < 1e-12);
        assert!((scale_bar_m(1e-5) - 0.001).abs() < 1e-12);
    }

    #[test]
    fn text_lights_pixels_in_its_colour_only_inside_the_canvas() {
        let mut c = Canvas {
            rgb: vec![0; 3 * 20 * 10],
            width: 20,
            height: 10,
        };
        let end = c.text(14, 1, "18", BEST);
        assert_eq!(end, 14 + 2 * CHAR_PX);
        let lit = c.rgb.chunks(3).filter(|p| *p == BEST).count();
        // "1" fits (its 10 pixels), "8" falls off the right edge.
        assert_eq!(lit, 10);
        assert!(c.rgb.chunks(3).all(|p| *p == BEST || *p == [0, 0, 0]));
    }
}
