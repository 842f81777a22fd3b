//! The parts library: parametric generators of industrial parts with randomised dimensions,
//! and parts imported from users' meshes.
//!
//! Every parametric part is built as a union of convex pieces (a tube is a ring of convex
//! segments, a gear a hub plus teeth), so its convex decomposition is exact by construction
//! and its render mesh is the union of the pieces' hulls. An imported mesh gets its convex
//! hull for physics.

use std::collections::BTreeMap;
use std::f32::consts::TAU;
use std::f64::consts::FRAC_PI_2;

use nalgebra::Point3;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::mesh::{Mesh, MeshError};

/// Densities, kg/m³.
const STEEL: f64 = 7850.0;
const ALUMINIUM: f64 = 2700.0;
const NYLON: f64 = 1150.0;
const CERAMIC: f64 = 2400.0;
/// A filled drinks bottle, taken as solid.
const WATER: f64 = 1000.0;
/// A carton of light goods, taken as solid.
const CARTON: f64 = 400.0;

/// Segments around a round section.
const ROUND_SEGMENTS: usize = 24;

/// A part: a render/ray-cast mesh, its convex pieces for physics, and its mass. Part frame,
/// metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// Template (or file) name, e.g. `pin_d20`.
    pub name: String,
    /// Category, e.g. `pin`, `tube`, `bracket`.
    pub category: String,
    /// The dimensions drawn for this instance (metres), sorted by name.
    pub dimensions_m: BTreeMap<String, f64>,
    /// Mass, kg.
    pub mass_kg: f64,
    /// The surface: the union of the hulls' meshes.
    pub mesh: Mesh,
    /// Convex pieces (vertex sets), part frame.
    pub hulls: Vec<Vec<[f32; 3]>>,
}

impl Part {
    /// The part's narrowest and widest extent over directions, metres: its width between two
    /// parallel planes touching it (a jaw closing on it along that direction), least and most
    /// over 2000 directions spread evenly over the sphere. The narrowest is within about
    /// 0.1 % for a round part, and a few per cent over for a flat one, whose narrowest
    /// direction falls between the directions (26.5 mm for a 25 mm-thick carton). A jaw whose
    /// stroke covers some width in this range fits the part some way.
    #[must_use]
    pub fn width_range_m(&self) -> (f64, f64) {
        self.width_range_within_tilt_m(&nalgebra::UnitQuaternion::identity(), FRAC_PI_2)
    }

    /// As [`Part::width_range_m`], over the jaw directions within `max_tilt_rad` of the
    /// horizontal, the part turned by `base_from_part` (its pose's rotation): the widths a
    /// jaw can close on when the tool approaches within `max_tilt_rad` of straight down (the
    /// jaw closes across the approach). `(0, 0)` when no direction of the lattice is within
    /// the tilt (a tilt under about 0.05°).
    #[must_use]
    pub fn width_range_within_tilt_m(
        &self,
        base_from_part: &nalgebra::UnitQuaternion<f64>,
        max_tilt_rad: f64,
    ) -> (f64, f64) {
        const DIRECTIONS: usize = 2000;
        let vertices: Vec<nalgebra::Vector3<f64>> = self
            .hulls
            .iter()
            .flatten()
            .map(|v| {
                base_from_part
                    * nalgebra::Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]))
            })
            .collect();
        if vertices.is_empty() {
            return (0.0, 0.0);
        }
        let max_z = max_tilt_rad.clamp(0.0, FRAC_PI_2).sin();
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let (mut narrowest, mut widest) = (f64::INFINITY, 0.0f64);
        // A Fibonacci lattice over the upper hemisphere (a width is the same both ways), the
        // directions steeper than the tilt left out.
        for k in 0..DIRECTIONS {
            let z = 1.0 - (k as f64 + 0.5) / DIRECTIONS as f64;
            if z > max_z {
                continue;
            }
            let r = (1.0 - z * z).sqrt();
            let phi = golden * k as f64;
            let u = nalgebra::Vector3::new(r * phi.cos(), r * phi.sin(), z);
            let (lo, hi) =
                vertices
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        let d = v.dot(&u);
                        (lo.min(d), hi.max(d))
                    });
            narrowest = narrowest.min(hi - lo);
            widest = widest.max(hi - lo);
        }
        if narrowest.is_finite() {
            (narrowest, widest)
        } else {
            (0.0, 0.0)
        }
    }
}

