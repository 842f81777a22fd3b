//! Triangle meshes: the parametric building blocks (convex hulls of point sets) and import of
//! users' CAD parts from OBJ and STL (binary or ASCII).

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Why a mesh file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read.
    #[error("cannot read mesh file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file extension is neither `.obj` nor `.stl`.
    #[error("mesh file {path} must end in .obj or .stl")]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// A line or record does not parse.
    #[error("{path}: {why}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line number where there is one.
        why: String,
    },
    /// The mesh parsed but cannot be a solid part.
    #[error("{path}: {why}")]
    Degenerate {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
}

/// A triangle mesh in metres, counter-clockwise triangles seen from outside.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mesh {
    /// Vertices, metres.
    pub vertices_m: Vec<[f32; 3]>,
    /// Triangles, indices into `vertices_m`.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// The vertices as points.
    #[must_use]
    pub fn points(&self) -> Vec<Point3<f32>> {
        self.vertices_m.iter().map(|v| Point3::from(*v)).collect()
    }

    /// Appends another mesh.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.vertices_m.len() as u32;
        self.vertices_m.extend_from_slice(&other.vertices_m);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }

    /// The convex hull of `points` as a mesh, or `None` if they span no volume.
    #[must_use]
    pub fn convex_hull(points: &[Point3<f32>]) -> Option<Mesh> {
        let (vertices, triangles) = parry3d::transformation::try_convex_hull(points).ok()?;
        let mesh = Mesh {
            vertices_m: vertices.iter().map(|p| [p.x, p.y, p.z]).collect(),
            triangles,
        };
        (mesh.triangles.len() >= 4 && mesh.volume_m3() > 1e-12).then_some(mesh)
    }

    /// Enclosed volume (divergence theorem), m³; exact for a closed, consistently wound mesh.
    #[must_use]
    pub fn volume_m3(&self) -> f64 {
        let v = |i: u32| Vector3::from(self.vertices_m[i as usize]).cast::<f64>();
        self.triangles
            .iter()
            .map(|t| v(t[0]).dot(&v(t[1]).cross(&v(t[2]))) / 6.0)
            .sum::<f64>()
    }

    /// Reads an OBJ or STL file (chosen by extension), scaling coordinates by `scale` (0.001
    /// for CAD files in millimetres).
    pub fn from_file(path: &Path, scale: f32) -> Result<Mesh, MeshError> {
        let bytes = std::fs::read(path).map_err(|source| MeshError::Read {
            path: path.to_owned(),
            source,
        })?;
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let parse_err = |why: String| MeshError::Parse {
            path: path.to_owned(),
            why,
        };
        let mut mesh = match ext.as_deref() {
            Some("obj") => parse_obj(&String::from_utf8_lossy(&bytes)).map_err(parse_err)?,
            Some("stl") => parse_stl(&bytes).map_err(parse_err)?,
            _ => {
                return Err(MeshError::UnknownFormat {
                    path: path.to_owned(),
                });
            }
        };
        if mesh.triangles.is_empty() {
            return Err(MeshError::Degenerate {
                path: path.to_owned(),
                why: "the mesh has no triangles".into(),
            });
        }
        for v in &mut mesh.vertices_m {
            for c in v.iter_mut() {
                *c *= scale;
            }
        }
        // Binary STL stores raw floats (NaN included), and scaling can overflow float32.
        if let Some(v) = mesh
            .vertices_m
            .iter()
            .find(|v| v.iter().any(|c| !c.is_finite()))
        {
            return Err(MeshError::Parse {
                path: path.to_owned(),
                why: format!(
                    "a vertex is {v:?} after scaling by {scale}; coordinates must be finite"
                ),
            });
        }
        Ok(mesh)
    }
}

