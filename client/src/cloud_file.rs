//! Reading point clouds from files: PLY (ASCII or binary, `x y z` and optionally
//! `nx ny nz` on the `vertex` element) and PCD (ASCII or binary, `x y z` and optionally
//! `normal_x normal_y normal_z`). Points with a non-finite coordinate (a sensor's missing
//! pixels) are dropped; normals are kept only if every kept point has a unit one.

use std::io::Seek as _;
use std::path::Path;

use grasp_planner::PointCloud;
use nalgebra::{Point3, Vector3};

/// Why a cloud file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CloudFileError {
    /// The file could not be opened or read.
    #[error("{path}: {why}")]
    Read {
        /// The file.
        path: String,
        /// What went wrong.
        why: String,
    },
    /// The extension is neither `.ply` nor `.pcd`.
    #[error("{0}: unknown cloud format (use .ply or .pcd)")]
    Format(String),
    /// The file lacks a coordinate.
    #[error("{path}: no {field} property")]
    MissingField {
        /// The file.
        path: String,
        /// The property.
        field: &'static str,
    },
}

/// Reads a `.ply` or `.pcd` file.
pub fn read_cloud(path: &Path) -> Result<PointCloud, CloudFileError> {
    let name = path.display().to_string();
    let rows = match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("ply") => read_ply(path, &name)?,
        Some("pcd") => read_pcd(path, &name)?,
        _ => return Err(CloudFileError::Format(name)),
    };
    Ok(to_cloud(rows))
}

/// Positions, and normals where the file has them.
type Rows = (Vec<[f32; 3]>, Option<Vec<[f32; 3]>>);

fn to_cloud((points, normals): Rows) -> PointCloud {
    let keep: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].iter().all(|c| c.is_finite()))
        .collect();
    let pts: Vec<Point3<f32>> = keep.iter().map(|&i| Point3::from(points[i])).collect();
    if let Some(n) = normals {
        let ns: Vec<Vector3<f32>> = keep.iter().map(|&i| Vector3::from(n[i])).collect();
        if let Ok(c) = PointCloud::with_normals(pts.clone(), ns) {
            return c;
        }
    }
    // Every point is finite by construction.
    PointCloud::new(pts).unwrap_or_default()
}

fn read_ply(path: &Path, name: &str) -> Result<Rows, CloudFileError> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let read = |why: String| CloudFileError::Read {
        path: name.to_owned(),
        why,
    };
    let file = std::fs::File::open(path).map_err(|e| read(e.to_string()))?;
    let meta = file.metadata().map_err(|e| read(e.to_string()))?;
    let mut reader = ply_rs_bw::parser::Reader::new(std::io::BufReader::new(file));
    let parser = Parser::<DefaultElement>::new();
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| read(e.to_string()))?;
    // Only a regular file has a size to check against (a pipe is read as it comes).
    if meta.is_file() {
        check_ply_claims(&header, meta.len()).map_err(read)?;
    }
    let payload = parser
        .read_payload(&mut reader, &header)
        .map_err(|e| read(e.to_string()))?;
    let vertices = payload
        .get("vertex")
        .ok_or_else(|| read("no vertex element".into()))?;
    let value = |e: &DefaultElement, key: &str| -> Option<f32> {
        Some(match e.get(key)? {
            Property::Float(v) => *v,
            Property::Double(v) => *v as f32,
            Property::Char(v) => f32::from(*v),
            Property::UChar(v) => f32::from(*v),
            Property::Short(v) => f32::from(*v),
            Property::UShort(v) => f32::from(*v),
            Property::Int(v) => *v as f32,
            Property::UInt(v) => *v as f32,
            _ => return None,
        })
    };
    let mut points = Vec::with_capacity(vertices.len());
    for v in vertices {
        let get = |k: &'static str| {
            value(v, k).ok_or(CloudFileError::MissingField {
                path: name.to_owned(),
                field: k,
            })
        };
        points.push([get("x")?, get("y")?, get("z")?]);
    }
    let normals = vertices
        .iter()
        .map(|v| Some([value(v, "nx")?, value(v, "ny")?, value(v, "nz")?]))
        .collect::<Option<Vec<_>>>();
    Ok((points, normals))
}