/// Why a part could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PartError {
    /// No template has this name.
    #[error("unknown part {name:?}; known parts: {known}")]
    UnknownPart {
        /// The name asked for.
        name: String,
        /// The names that exist.
        known: String,
    },
    /// The mesh file is bad.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// The imported mesh spans no volume.
    #[error("{name}: the mesh spans no volume, so it cannot be a solid part")]
    Flat {
        /// The part's name.
        name: String,
    },
    /// The density is not a positive number.
    #[error("density must be a positive number of kg/m^3, got {0}")]
    Density(f64),
}

/// Draws a template's dimensions and records them.
struct Dims<'a, R: Rng> {
    rng: &'a mut R,
    drawn: BTreeMap<String, f64>,
}

impl<R: Rng> Dims<'_, R> {
    /// `nominal` varied uniformly by up to `±spread` (a fraction), recorded under `name`.
    fn draw(&mut self, name: &str, nominal: f32, spread: f32) -> f32 {
        let v = if spread > 0.0 {
            nominal * (1.0 + self.rng.random_range(-spread..=spread))
        } else {
            nominal
        };
        self.drawn.insert(name.to_owned(), f64::from(v));
        v
    }
}

type Pieces = Vec<Vec<Point3<f32>>>;

/// One template of the library.
struct Template {
    name: &'static str,
    category: &'static str,
    density: f64,
    build: fn(&mut Dims<'_, rand_chacha::ChaCha8Rng>) -> Pieces,
}

/// The library's templates: 33 parts in 16 categories. Pins, tubes, bushings, links and nuts
/// include sizes the default curved-groove gripper (8–12 mm radius, 10–30 mm width) can hold;
/// the last four are everyday objects scaled to a wide jaw (40–66 mm across): a mug, a
/// bottle, a carton that lies flat and a toy car.
const TEMPLATES: &[Template] = &[
    Template {
        name: "pin_d16",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.008, 0.050),
    },
    Template {
        name: "pin_d20",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.010, 0.060),
    },
    Template {
        name: "pin_d24",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.012, 0.055),
    },
    Template {
        name: "rod_d20",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.010, 0.100),
    },
    Template {
        name: "dowel_d10",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.005, 0.040),
    },
    Template {
        name: "shaft_d30",
        category: "pin",
        density: STEEL,
        build: |d| round_bar(d, 0.015, 0.100),
    },
    Template {
        name: "stepped_shaft",
        category: "pin",
        density: STEEL,
        build: stepped_shaft,
    },
    Template {
        name: "tapered_pin",
        category: "pin",
        density: STEEL,
        build: tapered_pin,
    },
    Template {
        name: "tube_d20",
        category: "tube",
        density: ALUMINIUM,
        build: |d| tube(d, 0.010, 0.006, 0.045),
    },
    Template {
        name: "tube_d24",
        category: "tube",
        density: ALUMINIUM,
        build: |d| tube(d, 0.012, 0.008, 0.040),
    },
    Template {
        name: "tube_d40",
        category: "tube",
        density: ALUMINIUM,
        build: |d| tube(d, 0.020, 0.015, 0.060),
    },
    Template {
        name: "bushing_flanged_small",
        category: "bushing",
        density: STEEL,
        build: |d| flanged_bushing(d, 0.010, 0.016, 0.005),
    },
    Template {
        name: "bushing_flanged_large",
        category: "bushing",
        density: STEEL,
        build: |d| flanged_bushing(d, 0.015, 0.024, 0.008),
    },
    Template {
        name: "hex_nut_m12",
        category: "nut",
        density: STEEL,
        build: |d| hex_nut(d, 0.0095, 0.010, 0.006),
    },
    Template {
        name: "hex_nut_m20",
        category: "nut",
        density: STEEL,
        build: |d| hex_nut(d, 0.015, 0.016, 0.010),
    },
    Template {
        name: "washer_m12",
        category: "nut",
        density: STEEL,
        build: |d| tube(d, 0.012, 0.0065, 0.003),
    },
    Template {
        name: "hex_bar",
        category: "pin",
        density: STEEL,
        build: hex_bar,
    },
    Template {
        name: "l_bracket_small",
        category: "bracket",
        density: STEEL,
        build: |d| l_bracket(d, 0.030, 0.020, 0.003),
    },
    Template {
        name: "l_bracket_large",
        category: "bracket",
        density: STEEL,
        build: |d| l_bracket(d, 0.060, 0.040, 0.005),
    },
    Template {
        name: "u_channel",
        category: "bracket",
        density: ALUMINIUM,
        build: u_channel,
    },
    Template {
        name: "connecting_link",
        category: "link",
        density: STEEL,
        build: connecting_link,
    },
    Template {
        name: "link_plate",
        category: "link",
        density: STEEL,
        build: link_plate,
    },
    Template {
        name: "spur_gear_small",
        category: "gear",
        density: STEEL,
        build: |d| spur_gear(d, 0.018, 12, 0.010),
    },
    Template {
        name: "spur_gear_large",
        category: "gear",
        density: NYLON,
        build: |d| spur_gear(d, 0.035, 20, 0.015),
    },
    Template {
        name: "block_30x20x20",
        category: "box",
        density: ALUMINIUM,
        build: |d| block(d, [0.030, 0.020, 0.020]),
    },
    Template {
        name: "plate_60x40x8",
        category: "box",
        density: ALUMINIUM,
        build: |d| block(d, [0.060, 0.040, 0.008]),
    },
    Template {
        name: "cube_20",
        category: "box",
        density: NYLON,
        build: |d| block(d, [0.020, 0.020, 0.020]),
    },
    Template {
        name: "tee_fitting",
        category: "tee",
        density: STEEL,
        build: tee,
    },
    Template {
        name: "ball_d24",
        category: "ball",
        density: NYLON,
        build: ball,
    },
    Template {
        name: "mug_d60",
        category: "mug",
        density: CERAMIC,
        build: mug,
    },
    Template {
        name: "bottle_d44",
        category: "bottle",
        density: WATER,
        build: bottle,
    },
    Template {
        name: "carton_66x45x25",
        category: "carton",
        density: CARTON,
        build: |d| block(d, [0.066, 0.045, 0.025]),
    },
    Template {
        name: "toy_car",
        category: "toy",
        density: NYLON,
        build: toy_car,
    },
];

