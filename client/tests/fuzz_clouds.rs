//! Fuzzing `cloud_file::read_cloud`, which `graspctl plan --cloud` runs on a user's file:
//! PLY (ASCII and both binary byte orders) and PCD (`ascii`, `binary` and
//! `binary_compressed`).
//! Inputs are arbitrary bytes, and files with valid-looking headers whose counts disagree
//! with the data (`element vertex 4000000000` over a few rows, `POINTS` or `COUNT` near
//! `u64::MAX`, compressed sizes the file does not hold), unusual types and padding fields,
//! extreme values (NaN, infinities, 1e39), then cut short or damaged. Every case returns in
//! time, allocates in proportion to the file, never panics, and what it accepts is a finite
//! cloud. `read_cloud` reads from a path, so each case is written to a temporary file.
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
use grasp_client::cloud_file::{CloudFileError, read_cloud};
use grasp_planner::PointCloud;
use proptest::prelude::*;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (the files are small).
const CASES: u32 = 2048;

/// A fresh path with extension `ext` in the temporary folder.
fn temp_path(ext: &str) -> PathBuf {
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    std::env::temp_dir().join(format!(
        "grasp-fuzz-clouds-{}-{}.{ext}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ))
}

/// Writes `bytes` as a `.ext` file, reads it within the bounds, and checks what is
/// accepted.
fn read(ext: &str, bytes: &[u8]) -> Result<PointCloud, CloudFileError> {
    let path = temp_path(ext);
    std::fs::write(&path, bytes).unwrap();
    let out = bounded(&format!("read_cloud(.{ext})"), bytes, || read_cloud(&path));
    std::fs::remove_file(&path).unwrap();
    if let Ok(cloud) = &out {
        assert!(
            cloud
                .points()
                .iter()
                .all(|p| p.iter().all(|c| c.is_finite())),
            "accepted a non-finite point"
        );
        if let Some(normals) = cloud.normals() {
            assert_eq!(normals.len(), cloud.len());
        }
    }
    out
}

/// Values a row might hold: ordinary coordinates, zero, the edges of f32 and beyond it,
/// NaN and infinities.
fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -1.0..1.0f64,
        1 => prop::sample::select(
            &[
                0.0,
                -0.0,
                1.0,
                -1.0,
                255.0,
                -129.0,
                65536.0,
                4e9,
                1e-45,
                3.4e38,
                1e39,
                -1e39,
                f64::MAX,
                f64::NAN,
                f64::INFINITY,
                f64::NEG_INFINITY
            ][..]
        ),
    ]
}