fn read_pcd(path: &Path, name: &str) -> Result<Rows, CloudFileError> {
    let read = |why: String| CloudFileError::Read {
        path: name.to_owned(),
        why,
    };
    let file = std::fs::File::open(path).map_err(|e| read(e.to_string()))?;
    let meta = file.metadata().map_err(|e| read(e.to_string()))?;
    let mut file = std::io::BufReader::new(file);
    // Only a regular file has a size to check against, and can be read again from the start.
    if meta.is_file() {
        check_pcd_claims(&mut file, meta.len()).map_err(read)?;
        file.rewind().map_err(|e| read(e.to_string()))?;
    }
    let reader = pcd_rs::DynReader::from_reader(file).map_err(|e| read(e.to_string()))?;
    // Records leave out padding fields (`_`), so a field's index counts only the others.
    let fields: Vec<String> = reader
        .meta()
        .field_defs
        .fields
        .iter()
        .filter(|f| f.name != "_")
        .map(|f| f.name.clone())
        .collect();
    let index = |k: &str| fields.iter().position(|f| f == k);
    let need = |k: &'static str| {
        index(k).ok_or(CloudFileError::MissingField {
            path: name.to_owned(),
            field: k,
        })
    };
    let (ix, iy, iz) = (need("x")?, need("y")?, need("z")?);
    let inormal = match (index("normal_x"), index("normal_y"), index("normal_z")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let first = |f: &pcd_rs::Field| -> f32 {
        use pcd_rs::Field as F;
        match f {
            F::F32(v) => v.first().copied().unwrap_or(f32::NAN),
            F::F64(v) => v.first().map_or(f32::NAN, |&x| x as f32),
            F::I8(v) => v.first().map_or(f32::NAN, |&x| f32::from(x)),
            F::U8(v) => v.first().map_or(f32::NAN, |&x| f32::from(x)),
            F::I16(v) => v.first().map_or(f32::NAN, |&x| f32::from(x)),
            F::U16(v) => v.first().map_or(f32::NAN, |&x| f32::from(x)),
            F::I32(v) => v.first().map_or(f32::NAN, |&x| x as f32),
            F::U32(v) => v.first().map_or(f32::NAN, |&x| x as f32),
            F::I64(v) => v.first().map_or(f32::NAN, |&x| x as f32),
            F::U64(v) => v.first().map_or(f32::NAN, |&x| x as f32),
        }
    };
    let (mut points, mut normals) = (Vec::new(), inormal.map(|_| Vec::new()));
    for record in reader {
        let record = record.map_err(|e| read(e.to_string()))?;
        let f = &record.0;
        points.push([first(&f[ix]), first(&f[iy]), first(&f[iz])]);
        if let (Some(out), Some([a, b, c])) = (normals.as_mut(), inormal) {
            out.push([first(&f[a]), first(&f[b]), first(&f[c])]);
        }
    }
    Ok((points, normals))
}

/// Checks the header's element counts against the file's size before the payload is read.
/// The reader loops by the counts, and a binary element without properties reads nothing per
/// record, so `element face 18446744073709551615` alone kept it appending empty records until
/// memory ran out. Every record is taken to need at least a byte, which holds for any
/// element with a property.
fn check_ply_claims(header: &ply_rs_bw::ply::Header, file_len: u64) -> Result<(), String> {
    let mut records = 0u128;
    for element in header.elements.values() {
        records = records.saturating_add(element.count as u128);
        if records > u128::from(file_len) {
            return Err(format!(
                "element {} claims {} records, more than a {file_len}-byte file can hold",
                element.name, element.count
            ));
        }
    }
    Ok(())
}

/// The most bytes LZF expands one byte into: a 3-byte back reference copies 264.
const LZF_MAX_EXPANSION: u64 = 88;

/// What a PCD header claims, read as `pcd_rs` reads it (entries by their uppercased first
/// word, the last of a repeated one winning, `COUNT` 0 meaning 1).
struct PcdClaims {
    data: String,
    points: u64,
    /// Bytes per record in binary (the sum of `SIZE` × `COUNT`).
    record_bytes: u128,
    /// Values per record in ASCII (the sum of `COUNT`).
    record_values: u128,
    /// Where the data starts, bytes from the start of the file.
    data_start: u64,
}

/// The claims of the header `reader` starts with, or `None` where the header is malformed
/// (then `pcd_rs` says what is wrong).
fn pcd_claims(reader: &mut impl std::io::BufRead) -> Option<PcdClaims> {
    let mut entries = std::collections::HashMap::<String, Vec<String>>::new();
    let mut data_start = 0u64;
    loop {
        let mut line = Vec::new();
        let n = reader.read_until(b'\n', &mut line).ok()?;
        if n == 0 {
            return None;
        }
        data_start += n as u64;
        let line = String::from_utf8_lossy(&line);
        let mut tokens = line.split('#').next()?.split_ascii_whitespace();
        let Some(key) = tokens.next().map(str::to_ascii_uppercase) else {
            continue;
        };
        let done = key == "DATA";
        entries.insert(key, tokens.map(str::to_owned).collect());
        if done {
            break;
        }
    }
    let numbers = |key: &str| -> Option<Vec<u64>> {
        entries.get(key)?.iter().map(|t| t.parse().ok()).collect()
    };
    let sizes = numbers("SIZE")?;
    let counts = match entries.get("COUNT") {
        Some(_) => numbers("COUNT")?,
        None => vec![1; sizes.len()],
    };
    if counts.len() != sizes.len() {
        return None;
    }
    let (mut record_bytes, mut record_values) = (0u128, 0u128);
    for (&size, &count) in sizes.iter().zip(&counts) {
        let count = u128::from(count.max(1));
        record_values = record_values.saturating_add(count);
        record_bytes = record_bytes.saturating_add(u128::from(size).saturating_mul(count));
    }
    Some(PcdClaims {
        data: entries.get("DATA")?.first()?.clone(),
        points: *numbers("POINTS")?.first()?,
        record_bytes,
        record_values,
        data_start,
    })
}