/// The library's everyday objects, scaled to a wide jaw: the last four templates.
pub const EVERYDAY_OBJECTS: [&str; 4] = ["mug_d60", "bottle_d44", "carton_66x45x25", "toy_car"];

/// Names of the library's templates, in library order.
#[must_use]
pub fn template_names() -> Vec<&'static str> {
    TEMPLATES.iter().map(|t| t.name).collect()
}

/// One instance of the named template, its dimensions drawn from `rng`.
pub fn generate(name: &str, rng: &mut rand_chacha::ChaCha8Rng) -> Result<Part, PartError> {
    let template =
        TEMPLATES
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| PartError::UnknownPart {
                name: name.to_owned(),
                known: template_names().join(", "),
            })?;
    let mut dims = Dims {
        rng,
        drawn: BTreeMap::new(),
    };
    let pieces = (template.build)(&mut dims);
    Ok(from_pieces(
        template.name,
        template.category,
        dims.drawn,
        template.density,
        &pieces,
    ))
}

/// A part from a mesh file (OBJ/STL, coordinates times `scale`), with its convex hull for
/// physics and its mass from `density_kg_m3` and the hull volume. The part frame is the file's
/// frame moved to the hull's centroid.
pub fn import(path: &std::path::Path, scale: f32, density_kg_m3: f64) -> Result<Part, PartError> {
    if !(density_kg_m3.is_finite() && density_kg_m3 > 0.0) {
        return Err(PartError::Density(density_kg_m3));
    }
    let mut mesh = Mesh::from_file(path, scale)?;
    let name = path.file_stem().map_or_else(
        || "imported".to_owned(),
        |s| s.to_string_lossy().into_owned(),
    );
    let hull =
        Mesh::convex_hull(&mesh.points()).ok_or_else(|| PartError::Flat { name: name.clone() })?;
    let centroid = hull
        .points()
        .iter()
        .fold(nalgebra::Vector3::zeros(), |acc, p| acc + p.coords)
        / hull.vertices_m.len() as f32;
    for v in &mut mesh.vertices_m {
        *v = [v[0] - centroid.x, v[1] - centroid.y, v[2] - centroid.z];
    }
    let hull_points: Vec<[f32; 3]> = hull
        .vertices_m
        .iter()
        .map(|v| [v[0] - centroid.x, v[1] - centroid.y, v[2] - centroid.z])
        .collect();
    Ok(Part {
        name,
        category: "imported".into(),
        dimensions_m: BTreeMap::new(),
        mass_kg: density_kg_m3 * hull.volume_m3(),
        mesh,
        hulls: vec![hull_points],
    })
}

