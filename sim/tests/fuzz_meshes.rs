//! Fuzzing the import of users' CAD parts (`grasp-sim scene --import FILE`): `Mesh::from_file`
//! on OBJ and STL (binary and ASCII), then `parts::import`, which takes the convex hull and
//! the volume of what was read. Inputs are arbitrary bytes, OBJ files with huge, zero and
//! negative face indices and odd records, binary STL whose triangle count disagrees with
//! its size (4e9 triangles over a short body), ASCII STL with facets of the wrong size, all
//! with extreme coordinates (NaN, infinities, 1e38) and scales, then cut short or damaged.
//! Every case returns in time, allocates in proportion to the file, never panics, and what
//! it accepts is a finite mesh whose triangles name its vertices.
//!
//! `GRASP_FUZZ_CASES=N` runs N cases per property instead of the default.
#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

#[path = "../../planner/tests/fuzz_support/mod.rs"]
mod fuzz_support;

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use fuzz_support::{ByteEdit, bounded, byte_edits, config, damage};
use grasp_sim::{Mesh, MeshError, parts};
use proptest::prelude::*;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (the files are small).
const CASES: u32 = 2048;

/// A fresh path with extension `ext` in the temporary folder.
fn temp_path(ext: &str) -> PathBuf {
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    std::env::temp_dir().join(format!(
        "grasp-fuzz-meshes-{}-{}.{ext}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ))
}

/// Writes `bytes` as a `.ext` file, reads and imports it at `scale` within the bounds, and
/// checks what is accepted.
fn read(ext: &str, bytes: &[u8], scale: f32) -> Result<Mesh, MeshError> {
    let path = temp_path(ext);
    std::fs::write(&path, bytes).unwrap();
    let (mesh, part) = bounded(&format!("Mesh::from_file(.{ext})"), bytes, || {
        (
            Mesh::from_file(&path, scale),
            parts::import(&path, scale, 1000.0),
        )
    });
    std::fs::remove_file(&path).unwrap();
    if let Ok(m) = &mesh {
        assert!(!m.triangles.is_empty(), "accepted a mesh without triangles");
        assert!(
            m.vertices_m.iter().flatten().all(|c| c.is_finite()),
            "accepted a non-finite vertex"
        );
        let n = m.vertices_m.len();
        assert!(
            m.triangles.iter().flatten().all(|&i| (i as usize) < n),
            "accepted a triangle naming a vertex beyond the {n} there are"
        );
    }
    if let Ok(p) = &part {
        assert!(
            p.mass_kg.is_finite() && p.mass_kg > 0.0,
            "imported a part of mass {}",
            p.mass_kg
        );
    }
    mesh
}

/// Coordinates: ordinary, zero, the edges of f32 and beyond, NaN and infinities.
fn coordinate() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -10.0..10.0f32,
        1 => prop::sample::select(
            &[
                0.0,
                -0.0,
                1e-45,
                1e-38,
                1e38,
                -1e38,
                f32::MAX,
                f32::MIN,
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
            ][..]
        ),
    ]
}

/// Scales a user might pass with `--import-scale`.
fn scale() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => Just(0.001f32),
        2 => Just(1.0),
        1 => prop::sample::select(&[0.0, -1.0, 1e3, 1e30, 1e-30, f32::NAN, f32::INFINITY][..]),
    ]
}

/// Text in place of a coordinate: sane throughout a file half the time (so that the later
/// checks see meshes too), otherwise sometimes extreme or not a number at all.
fn coordinate_text(sane: bool) -> BoxedStrategy<String> {
    if sane {
        return (-10.0..10.0f32).prop_map(|c| c.to_string()).boxed();
    }
    prop_oneof![
        8 => (-10.0..10.0f32).prop_map(|c| c.to_string()),
        1 => coordinate().prop_map(|c| c.to_string()),
        1 => prop::sample::select(&["nan", "inf", "-inf", "1e39", "0x1", "1,5", "", "-", "1e"][..])
            .prop_map(str::to_owned),
    ]
    .boxed()
}