/// A header count: as many as the data has, one more or fewer, or absurd.
#[derive(Debug, Clone)]
enum Count {
    Rows,
    Off(i64),
    Text(&'static str),
}

fn count() -> impl Strategy<Value = Count> {
    prop_oneof![
        6 => Just(Count::Rows),
        1 => prop_oneof![Just(-1i64), Just(1)].prop_map(Count::Off),
        2 => prop::sample::select(
            &[
                "0",
                "4000000000",
                "4294967296",
                "18446744073709551615",
                "18446744073709551616",
                "99999999999999999999999",
                "-1",
                "1e3",
                "",
            ][..]
        )
        .prop_map(Count::Text),
    ]
}

impl Count {
    fn text(&self, rows: usize) -> String {
        match self {
            Count::Rows => rows.to_string(),
            Count::Off(d) => (rows as i64 + d).to_string(),
            Count::Text(t) => (*t).to_owned(),
        }
    }
}

/// A number of `ty` (a PLY or PCD scalar type name) as text or as bytes.
fn encode(ty: &str, v: f64, ascii: bool, big_endian: bool, out: &mut Vec<u8>) {
    macro_rules! put {
        ($t:ty) => {{
            let x = v as $t;
            if ascii {
                out.extend_from_slice(x.to_string().as_bytes());
            } else if big_endian {
                out.extend_from_slice(&x.to_be_bytes());
            } else {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }};
    }
    match ty {
        "char" | "int8" | "I1" => put!(i8),
        "uchar" | "uint8" | "U1" => put!(u8),
        "short" | "int16" | "I2" => put!(i16),
        "ushort" | "uint16" | "U2" => put!(u16),
        "int" | "int32" | "I4" => put!(i32),
        "uint" | "uint32" | "U4" => put!(u32),
        "double" | "float64" | "F8" => put!(f64),
        "I8" => put!(i64),
        "U8" => put!(u64),
        // `float`, `float32`, `F4`, and names no reader knows (which refuse the file anyway).
        _ => put!(f32),
    }
}

const PLY_SCALARS: &[&str] = &[
    "char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "int16",
    "uint16", "int32", "uint32", "float32", "float64", "float128",
];

#[derive(Debug, Clone)]
struct PlyProperty {
    name: &'static str,
    ty: &'static str,
    /// The type of the list's length, for a list property.
    list: Option<&'static str>,
}

#[derive(Debug, Clone)]
struct PlyElement {
    name: &'static str,
    count: Count,
    properties: Vec<PlyProperty>,
}

fn ply_properties() -> impl Strategy<Value = Vec<PlyProperty>> {
    let named = |names: &[&'static str], ty: &'static str| {
        names
            .iter()
            .map(|&name| PlyProperty {
                name,
                ty,
                list: None,
            })
            .collect::<Vec<_>>()
    };
    let any_property = (
        prop::sample::select(&["x", "y", "z", "nx", "ny", "nz", "red", "vertex_indices"][..]),
        prop::sample::select(PLY_SCALARS),
        prop::option::weighted(
            0.2,
            prop::sample::select(&["uchar", "ushort", "uint", "int", "char", "float"][..]),
        ),
    )
        .prop_map(|(name, ty, list)| PlyProperty { name, ty, list });
    prop_oneof![
        3 => Just(named(&["x", "y", "z"], "float")),
        3 => Just(named(&["x", "y", "z", "nx", "ny", "nz"], "float")),
        1 => Just(named(&["x", "y", "z"], "double")),
        1 => Just(named(&["x", "y", "z"], "uchar")),
        1 => Just(Vec::new()),
        2 => prop::collection::vec(any_property, 1..8),
    ]
}

fn ply_elements() -> impl Strategy<Value = Vec<PlyElement>> {
    let element = (
        prop::sample::select(&["vertex", "vertex", "face", "camera"][..]),
        count(),
        ply_properties(),
    )
        .prop_map(|(name, count, properties)| PlyElement {
            name,
            count,
            properties,
        });
    prop::collection::vec(element, 1..3)
}

/// A PLY file: a header from `elements`, then `rows` records per element whose count is
/// not absurd, with values cycled from `values` and list lengths from `lists`.
#[derive(Debug, Clone)]
struct PlyFile {
    format: &'static str,
    elements: Vec<PlyElement>,
    rows: usize,
    values: Vec<f64>,
    lists: Vec<u32>,
    edits: Vec<ByteEdit>,
}

fn ply_file() -> impl Strategy<Value = PlyFile> {
    (
        prop_oneof![
            6 => prop::sample::select(
                &["ascii 1.0", "binary_little_endian 1.0", "binary_big_endian 1.0"][..]
            ),
            1 => prop::sample::select(&["binary_little_endian 2.0", "ascii", "binary"][..]),
        ],
        ply_elements(),
        0..40usize,
        prop::collection::vec(value(), 1..32),
        prop::collection::vec(prop_oneof![8 => 0..4u32, 1 => Just(u32::MAX)], 1..8),
        byte_edits(),
    )
        .prop_map(|(format, elements, rows, values, lists, edits)| PlyFile {
            format,
            elements,
            rows,
            values,
            lists,
            edits,
        })
}

impl PlyFile {
    fn bytes(&self) -> Vec<u8> {
        let mut header = format!("ply\nformat {}\ncomment fuzz\n", self.format);
        for e in &self.elements {
            writeln!(header, "element {} {}", e.name, e.count.text(self.rows)).unwrap();
            for p in &e.properties {
                match p.list {
                    Some(index) => writeln!(header, "property list {index} {} {}", p.ty, p.name),
                    None => writeln!(header, "property {} {}", p.ty, p.name),
                }
                .unwrap();
            }
        }
        header.push_str("end_header\n");
        let mut out = header.into_bytes();
        let ascii = self.format.starts_with("ascii");
        let big_endian = self.format.starts_with("binary_big");
        let (mut v, mut l) = (self.values.iter().cycle(), self.lists.iter().cycle());
        for e in &self.elements {
            for _ in 0..self.rows {
                for (i, p) in e.properties.iter().enumerate() {
                    if ascii && i > 0 {
                        out.push(b' ');
                    }
                    let len = match p.list {
                        Some(index) => {
                            let n = *l.next().unwrap();
                            encode(index, f64::from(n), ascii, big_endian, &mut out);
                            n.min(4)
                        }
                        None => 1,
                    };
                    for k in 0..len {
                        if ascii && (k > 0 || p.list.is_some()) {
                            out.push(b' ');
                        }
                        encode(p.ty, *v.next().unwrap(), ascii, big_endian, &mut out);
                    }
                }
                if ascii {
                    out.push(b'\n');
                }
            }
        }
        damage(out, &self.edits)
    }
}

#[derive(Debug, Clone)]
struct PcdField {
    name: &'static str,
    size: &'static str,
    ty: &'static str,
    count: &'static str,
}

fn pcd_fields() -> impl Strategy<Value = Vec<PcdField>> {
    let field = |name| PcdField {
        name,
        size: "4",
        ty: "F",
        count: "1",
    };
    let xyz = vec![field("x"), field("y"), field("z")];
    let with_normals = [field("normal_x"), field("normal_y"), field("normal_z")];
    let any_field = (
        prop::sample::select(
            &[
                "x", "y", "z", "normal_x", "normal_y", "normal_z", "rgb", "_",
            ][..],
        ),
        prop::sample::select(&["1", "2", "4", "8", "3", "0"][..]),
        prop::sample::select(&["F", "I", "U", "X"][..]),
        prop_oneof![
            6 => Just("1"),
            2 => prop::sample::select(&["0", "2", "3"][..]),
            1 => prop::sample::select(
                &["1000000", "4294967296", "9223372036854775807", "18446744073709551615"][..]
            ),
        ],
    )
        .prop_map(|(name, size, ty, count)| PcdField {
            name,
            size,
            ty,
            count,
        });
    let padded = |at: usize, count: &'static str| {
        let mut f = xyz.clone();
        f.insert(
            at,
            PcdField {
                name: "_",
                size: "1",
                ty: "U",
                count,
            },
        );
        f
    };
    prop_oneof![
        3 => Just(xyz.clone()),
        3 => Just([xyz.clone(), with_normals.to_vec()].concat()),
        1 => Just(padded(0, "4")),
        1 => Just(padded(3, "4")),
        1 => Just(padded(1, "18446744073709551615")),
        2 => prop::collection::vec(any_field, 1..7),
    ]
}

/// A PCD file: the header, then `rows` records of the fields (each field's count capped
/// at 4 values), as `data` says; `binary_compressed` data is LZF-encoded column by column
/// with the sizes its header would state, unless `sizes` overrides them.
#[derive(Debug, Clone)]
struct PcdFile {
    version: &'static str,
    fields: Vec<PcdField>,
    width: Count,
    height: &'static str,
    points: Count,
    data: &'static str,
    rows: usize,
    values: Vec<f64>,
    sizes: Option<(u32, u32)>,
    drop_line: Option<usize>,
    edits: Vec<ByteEdit>,
}

fn pcd_file() -> impl Strategy<Value = PcdFile> {
    (
        (
            prop_oneof![6 => Just(".7"), 1 => prop::sample::select(&["0.7", "0.6", "1.0"][..])],
            pcd_fields(),
            count(),
            prop::sample::select(&["1", "1", "0", "2", "18446744073709551615"][..]),
            count(),
            prop_oneof![
                6 => prop::sample::select(&["ascii", "binary", "binary_compressed"][..]),
                1 => Just("binary_other"),
            ],
        ),
        (
            0..40usize,
            prop::collection::vec(value(), 1..32),
            prop::option::weighted(
                0.3,
                (
                    prop_oneof![
                        Just(0u32),
                        Just(8),
                        Just(u32::MAX),
                        Just(u32::MAX - 16),
                        any::<u32>()
                    ],
                    prop_oneof![Just(0u32), Just(12), Just(u32::MAX), any::<u32>()],
                ),
            ),
            prop::option::weighted(0.1, 0..10usize),
            byte_edits(),
        ),
    )
        .prop_map(
            |(
                (version, fields, width, height, points, data),
                (rows, values, sizes, drop_line, edits),
            )| PcdFile {
                version,
                fields,
                width,
                height,
                points,
                data,
                rows,
                values,
                sizes,
                drop_line,
                edits,
            },
        )
}

/// The LZF encoding of `data` as literal runs (LZF's longest is 32 bytes).
fn lzf_literals(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + data.len() / 32 + 1);
    for run in data.chunks(32) {
        out.push((run.len() - 1) as u8);
        out.extend_from_slice(run);
    }
    out
}

impl PcdFile {
    fn bytes(&self) -> Vec<u8> {
        let list = |f: fn(&PcdField) -> &'static str| {
            self.fields.iter().map(f).collect::<Vec<_>>().join(" ")
        };
        let lines = [
            format!("VERSION {}", self.version),
            format!("FIELDS {}", list(|f| f.name)),
            format!("SIZE {}", list(|f| f.size)),
            format!("TYPE {}", list(|f| f.ty)),
            format!("COUNT {}", list(|f| f.count)),
            format!("WIDTH {}", self.width.text(self.rows)),
            format!("HEIGHT {}", self.height),
            "VIEWPOINT 0 0 0 1 0 0 0".to_owned(),
            format!("POINTS {}", self.points.text(self.rows)),
            format!("DATA {}", self.data),
        ];
        let mut out = Vec::new();
        for (i, line) in lines.iter().enumerate() {
            if self.drop_line != Some(i) {
                out.extend_from_slice(line.as_bytes());
                out.push(b'\n');
            }
        }
        let values_per_field = |f: &PcdField| f.count.parse::<usize>().unwrap_or(1).clamp(1, 4);
        let ty = |f: &PcdField| format!("{}{}", f.ty, f.size);
        let mut v = self.values.iter().cycle();
        match self.data {
            "ascii" => {
                for _ in 0..self.rows {
                    let mut tokens = Vec::new();
                    for f in &self.fields {
                        for _ in 0..values_per_field(f) {
                            let mut t = Vec::new();
                            encode(&ty(f), *v.next().unwrap(), true, false, &mut t);
                            tokens.push(String::from_utf8(t).unwrap());
                        }
                    }
                    out.extend_from_slice(tokens.join(" ").as_bytes());
                    out.push(b'\n');
                }
            }
            "binary_compressed" => {
                // Column-major, as PCL writes it.
                let mut columns = Vec::new();
                for f in &self.fields {
                    for _ in 0..self.rows {
                        for _ in 0..values_per_field(f) {
                            encode(&ty(f), *v.next().unwrap(), false, false, &mut columns);
                        }
                    }
                }
                let compressed = lzf_literals(&columns);
                let (c, u) = self
                    .sizes
                    .unwrap_or((compressed.len() as u32, columns.len() as u32));
                out.extend_from_slice(&c.to_le_bytes());
                out.extend_from_slice(&u.to_le_bytes());
                out.extend_from_slice(&compressed);
            }
            _ => {
                for _ in 0..self.rows {
                    for f in &self.fields {
                        for _ in 0..values_per_field(f) {
                            encode(&ty(f), *v.next().unwrap(), false, false, &mut out);
                        }
                    }
                }
            }
        }
        damage(out, &self.edits)
    }
}