fn from_pieces(
    name: &str,
    category: &str,
    dimensions_m: BTreeMap<String, f64>,
    density: f64,
    pieces: &Pieces,
) -> Part {
    let mut mesh = Mesh {
        vertices_m: Vec::new(),
        triangles: Vec::new(),
    };
    let mut hulls = Vec::new();
    let mut volume = 0.0;
    for piece in pieces {
        // The generators only make pieces with volume; a flat one would be a generator bug.
        let Some(hull) = Mesh::convex_hull(piece) else {
            continue;
        };
        volume += hull.volume_m3();
        mesh.append(&hull);
        hulls.push(hull.vertices_m);
    }
    // Overlapping pieces (a flange on its bushing) count twice; the overlap is small.
    Part {
        name: name.to_owned(),
        category: category.to_owned(),
        dimensions_m,
        mass_kg: density * volume,
        mesh,
        hulls,
    }
}

/// A prism with a regular `sides`-gon section of circumradius `r`, along z from `z0` to `z1`,
/// turned by `phase` radians.
fn prism(r: f32, z0: f32, z1: f32, sides: usize, phase: f32) -> Vec<Point3<f32>> {
    let mut pts = Vec::with_capacity(sides * 2);
    for k in 0..sides {
        let a = phase + TAU * k as f32 / sides as f32;
        for z in [z0, z1] {
            pts.push(Point3::new(r * a.cos(), r * a.sin(), z));
        }
    }
    pts
}

/// A circle of `ROUND_SEGMENTS` points of radius `r` at height `z`.
fn ring(r: f32, z: f32) -> Vec<Point3<f32>> {
    (0..ROUND_SEGMENTS)
        .map(|k| {
            let a = TAU * k as f32 / ROUND_SEGMENTS as f32;
            Point3::new(r * a.cos(), r * a.sin(), z)
        })
        .collect()
}

/// A cylinder along z, centred at the origin.
fn cylinder(r: f32, length: f32) -> Vec<Point3<f32>> {
    prism(r, -length / 2.0, length / 2.0, ROUND_SEGMENTS, 0.0)
}

/// An annulus from `r_in` to `r_out` along z from `z0` to `z1`, as `segments` convex pieces.
fn annulus(r_in: f32, r_out: f32, z0: f32, z1: f32, segments: usize) -> Pieces {
    (0..segments)
        .map(|k| {
            let (a0, a1) = (
                TAU * k as f32 / segments as f32,
                TAU * (k + 1) as f32 / segments as f32,
            );
            let mut pts = Vec::with_capacity(8);
            for a in [a0, a1] {
                for r in [r_in, r_out] {
                    for z in [z0, z1] {
                        pts.push(Point3::new(r * a.cos(), r * a.sin(), z));
                    }
                }
            }
            pts
        })
        .collect()
}

/// An axis-aligned box.
fn cuboid(center: [f32; 3], size: [f32; 3]) -> Vec<Point3<f32>> {
    let mut pts = Vec::with_capacity(8);
    for sx in [-0.5, 0.5] {
        for sy in [-0.5, 0.5] {
            for sz in [-0.5, 0.5] {
                pts.push(Point3::new(
                    center[0] + sx * size[0],
                    center[1] + sy * size[1],
                    center[2] + sz * size[2],
                ));
            }
        }
    }
    pts
}

fn round_bar<R: Rng>(d: &mut Dims<'_, R>, radius: f32, length: f32) -> Pieces {
    // Radii vary by ±5 % so that the 8–12 mm pins stay within the default gripper's groove.
    let r = d.draw("radius_m", radius, 0.05);
    let l = d.draw("length_m", length, 0.15);
    vec![cylinder(r, l)]
}