/// One OBJ face index, with texture and normal indices after it sometimes: within the four
/// vertices every OBJ case starts with (counted from either end) when `sane`, otherwise
/// also beyond them, zero, or absurd.
fn face_index(sane: bool) -> BoxedStrategy<String> {
    let suffix = prop::sample::select(&["", "", "/1", "/1/1", "//2", "/"][..]);
    let index = if sane {
        prop_oneof![1..=4i64, -4..=-1i64]
            .prop_map(|i| i.to_string())
            .boxed()
    } else {
        prop_oneof![
            8 => (1..8i64).prop_map(|i| i.to_string()),
            3 => (-8..0i64).prop_map(|i| i.to_string()),
            1 => prop::sample::select(
                &[
                    "0",
                    "4294967296",
                    "4294967297",
                    "9223372036854775807",
                    "-9223372036854775808",
                    "99999999999999999999",
                    "x",
                    "",
                ][..]
            )
            .prop_map(str::to_owned),
        ]
        .boxed()
    };
    (index, suffix)
        .prop_map(|(i, suffix)| format!("{i}{suffix}"))
        .boxed()
}

/// OBJ records, mostly vertices and faces.
fn obj_line(sane: bool) -> impl Strategy<Value = String> {
    let coordinates = prop_oneof![
        8 => prop::collection::vec(coordinate_text(sane), 3..=3),
        1 => prop::collection::vec(coordinate_text(sane), 0..6),
    ];
    prop_oneof![
        6 => coordinates.prop_map(|c| format!("v {}", c.join(" "))),
        6 => prop::collection::vec(face_index(sane), if sane { 3..8 } else { 1..8 })
            .prop_map(|f| format!("f {}", f.join(" "))),
        1 => (face_index(sane), 1000..3000usize)
            .prop_map(|(f, n)| format!("f {}", vec![f; n].join(" "))),
        1 => prop::sample::select(
            &["vt 0 0", "vn 0 0 1", "# comment", "o part", "g", "usemtl x", "s off", ""][..]
        )
        .prop_map(str::to_owned),
    ]
}

fn obj_file() -> impl Strategy<Value = Vec<u8>> {
    (
        prop_oneof![
            4 => Just("v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\n"),
            1 => Just(""),
        ],
        any::<bool>().prop_flat_map(|sane| prop::collection::vec(obj_line(sane), 0..24)),
        byte_edits(),
    )
        .prop_map(|(start, lines, edits)| {
            let text = format!("{start}{}\n", lines.join("\n"));
            damage(text.into_bytes(), &edits)
        })
}

/// A binary STL: an 80-byte header (which may start with `solid`), a triangle count as
/// stated, then `triangles` records, cut or padded by `slack` bytes.
#[derive(Debug, Clone)]
struct BinaryStl {
    solid_header: bool,
    count: Option<u32>,
    triangles: Vec<[f32; 12]>,
    slack: i32,
    edits: Vec<ByteEdit>,
}

fn binary_stl() -> impl Strategy<Value = BinaryStl> {
    (
        any::<bool>(),
        prop_oneof![
            4 => Just(None),
            1 => prop::sample::select(&[0, 1, 4_000_000_000, u32::MAX, u32::MAX / 50 + 1][..])
                .prop_map(Some),
        ],
        // Sane coordinates half the time, so that the later checks see meshes too.
        prop_oneof![
            prop::collection::vec(prop::array::uniform12(-10.0..10.0f32), 0..40),
            prop::collection::vec(prop::array::uniform12(coordinate()), 0..40),
        ],
        prop_oneof![4 => Just(0i32), 1 => -60..60i32],
        byte_edits(),
    )
        .prop_map(|(solid_header, count, triangles, slack, edits)| BinaryStl {
            solid_header,
            count,
            triangles,
            slack,
            edits,
        })
}

impl BinaryStl {
    fn bytes(&self) -> Vec<u8> {
        let mut out = vec![b' '; 80];
        if self.solid_header {
            out[..6].copy_from_slice(b"solid ");
        }
        let count = self.count.unwrap_or(self.triangles.len() as u32);
        out.extend_from_slice(&count.to_le_bytes());
        for t in &self.triangles {
            for c in t {
                out.extend_from_slice(&c.to_le_bytes());
            }
            out.extend_from_slice(&[0, 0]);
        }
        let len = (out.len() as i64 + i64::from(self.slack)).max(0) as usize;
        out.resize(len, 0);
        damage(out, &self.edits)
    }
}