/// Parses OBJ `v` and `f` records (polygons are fanned into triangles; texture and normal
/// indices after `/` are ignored, negative indices count from the end).
fn parse_obj(text: &str) -> Result<Mesh, String> {
    let mut mesh = Mesh {
        vertices_m: Vec::new(),
        triangles: Vec::new(),
    };
    for (n, line) in text.lines().enumerate() {
        let line_no = n + 1;
        let mut fields = line.split_whitespace();
        match fields.next() {
            Some("v") => {
                let c: Vec<f32> = fields
                    .take(3)
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .map_err(|e| format!("line {line_no}: bad vertex coordinate: {e}"))?;
                if c.len() != 3 || c.iter().any(|x| !x.is_finite()) {
                    return Err(format!(
                        "line {line_no}: a vertex needs three finite coordinates"
                    ));
                }
                mesh.vertices_m.push([c[0], c[1], c[2]]);
            }
            Some("f") => {
                let count = mesh.vertices_m.len() as i64;
                let idx: Vec<u32> = fields
                    .map(|f| {
                        let first = f.split('/').next().unwrap_or("");
                        let i: i64 = first
                            .parse()
                            .map_err(|_| format!("line {line_no}: bad face index {f:?}"))?;
                        let i = if i < 0 { count + i } else { i - 1 };
                        if (0..count).contains(&i) {
                            Ok(i as u32)
                        } else {
                            Err(format!(
                                "line {line_no}: face index {f} is out of range (1..={count})"
                            ))
                        }
                    })
                    .collect::<Result<_, _>>()?;
                if idx.len() < 3 {
                    return Err(format!(
                        "line {line_no}: a face needs at least three vertices"
                    ));
                }
                for k in 1..idx.len() - 1 {
                    mesh.triangles.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    Ok(mesh)
}

/// Parses binary or ASCII STL. A file is binary when its size matches the triangle count in
/// its header (ASCII files can start with `solid` too, so the keyword alone does not decide).
fn parse_stl(bytes: &[u8]) -> Result<Mesh, String> {
    if bytes.len() >= 84 {
        let count = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if bytes.len() == 84 + count * 50 {
            return Ok(parse_stl_binary(&bytes[84..], count));
        }
    }
    let text = std::str::from_utf8(bytes).map_err(|_| {
        "not ASCII STL, and its size does not match a binary STL's triangle count".to_string()
    })?;
    if !text.trim_start().starts_with("solid") {
        return Err("not an STL file: ASCII STL starts with `solid`, and the size does not match a binary STL".into());
    }
    let mut mesh = Mesh {
        vertices_m: Vec::new(),
        triangles: Vec::new(),
    };
    let mut facet: Vec<[f32; 3]> = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut fields = line.split_whitespace();
        match fields.next() {
            Some("vertex") => {
                let c: Vec<f32> = fields
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .map_err(|e| format!("line {}: bad vertex: {e}", n + 1))?;
                if c.len() != 3 || c.iter().any(|x| !x.is_finite()) {
                    return Err(format!(
                        "line {}: a vertex needs three finite coordinates",
                        n + 1
                    ));
                }
                facet.push([c[0], c[1], c[2]]);
            }
            Some("endfacet") => {
                if facet.len() != 3 {
                    return Err(format!(
                        "line {}: a facet needs exactly three vertices, got {}",
                        n + 1,
                        facet.len()
                    ));
                }
                push_triangle(&mut mesh, &facet);
                facet.clear();
            }
            _ => {}
        }
    }
    Ok(mesh)
}

fn parse_stl_binary(records: &[u8], count: usize) -> Mesh {
    let mut mesh = Mesh {
        vertices_m: Vec::with_capacity(count * 3),
        triangles: Vec::with_capacity(count),
    };
    for r in records.chunks_exact(50).take(count) {
        let f = |o: usize| f32::from_le_bytes([r[o], r[o + 1], r[o + 2], r[o + 3]]);
        // Skip the stored normal (12 bytes): it is often wrong, the winding decides.
        let tri: Vec<[f32; 3]> = (0..3)
            .map(|k| [f(12 + 12 * k), f(16 + 12 * k), f(20 + 12 * k)])
            .collect();
        push_triangle(&mut mesh, &tri);
    }
    mesh
}

fn push_triangle(mesh: &mut Mesh, tri: &[[f32; 3]]) {
    let base = mesh.vertices_m.len() as u32;
    mesh.vertices_m.extend_from_slice(tri);
    mesh.triangles.push([base, base + 1, base + 2]);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, bytes: &[u8]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("grasp-sim-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    }

    const TETRA_OBJ: &str = "# tetrahedron, mm\nv 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2/1/1 3 4\n";

    #[test]
    fn obj_parses_and_scales() {
        let mesh = Mesh::from_file(&write("t.obj", TETRA_OBJ.as_bytes()), 0.001).unwrap();
        assert_eq!(mesh.triangles.len(), 4);
        assert!(
            (mesh.volume_m3() - 1e-6 / 6.0).abs() < 1e-12,
            "volume {}",
            mesh.volume_m3()
        );
    }

    #[test]
    fn ascii_and_binary_stl_agree() {
        let tris = [
            [[0.0f32, 0.0, 0.0], [0.0, 10.0, 0.0], [10.0, 0.0, 0.0]],
            [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 10.0]],
            [[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [0.0, 10.0, 0.0]],
            [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]],
        ];
        let mut ascii = String::from("solid t\n");
        let mut binary = vec![0u8; 80];
        binary.extend_from_slice(&(tris.len() as u32).to_le_bytes());
        for t in &tris {
            ascii.push_str(" facet normal 0 0 0\n  outer loop\n");
            binary.extend_from_slice(&[0u8; 12]);
            for v in t {
                use std::fmt::Write as _;
                writeln!(ascii, "   vertex {} {} {}", v[0], v[1], v[2]).unwrap();
                for c in v {
                    binary.extend_from_slice(&c.to_le_bytes());
                }
            }
            ascii.push_str("  endloop\n endfacet\n");
            binary.extend_from_slice(&[0u8; 2]);
        }
        ascii.push_str("endsolid t\n");
        let a = Mesh::from_file(&write("a.stl", ascii.as_bytes()), 1.0).unwrap();
        let b = Mesh::from_file(&write("b.stl", &binary), 1.0).unwrap();
        assert_eq!(a, b);
        assert!((a.volume_m3() - 1000.0 / 6.0).abs() < 1e-3);
    }

    #[test]
    fn bad_mesh_files_say_what_is_wrong() {
        let check = |name: &str, bytes: &[u8], expected: &str| {
            let err = Mesh::from_file(&write(name, bytes), 1.0)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(expected),
                "{name}: {err:?} should contain {expected:?}"
            );
        };
        check(
            "bad_index.obj",
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
            "line 4: face index 9 is out of range",
        );
        check(
            "bad_vertex.obj",
            b"v 0 zero 0\n",
            "line 1: bad vertex coordinate",
        );
        check("empty.obj", b"# nothing\n", "no triangles");
        check("short.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\nendfacet\n", "exactly three vertices");
        check("junk.stl", &[0xffu8; 100], "not ASCII STL");
        check("part.step", b"ISO-10303-21;", "must end in .obj or .stl");
        let missing = Mesh::from_file(Path::new("/nonexistent/part.stl"), 1.0).unwrap_err();
        assert!(matches!(missing, MeshError::Read { .. }));
    }
}