fn stepped_shaft<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let (r1, r2) = (
        d.draw("major_radius_m", 0.010, 0.05),
        d.draw("minor_radius_m", 0.006, 0.1),
    );
    let (l1, l2) = (
        d.draw("major_length_m", 0.040, 0.15),
        d.draw("minor_length_m", 0.030, 0.15),
    );
    vec![
        prism(r1, -l1, 0.0, ROUND_SEGMENTS, 0.0),
        prism(r2, 0.0, l2, ROUND_SEGMENTS, 0.0),
    ]
}

fn tapered_pin<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let (r1, r2, l) = (
        d.draw("base_radius_m", 0.011, 0.05),
        d.draw("tip_radius_m", 0.007, 0.05),
        d.draw("length_m", 0.050, 0.15),
    );
    let mut pts = ring(r1, -l / 2.0);
    pts.extend(ring(r2, l / 2.0));
    vec![pts]
}

fn tube<R: Rng>(d: &mut Dims<'_, R>, r_out: f32, r_in: f32, length: f32) -> Pieces {
    let ro = d.draw("outer_radius_m", r_out, 0.05);
    let ri = d.draw("inner_radius_m", r_in, 0.05).min(ro * 0.9);
    let l = d.draw("length_m", length, 0.15);
    annulus(ri, ro, -l / 2.0, l / 2.0, 16)
}

fn flanged_bushing<R: Rng>(
    d: &mut Dims<'_, R>,
    r_body: f32,
    r_flange: f32,
    flange_t: f32,
) -> Pieces {
    let rb = d.draw("body_radius_m", r_body, 0.05);
    let rf = d.draw("flange_radius_m", r_flange, 0.05);
    let ri = d.draw("bore_radius_m", r_body * 0.55, 0.05);
    let l = d.draw("length_m", r_body * 3.0, 0.15);
    let t = d.draw("flange_thickness_m", flange_t, 0.1);
    let mut pieces = annulus(ri, rb, -l / 2.0, l / 2.0, 16);
    pieces.extend(annulus(ri, rf, -l / 2.0, -l / 2.0 + t, 16));
    pieces
}

fn hex_nut<R: Rng>(
    d: &mut Dims<'_, R>,
    across_flats_half: f32,
    thickness: f32,
    bore: f32,
) -> Pieces {
    let s = d.draw("half_across_flats_m", across_flats_half, 0.03);
    let t = d.draw("thickness_m", thickness, 0.05);
    let ri = d.draw("bore_radius_m", bore, 0.03);
    let r_corner = s / (TAU / 12.0).cos();
    // Six convex sectors, each from the bore to one flat of the hexagon.
    (0..6)
        .map(|k| {
            let (a0, a1) = (TAU * k as f32 / 6.0, TAU * (k + 1) as f32 / 6.0);
            let mut pts = Vec::new();
            for z in [-t / 2.0, t / 2.0] {
                for a in [a0, a1] {
                    pts.push(Point3::new(r_corner * a.cos(), r_corner * a.sin(), z));
                }
                for j in 0..=4 {
                    let a = a0 + (a1 - a0) * j as f32 / 4.0;
                    pts.push(Point3::new(ri * a.cos(), ri * a.sin(), z));
                }
            }
            pts
        })
        .collect()
}

fn hex_bar<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let r = d.draw("corner_radius_m", 0.011, 0.05);
    let l = d.draw("length_m", 0.050, 0.15);
    vec![prism(r, -l / 2.0, l / 2.0, 6, 0.0)]
}

fn l_bracket<R: Rng>(d: &mut Dims<'_, R>, leg: f32, width: f32, thickness: f32) -> Pieces {
    let (a, b) = (
        d.draw("leg_a_m", leg, 0.15),
        d.draw("leg_b_m", leg * 0.8, 0.15),
    );
    let w = d.draw("width_m", width, 0.1);
    let t = d.draw("thickness_m", thickness, 0.1);
    vec![
        cuboid([a / 2.0, 0.0, t / 2.0], [a, w, t]),
        cuboid([t / 2.0, 0.0, b / 2.0], [t, w, b]),
    ]
}