/// An ASCII STL: `solid` (or not quite), facets of three vertices (or not), `endsolid`.
fn ascii_stl() -> impl Strategy<Value = Vec<u8>> {
    let facets = any::<bool>().prop_flat_map(|sane| {
        let vertex = move || prop::collection::vec(coordinate_text(sane), 3..=3);
        let facet = prop_oneof![
            8 => prop::collection::vec(vertex(), 3..=3),
            1 => prop::collection::vec(vertex(), 0..6),
        ];
        prop::collection::vec(facet, 0..24)
    });
    (
        prop_oneof![
            4 => prop::sample::select(&["solid part\n", "  solid\n"][..]),
            1 => prop::sample::select(&["solidx\n", "SOLID\n", ""][..]),
        ],
        facets,
        any::<bool>(),
        byte_edits(),
    )
        .prop_map(|(start, facets, end, edits)| {
            let mut text = start.to_owned();
            for vertices in facets {
                text.push_str(" facet normal 0 0 1\n  outer loop\n");
                for v in vertices {
                    writeln!(text, "   vertex {}", v.join(" ")).unwrap();
                }
                text.push_str("  endloop\n endfacet\n");
            }
            if end {
                text.push_str("endsolid part\n");
            }
            damage(text.into_bytes(), &edits)
        })
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_bytes_are_refused_or_valid(
        bytes in prop::collection::vec(any::<u8>(), 0..1024),
        scale in scale(),
    ) {
        let _ = read("obj", &bytes, scale);
        let _ = read("stl", &bytes, scale);
    }

    #[test]
    fn obj_files_with_extreme_indices_are_refused_or_valid(bytes in obj_file(), scale in scale()) {
        let _ = read("obj", &bytes, scale);
    }

    #[test]
    fn binary_stl_with_extreme_counts_is_refused_or_valid(stl in binary_stl(), scale in scale()) {
        let _ = read("stl", &stl.bytes(), scale);
    }

    #[test]
    fn ascii_stl_with_odd_facets_is_refused_or_valid(bytes in ascii_stl(), scale in scale()) {
        let _ = read("stl", &bytes, scale);
    }
}

#[test]
fn the_generators_make_readable_files() {
    // Without this a broken fixture would make every case a refusal.
    let tetra = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 10.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 10.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 10.0, 0.0],
        [
            0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 10.0,
        ],
    ];
    let stl = BinaryStl {
        solid_header: true,
        count: None,
        triangles: tetra.to_vec(),
        slack: 0,
        edits: Vec::new(),
    };
    assert_eq!(read("stl", &stl.bytes(), 0.001).unwrap().triangles.len(), 4);
    let obj = b"v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf -3 -2 -1\n";
    assert_eq!(read("obj", obj, 0.001).unwrap().triangles.len(), 4);
}

/// Found by `binary_stl_with_extreme_counts_is_refused_or_valid`: binary STL stores raw
/// floats, and a NaN or infinite coordinate was accepted where OBJ and ASCII STL refuse it;
/// scaling could also overflow a finite coordinate to infinity.
#[test]
fn regression_non_finite_vertices_are_refused() {
    let triangle = |c: f32| [0.0, 0.0, 0.0, c, 0.0, 0.0, 0.0, 10.0, 0.0, 10.0, 0.0, 0.0];
    let check = |name: &str, ext: &str, bytes: &[u8], scale: f32| {
        let err = read(ext, bytes, scale).expect_err(name).to_string();
        assert!(err.contains("coordinates must be finite"), "{name}: {err}");
    };
    for c in [f32::NAN, f32::INFINITY] {
        let stl = BinaryStl {
            solid_header: false,
            count: None,
            triangles: vec![triangle(c)],
            slack: 0,
            edits: Vec::new(),
        };
        check(&format!("binary STL with {c}"), "stl", &stl.bytes(), 1.0);
    }
    check(
        "overflow by scaling",
        "obj",
        b"v 0 0 0\nv 1e38 0 0\nv 0 1 0\nf 1 2 3\n",
        1e3,
    );
}