/// Checks a PCD header's claims against the file's size before `pcd_rs` trusts them: it
/// allocates the compressed and uncompressed sizes `binary_compressed` data states, indexes
/// the decompressed data by `POINTS`, and sums `COUNT`s and allocates padding fields by
/// them, so a file of a few bytes could otherwise make it allocate gigabytes or panic.
fn check_pcd_claims(reader: &mut impl std::io::BufRead, file_len: u64) -> Result<(), String> {
    let Some(claims) = pcd_claims(reader) else {
        return Ok(());
    };
    let data_len = file_len.saturating_sub(claims.data_start);
    let points = u128::from(claims.points);
    match claims.data.as_str() {
        "binary_compressed" => {
            let mut sizes = [0u8; 8];
            if reader.read_exact(&mut sizes).is_err() {
                return Ok(());
            }
            let [c0, c1, c2, c3, u0, u1, u2, u3] = sizes;
            let compressed = u64::from(u32::from_le_bytes([c0, c1, c2, c3]));
            let uncompressed = u64::from(u32::from_le_bytes([u0, u1, u2, u3]));
            let available = data_len.saturating_sub(8);
            if compressed > available {
                return Err(format!(
                    "binary_compressed data claims {compressed} bytes, but the file holds {available} after its sizes"
                ));
            }
            if uncompressed > LZF_MAX_EXPANSION * compressed {
                return Err(format!(
                    "binary_compressed data claims {uncompressed} bytes uncompressed, more than {compressed} bytes of LZF can hold"
                ));
            }
            let needed = points.saturating_mul(claims.record_bytes);
            if needed != u128::from(uncompressed) {
                return Err(format!(
                    "POINTS {points} of {} bytes each need {needed} bytes, but the binary_compressed data holds {uncompressed}",
                    claims.record_bytes
                ));
            }
        }
        "binary" => {
            let needed = points.saturating_mul(claims.record_bytes);
            if needed > u128::from(data_len) {
                return Err(format!(
                    "POINTS {points} of {} bytes each need {needed} bytes, but the file holds {data_len} after its header",
                    claims.record_bytes
                ));
            }
        }
        "ascii" => {
            // Every ASCII value takes at least a character.
            let needed = points.saturating_mul(claims.record_values);
            if needed > u128::from(data_len) {
                return Err(format!(
                    "POINTS {points} of {} values each need at least {needed} bytes, but the file holds {data_len} after its header",
                    claims.record_values
                ));
            }
        }
        _ => {}
    }
    Ok(())
}

/// Writes a cloud as binary little-endian PLY ([`PointCloud::ply_bytes`]).
pub fn write_ply(path: &Path, cloud: &PointCloud) -> std::io::Result<()> {
    std::fs::write(path, cloud.ply_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("grasp-client-{}-{name}", std::process::id()))
    }

    #[test]
    fn binary_ply_round_trips() {
        let cloud = grasp_planner::synthetic::sphere(0.02, 0.005);
        let path = tmp("sphere.ply");
        write_ply(&path, &cloud).unwrap();
        assert_eq!(read_cloud(&path).unwrap(), cloud);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn ascii_ply_and_pcd_are_read_and_missing_pixels_dropped() {
        let ply = tmp("a.ply");
        std::fs::write(&ply, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 2 3\n").unwrap();
        let c = read_cloud(&ply).unwrap();
        assert_eq!(c.len(), 2);
        assert!(c.normals().is_none());
        let pcd = tmp("a.pcd");
        std::fs::write(
            &pcd,
            "VERSION .7\nFIELDS x y z normal_x normal_y normal_z\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n0 0 0 0 0 1\nnan nan nan 0 0 1\n0.5 0.25 1 1 0 0\n",
        )
        .unwrap();
        let c = read_cloud(&pcd).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c.points()[1], Point3::new(0.5, 0.25, 1.0));
        assert_eq!(c.normals().unwrap()[1], Vector3::new(1.0, 0.0, 0.0));
        assert!(matches!(
            read_cloud(Path::new("x.xyz")),
            Err(CloudFileError::Format(_))
        ));
        std::fs::remove_file(ply).unwrap();
        std::fs::remove_file(pcd).unwrap();
    }
}