fn u_channel<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let (l, w, h, t) = (
        d.draw("length_m", 0.060, 0.15),
        d.draw("width_m", 0.030, 0.1),
        d.draw("height_m", 0.020, 0.1),
        d.draw("thickness_m", 0.003, 0.1),
    );
    vec![
        cuboid([0.0, 0.0, t / 2.0], [l, w, t]),
        cuboid([0.0, -w / 2.0 + t / 2.0, h / 2.0], [l, t, h]),
        cuboid([0.0, w / 2.0 - t / 2.0, h / 2.0], [l, t, h]),
    ]
}

fn connecting_link<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    // Two bosses and a bar, all 20 mm thick: the default gripper's width range fits across them.
    let c = d.draw("centre_distance_m", 0.060, 0.15);
    let rb = d.draw("boss_radius_m", 0.014, 0.05);
    let t = d.draw("thickness_m", 0.020, 0.03);
    let bw = d.draw("bar_width_m", 0.016, 0.1);
    let boss = |x: f32| {
        prism(rb, -t / 2.0, t / 2.0, ROUND_SEGMENTS, 0.0)
            .into_iter()
            .map(|p| Point3::new(p.x + x, p.y, p.z))
            .collect::<Vec<_>>()
    };
    vec![
        boss(-c / 2.0),
        boss(c / 2.0),
        cuboid([0.0, 0.0, 0.0], [c, bw, t]),
    ]
}

fn link_plate<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let (l, w, t) = (
        d.draw("length_m", 0.070, 0.15),
        d.draw("width_m", 0.020, 0.05),
        d.draw("thickness_m", 0.008, 0.1),
    );
    let end = |x: f32| {
        prism(w / 2.0, -t / 2.0, t / 2.0, ROUND_SEGMENTS, 0.0)
            .into_iter()
            .map(move |p| Point3::new(p.x + x, p.y, p.z))
            .collect::<Vec<_>>()
    };
    vec![
        end(-l / 2.0),
        end(l / 2.0),
        cuboid([0.0, 0.0, 0.0], [l, w, t]),
    ]
}

fn spur_gear<R: Rng>(
    d: &mut Dims<'_, R>,
    pitch_radius: f32,
    teeth: usize,
    thickness: f32,
) -> Pieces {
    let r = d.draw("pitch_radius_m", pitch_radius, 0.05);
    let t = d.draw("thickness_m", thickness, 0.1);
    let module = 2.0 * r / teeth as f32;
    let (root, tip) = (r - 1.25 * module, r + module);
    let mut pieces = vec![prism(root + 0.0005, -t / 2.0, t / 2.0, teeth * 2, 0.0)];
    for k in 0..teeth {
        let a = TAU * k as f32 / teeth as f32;
        let half_root = 0.5 * TAU / teeth as f32 * 0.55;
        let half_tip = half_root * 0.5;
        let mut pts = Vec::new();
        for z in [-t / 2.0, t / 2.0] {
            for (rad, half) in [(root, half_root), (tip, half_tip)] {
                for s in [-1.0, 1.0] {
                    let b = a + s * half;
                    pts.push(Point3::new(rad * b.cos(), rad * b.sin(), z));
                }
            }
        }
        pieces.push(pts);
    }
    pieces
}

fn block<R: Rng>(d: &mut Dims<'_, R>, size: [f32; 3]) -> Pieces {
    let s = [
        d.draw("size_x_m", size[0], 0.1),
        d.draw("size_y_m", size[1], 0.1),
        d.draw("size_z_m", size[2], 0.1),
    ];
    vec![cuboid([0.0, 0.0, 0.0], s)]
}

fn tee<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let r = d.draw("radius_m", 0.010, 0.05);
    let (run, branch) = (
        d.draw("run_length_m", 0.060, 0.15),
        d.draw("branch_length_m", 0.030, 0.15),
    );
    let run_piece = cylinder(r, run)
        .into_iter()
        .map(|p| Point3::new(p.z, p.y, p.x))
        .collect();
    vec![run_piece, prism(r, 0.0, branch, ROUND_SEGMENTS, 0.0)]
}