/// Arbitrary bytes, some after a valid first line so that the header parser is reached.
fn raw_bytes() -> impl Strategy<Value = Vec<u8>> {
    (
        prop::sample::select(&["", "ply\n", "ply\nformat ascii 1.0\n", "VERSION .7\n"][..]),
        prop::collection::vec(any::<u8>(), 0..1024),
    )
        .prop_map(|(start, rest)| [start.as_bytes(), &rest].concat())
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_bytes_are_refused_or_valid(bytes in raw_bytes()) {
        let _ = read("ply", &bytes);
        let _ = read("pcd", &bytes);
    }

    #[test]
    fn ply_files_with_extreme_headers_are_refused_or_valid(file in ply_file()) {
        let _ = read("ply", &file.bytes());
    }

    #[test]
    fn pcd_files_with_extreme_headers_are_refused_or_valid(file in pcd_file()) {
        let _ = read("pcd", &file.bytes());
    }
}

#[test]
fn the_generators_make_readable_files() {
    // Without this a broken fixture would make every case a refusal.
    let ply = |format| PlyFile {
        format,
        elements: vec![PlyElement {
            name: "vertex",
            count: Count::Rows,
            properties: ["x", "y", "z"]
                .map(|name| PlyProperty {
                    name,
                    ty: "float",
                    list: None,
                })
                .to_vec(),
        }],
        rows: 5,
        values: vec![0.25, -0.5, 1.0],
        lists: vec![1],
        edits: Vec::new(),
    };
    for format in [
        "ascii 1.0",
        "binary_little_endian 1.0",
        "binary_big_endian 1.0",
    ] {
        let cloud = read("ply", &ply(format).bytes()).unwrap();
        assert_eq!(cloud.len(), 5, "{format}");
        assert!((cloud.points()[1].x - 0.25).abs() < 1e-6, "{format}");
    }
    let field = |name| PcdField {
        name,
        size: "4",
        ty: "F",
        count: "1",
    };
    let pcd = |data| PcdFile {
        version: ".7",
        fields: vec![field("x"), field("y"), field("z")],
        width: Count::Rows,
        height: "1",
        points: Count::Rows,
        data,
        rows: 5,
        values: vec![0.25, -0.5, 1.0],
        sizes: None,
        drop_line: None,
        edits: Vec::new(),
    };
    for data in ["ascii", "binary", "binary_compressed"] {
        let cloud = read("pcd", &pcd(data).bytes()).unwrap();
        assert_eq!(cloud.len(), 5, "{data}");
    }
}