fn ball<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let r = d.draw("radius_m", 0.012, 0.05);
    let (rings, around) = (10, 20);
    let mut pts = Vec::new();
    for i in 0..=rings {
        let polar = std::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..around {
            let az = TAU * j as f32 / around as f32;
            pts.push(Point3::new(
                r * polar.sin() * az.cos(),
                r * polar.sin() * az.sin(),
                r * polar.cos(),
            ));
        }
    }
    vec![pts]
}

/// A mug: a round wall on a base, open at the top, and a handle of three bars on one side.
fn mug<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let ro = d.draw("outer_radius_m", 0.030, 0.05);
    let wall = d.draw("wall_m", 0.004, 0.1);
    let h = d.draw("height_m", 0.065, 0.1);
    let base = d.draw("base_m", 0.006, 0.1);
    let reach = d.draw("handle_reach_m", 0.020, 0.1);
    let bar = 0.007;
    let (z0, z1) = (-h / 2.0, h / 2.0);
    let mut pieces = annulus(ro - wall, ro, z0 + base, z1, 16);
    pieces.push(prism(ro, z0, z0 + base, ROUND_SEGMENTS, 0.0));
    // The bars start inside the wall so that the handle joins it.
    let (x_in, x_out) = (ro - wall / 2.0, ro + reach);
    let span = h * 0.7;
    for z in [span / 2.0 - bar / 2.0, -span / 2.0 + bar / 2.0] {
        pieces.push(cuboid(
            [f32::midpoint(x_in, x_out), 0.0, z],
            [x_out - x_in, bar, bar],
        ));
    }
    pieces.push(cuboid([x_out - bar / 2.0, 0.0, 0.0], [bar, bar, span]));
    pieces
}

/// A bottle: a round body, a conical shoulder and a neck, along z.
fn bottle<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let rb = d.draw("body_radius_m", 0.022, 0.05);
    let lb = d.draw("body_length_m", 0.100, 0.1);
    let rn = d.draw("neck_radius_m", 0.011, 0.05);
    let ls = d.draw("shoulder_length_m", 0.020, 0.1);
    let ln = d.draw("neck_length_m", 0.022, 0.1);
    let z0 = -(lb + ls + ln) / 2.0;
    let (z1, z2, z3) = (z0 + lb, z0 + lb + ls, z0 + lb + ls + ln);
    let mut shoulder = ring(rb, z1);
    shoulder.extend(ring(rn, z2));
    vec![
        prism(rb, z0, z1, ROUND_SEGMENTS, 0.0),
        shoulder,
        prism(rn, z2, z3, ROUND_SEGMENTS, 0.0),
    ]
}