/// A file of `lines` (each ended by a newline) followed by `data`.
fn file(lines: &[impl AsRef<str>], data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for line in lines {
        out.extend_from_slice(line.as_ref().as_bytes());
        out.push(b'\n');
    }
    out.extend_from_slice(data);
    out
}

/// A PCD header with the given field lines, `POINTS` (and as many for `WIDTH`) and `DATA`.
fn pcd_header(fields: [&str; 4], points: usize, data: &str) -> Vec<String> {
    let [names, sizes, types, counts] = fields;
    vec![
        "VERSION .7".to_owned(),
        format!("FIELDS {names}"),
        format!("SIZE {sizes}"),
        format!("TYPE {types}"),
        format!("COUNT {counts}"),
        format!("WIDTH {points}"),
        "HEIGHT 1".to_owned(),
        format!("POINTS {points}"),
        format!("DATA {data}"),
    ]
}

/// The file is refused with an error containing `needle`, within the bounds.
fn check_refused(name: &str, ext: &str, bytes: &[u8], needle: &str) {
    let err = read(ext, bytes)
        .map(|c| c.len())
        .expect_err(name)
        .to_string();
    assert!(err.contains(needle), "{name}: {err:?} lacks {needle:?}");
}

fn floats(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Found by `pcd_files_with_extreme_headers_are_refused_or_valid`: a padding field (`_`)
/// before the coordinates shifted their indices, since records leave padding out, and
/// reading `z` indexed past the record (a panic).
#[test]
fn regression_pcd_padding_before_the_coordinates_is_skipped() {
    let header = pcd_header(["_ x y z", "1 4 4 4", "U F F F", "4 1 1 1"], 2, "ascii");
    let data = b"9 9 9 9 0.5 0.25 1\n9 9 9 9 1 2 3\n";
    let cloud = read("pcd", &file(&header, data)).unwrap();
    assert_eq!(cloud.len(), 2);
    assert_eq!(cloud.points()[0], nalgebra::Point3::new(0.5, 0.25, 1.0));
}

/// Found by `ply_files_with_extreme_headers_are_refused_or_valid`: a binary element without
/// properties reads nothing per record, so a count of 2^64 - 1 kept the reader appending
/// empty records until memory ran out (a hang).
#[test]
fn regression_ply_element_without_properties_and_a_huge_count_is_refused() {
    let header = [
        "ply",
        "format binary_little_endian 1.0",
        "element face 18446744073709551615",
        "element vertex 1",
        "property float x",
        "property float y",
        "property float z",
        "end_header",
    ];
    check_refused(
        "property-less element",
        "ply",
        &file(&header, &floats(&[0.0, 0.0, 1.0])),
        "element face claims 18446744073709551615 records",
    );
}

/// Found by `pcd_files_with_extreme_headers_are_refused_or_valid`: `pcd_rs` sums the
/// `COUNT`s of an ASCII record, which overflowed (a panic in debug builds).
#[test]
fn regression_pcd_ascii_counts_that_overflow_are_refused() {
    let fields = [
        "x _ y z",
        "4 1 4 4",
        "F U F F",
        "1 18446744073709551615 1 1",
    ];
    check_refused(
        "COUNT overflow",
        "pcd",
        &file(&pcd_header(fields, 1, "ascii"), b"0 0 0 0\n"),
        "values each need",
    );
}

/// Found by `pcd_files_with_extreme_headers_are_refused_or_valid`: binary padding is read
/// into a buffer of `SIZE` × `COUNT` bytes allocated before reading, 4 GiB here for a file
/// of about a hundred bytes.
#[test]
fn regression_pcd_binary_padding_larger_than_the_file_is_refused() {
    let fields = ["x _ y z", "4 1 4 4", "F U F F", "1 4294967296 1 1"];
    check_refused(
        "padding",
        "pcd",
        &file(&pcd_header(fields, 1, "binary"), &floats(&[0.0; 4])),
        "bytes each need",
    );
}

/// Found by `pcd_files_with_extreme_headers_are_refused_or_valid`: `binary_compressed` data
/// states its compressed and uncompressed sizes, and `pcd_rs` allocated both (up to 4 GiB
/// each) before reading; it also indexed the decompressed bytes by `POINTS`, past their end
/// when `POINTS` claims more than they hold (a panic).
#[test]
fn regression_pcd_compressed_sizes_the_data_cannot_hold_are_refused() {
    let columns = floats(&[0.5, 0.25, 1.0]);
    let compressed = lzf_literals(&columns);
    let (c, u) = (compressed.len() as u32, columns.len() as u32);
    let pcd = |points: usize, c: u32, u: u32| {
        let fields = ["x y z", "4 4 4", "F F F", "1 1 1"];
        let data = [&c.to_le_bytes()[..], &u.to_le_bytes(), &compressed].concat();
        file(&pcd_header(fields, points, "binary_compressed"), &data)
    };
    assert_eq!(read("pcd", &pcd(1, c, u)).unwrap().len(), 1);
    check_refused(
        "compressed size",
        "pcd",
        &pcd(1, u32::MAX - 16, u),
        "binary_compressed data claims 4294967279 bytes",
    );
    check_refused(
        "uncompressed size",
        "pcd",
        &pcd(1, c, u32::MAX),
        "more than 13 bytes of LZF can hold",
    );
    check_refused(
        "POINTS beyond the data",
        "pcd",
        &pcd(2, c, u),
        "POINTS 2 of 12 bytes each need 24 bytes",
    );
}