/// A toy car: a body, a cabin on it, and four wheels on axles across it (along y).
fn toy_car<R: Rng>(d: &mut Dims<'_, R>) -> Pieces {
    let (l, w, h) = (
        d.draw("body_length_m", 0.060, 0.1),
        d.draw("body_width_m", 0.030, 0.1),
        d.draw("body_height_m", 0.014, 0.1),
    );
    let cabin = [
        d.draw("cabin_length_m", 0.030, 0.1),
        w * 0.85,
        d.draw("cabin_height_m", 0.012, 0.1),
    ];
    let r = d.draw("wheel_radius_m", 0.008, 0.1);
    let tread = 0.006;
    let mut pieces = vec![
        cuboid([0.0, 0.0, 0.0], [l, w, h]),
        cuboid([-l * 0.05, 0.0, h / 2.0 + cabin[2] / 2.0], cabin),
    ];
    // Wheel centres at the body's underside, a wheel's radius in from each end.
    for x in [-l / 2.0 + r * 1.3, l / 2.0 - r * 1.3] {
        for side in [-1.0, 1.0] {
            let y0 = side * w / 2.0;
            let wheel = prism(r, 0.0, side * tread, ROUND_SEGMENTS, 0.0)
                .into_iter()
                .map(|p| Point3::new(x + p.x, y0 + p.z, -h / 2.0 + p.y))
                .collect();
            pieces.push(wheel);
        }
    }
    pieces
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_template_makes_a_solid_part() {
        assert!(TEMPLATES.len() >= 25);
        assert!(
            EVERYDAY_OBJECTS
                .iter()
                .all(|name| template_names().contains(name))
        );
        let categories: std::collections::BTreeSet<_> =
            TEMPLATES.iter().map(|t| t.category).collect();
        assert!(categories.len() >= 8, "{categories:?}");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for name in template_names() {
            let part = generate(name, &mut rng).unwrap();
            let expected = part.hulls.len();
            assert!(
                expected >= 1 && part.mass_kg > 0.001 && part.mass_kg < 2.0,
                "{name}: mass {} kg",
                part.mass_kg
            );
            assert!(
                part.mesh.volume_m3() > 0.0,
                "{name}: mesh must be wound outward"
            );
            assert!(!part.dimensions_m.is_empty());
        }
    }

    #[test]
    fn the_everyday_objects_are_sized_for_a_wide_jaw() {
        // Each fits an 85 mm-class jaw some way, and each is larger than the default jaw's
        // 30 mm stroke in its longest direction.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for name in EVERYDAY_OBJECTS {
            for _ in 0..4 {
                let (narrowest, widest) = generate(name, &mut rng).unwrap().width_range_m();
                assert!(
                    (0.020..=0.070).contains(&narrowest) && widest > 0.060,
                    "{name}: widths {narrowest}..{widest} m"
                );
            }
        }
    }

    #[test]
    fn a_carton_lying_flat_is_too_wide_for_a_jaw_from_above_though_it_is_thin() {
        let carton = generate(
            "carton_66x45x25",
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(2),
        )
        .unwrap();
        // The box's extents along its own axes.
        let extent = |axis: usize| {
            let along = carton.hulls.iter().flatten().map(|v| f64::from(v[axis]));
            along.clone().fold(f64::NEG_INFINITY, f64::max) - along.fold(f64::INFINITY, f64::min)
        };
        let [x, y, z] = [extent(0), extent(1), extent(2)];
        assert!(x > y && y > z, "the box lies flat: {x} x {y} x {z} m");
        // The directions are a lattice: a flat face's width is met from a few per cent over.
        let near = |got: f64, want: f64| (want..=1.08 * want).contains(&got);
        // Every direction: the thin way, top to bottom.
        let all = carton.width_range_m();
        assert!(near(all.0, z), "{all:?}");
        let upright = nalgebra::UnitQuaternion::identity();
        assert_eq!(carton.width_range_within_tilt_m(&upright, FRAC_PI_2), all);
        // A jaw within 45 degrees of the horizontal: its narrowest is across the box's top.
        let cone = carton.width_range_within_tilt_m(&upright, 45f64.to_radians());
        assert!(near(cone.0, y), "{cone:?}");
        // On its long side the thin way is horizontal.
        let on_side =
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), FRAC_PI_2);
        let side = carton.width_range_within_tilt_m(&on_side, 45f64.to_radians());
        assert!(near(side.0, z), "{side:?}");
    }

    #[test]
    fn dimensions_vary_with_the_seed_and_repeat_with_it() {
        let draw =
            |seed| generate("pin_d20", &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed)).unwrap();
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1).dimensions_m, draw(2).dimensions_m);
        let r = draw(5).dimensions_m["radius_m"];
        assert!(
            (0.0095..=0.0105).contains(&r),
            "the 20 mm pin stays in the default groove's range: {r}"
        );
    }

    #[test]
    fn an_unknown_part_names_the_known_ones() {
        let err = generate("sprocket", &mut rand_chacha::ChaCha8Rng::seed_from_u64(0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("unknown part \"sprocket\"") && err.contains("pin_d20"),
            "{err}"
        );
    }

    #[test]
    fn an_imported_mesh_gets_a_hull_and_a_mass() {
        let dir = std::env::temp_dir().join(format!("grasp-sim-parts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("wedge.obj");
        std::fs::write(
            &path,
            "v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
        )
        .unwrap();
        let part = import(&path, 0.001, 1000.0).unwrap();
        assert_eq!(part.name, "wedge");
        assert!((part.mass_kg - 1000.0 * 1e-6 / 6.0).abs() < 1e-9);
        let flat = dir.join("flat.obj");
        std::fs::write(&flat, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
        assert!(matches!(
            import(&flat, 1.0, 1000.0),
            Err(PartError::Flat { .. })
        ));
        assert!(matches!(
            import(&path, 1.0, -1.0),
            Err(PartError::Density(_))
        ));
    }
}
