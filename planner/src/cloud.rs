//! Point clouds: positions with optional unit normals, and the operations on them.
//!
//! Storage is `f32`; the solver converts to [`crate::math::Real`] where precision matters.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::kdtree::PointIndex;

/// Errors raised by cloud construction and operations.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CloudError {
    /// The cloud has no points.
    #[error("the point cloud is empty")]
    Empty,
    /// Work on the cloud was stopped before it finished.
    #[error("stopped before the cloud was prepared: {0:?}")]
    Stopped(crate::cancel::Stopped),
    /// A point has a NaN or infinite coordinate.
    #[error("point {index} is not finite: ({x}, {y}, {z})")]
    NonFinitePoint {
        /// Index of the offending point.
        index: usize,
        /// Its coordinates as given.
        x: f32,
        /// Its coordinates as given.
        y: f32,
        /// Its coordinates as given.
        z: f32,
    },
    /// A normal is not finite or not of unit length.
    #[error("normal {index} is not a finite unit vector (length {length})")]
    BadNormal {
        /// Index of the offending normal.
        index: usize,
        /// Its length.
        length: f32,
    },
    /// Normals and points disagree in count.
    #[error("{normals} normals given for {points} points")]
    NormalCountMismatch {
        /// Number of points.
        points: usize,
        /// Number of normals.
        normals: usize,
    },
    /// An operation needs normals and the cloud has none.
    #[error("the point cloud has no normals; estimate them first")]
    MissingNormals,
    /// A parameter is outside its valid range.
    #[error("invalid parameter {name} = {value}: {why}")]
    InvalidParameter {
        /// Parameter name, with its unit.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What the range is.
        why: &'static str,
    },
}

/// An axis-aligned box, metres, in the cloud's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    /// Lower corner.
    pub min: [f64; 3],
    /// Upper corner.
    pub max: [f64; 3],
}

impl Aabb {
    /// Whether `p` lies inside (boundary included).
    #[must_use]
    pub fn contains(&self, p: &Point3<f32>) -> bool {
        (0..3).all(|k| f64::from(p[k]) >= self.min[k] && f64::from(p[k]) <= self.max[k])
    }

    /// Whether the box has positive extent on every axis and finite corners.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        (0..3).all(|k| {
            self.min[k].is_finite() && self.max[k].is_finite() && self.min[k] < self.max[k]
        })
    }
}

/// A point cloud in one frame, metres. Normals, when present, are unit length and one per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    points: Vec<Point3<f32>>,
    normals: Option<Vec<Vector3<f32>>>,
}

/// Most neighbours a normal may be estimated from: beyond this PCA gains nothing on a sensor
/// cloud, and the cost grows with `k` per point.
pub const MAX_NORMAL_NEIGHBOURS: usize = 64;

/// The rule on the neighbour count of normal estimation: 3 (a plane needs them) to
/// [`MAX_NORMAL_NEIGHBOURS`].
pub fn check_normal_neighbours(k: usize) -> Result<(), CloudError> {
    if (3..=MAX_NORMAL_NEIGHBOURS).contains(&k) {
        Ok(())
    } else {
        Err(CloudError::InvalidParameter {
            name: "k",
            value: k as f64,
            why: "PCA needs 3 to 64 neighbours (MAX_NORMAL_NEIGHBOURS)",
        })
    }
}

/// Points per chunk of normal estimation between cancellation checks (about a millisecond of
/// work at the largest `k`).
pub const NORMALS_CHUNK: usize = 4096;

/// [`crate::math::UNIT_LENGTH_TOLERANCE`] at the stored precision.
const UNIT_TOLERANCE: f32 = crate::math::UNIT_LENGTH_TOLERANCE as f32;

impl PointCloud {
    /// A cloud of positions only. Every coordinate must be finite.
    pub fn new(points: Vec<Point3<f32>>) -> Result<Self, CloudError> {
        check_points(&points)?;
        Ok(Self {
            points,
            normals: None,
        })
    }

    /// A cloud with one unit normal per point.
    pub fn with_normals(
        points: Vec<Point3<f32>>,
        normals: Vec<Vector3<f32>>,
    ) -> Result<Self, CloudError> {
        check_points(&points)?;
        if normals.len() != points.len() {
            return Err(CloudError::NormalCountMismatch {
                points: points.len(),
                normals: normals.len(),
            });
        }
        for (index, n) in normals.iter().enumerate() {
            let length = n.norm();
            if !length.is_finite() || (length - 1.0).abs() > UNIT_TOLERANCE {
                return Err(CloudError::BadNormal { index, length });
            }
        }
        Ok(Self {
            points,
            normals: Some(normals),
        })
    }

    /// Number of points.
    #[must_use]
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the cloud has no points.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The positions.
    #[must_use]
    pub fn points(&self) -> &[Point3<f32>] {
        &self.points
    }

    /// The normals, if the cloud has them.
    #[must_use]
    pub fn normals(&self) -> Option<&[Vector3<f32>]> {
        self.normals.as_deref()
    }

    /// The cloud as a binary little-endian PLY file: `x y z` as `float`, and `nx ny nz` when
    /// it has normals; the one PLY writer (the sim's scene directories, the client's files,
    /// the robot agent's kept clouds).
    #[must_use]
    pub fn ply_bytes(&self) -> Vec<u8> {
        let mut header = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
            self.len()
        );
        if self.normals.is_some() {
            header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
        }
        header.push_str("end_header\n");
        let per_point = if self.normals.is_some() { 24 } else { 12 };
        let mut out = Vec::with_capacity(header.len() + self.len() * per_point);
        out.extend_from_slice(header.as_bytes());
        for (i, p) in self.points.iter().enumerate() {
            for c in [p.x, p.y, p.z] {
                out.extend_from_slice(&c.to_le_bytes());
            }
            if let Some(n) = &self.normals {
                for c in [n[i].x, n[i].y, n[i].z] {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        out
    }

    /// The points inside `region`, with their normals.
    #[must_use]
    pub fn crop(&self, region: &Aabb) -> Self {
        let keep: Vec<usize> = (0..self.len())
            .filter(|&i| region.contains(&self.points[i]))
            .collect();
        self.select(&keep)
    }

    /// The points at `indices`, in that order, with their normals.
    #[must_use]
    pub fn select(&self, indices: &[usize]) -> Self {
        Self {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| indices.iter().map(|&i| n[i]).collect()),
        }
    }

    /// Voxel-grid downsampling: one point per occupied voxel of edge `voxel_size_m`, the
    /// centroid of the points in it (and their renormalised mean normal). The output order is
    /// the voxels' lexicographic order, so the result is deterministic.
    pub fn voxel_downsample(&self, voxel_size_m: f32) -> Result<Self, CloudError> {
        if !(voxel_size_m.is_finite() && voxel_size_m > 0.0) {
            return Err(CloudError::InvalidParameter {
                name: "voxel_size_m",
                value: f64::from(voxel_size_m),
                why: "must be a positive number of metres",
            });
        }
        let key = |p: &Point3<f32>| {
            [
                (p.x / voxel_size_m).floor() as i64,
                (p.y / voxel_size_m).floor() as i64,
                (p.z / voxel_size_m).floor() as i64,
            ]
        };
        let mut order: Vec<([i64; 3], usize)> = self
            .points
            .iter()
            .enumerate()
            .map(|(i, p)| (key(p), i))
            .collect();
        order.sort_unstable();
        let mut points = Vec::new();
        let mut normals = self.normals.as_ref().map(|_| Vec::new());
        let mut start = 0;
        while start < order.len() {
            let mut end = start;
            while end < order.len() && order[end].0 == order[start].0 {
                end += 1;
            }
            let group = &order[start..end];
            let mut sum = Vector3::<f64>::zeros();
            for &(_, i) in group {
                sum += self.points[i].coords.cast::<f64>();
            }
            points.push(Point3::from((sum / group.len() as f64).cast::<f32>()));
            if let (Some(out), Some(src)) = (normals.as_mut(), self.normals.as_ref()) {
                let mut n = Vector3::<f32>::zeros();
                for &(_, i) in group {
                    n += src[i];
                }
                // Opposite normals in one voxel (a thin wall) cancel; fall back to the first.
                out.push(n.try_normalize(1e-6).unwrap_or(src[group[0].1]));
            }
            start = end;
        }
        Ok(Self { points, normals })
    }

    /// Estimates a unit normal per point: the least-variance direction (PCA) of its `k`
    /// nearest neighbours, flipped to face `viewpoint` (a camera position, same frame), except
    /// on the silhouette, where a normal nearly across the ray to the viewpoint takes the side
    /// of the smooth surface it continues (see [`SILHOUETTE_COS`]).
    pub fn estimate_normals(&mut self, k: usize, viewpoint: Point3<f32>) -> Result<(), CloudError> {
        if self.is_empty() {
            return Err(CloudError::Empty);
        }
        let index = PointIndex::build(&self.points);
        self.estimate_normals_with(&index, k, viewpoint, &crate::cancel::Cancel::new())
    }

    /// [`Self::estimate_normals`] with a KD-tree the caller already built over these points
    /// (so that indexing a cloud for planning builds its tree once).
    ///
    /// `cancel` is checked before each chunk of [`NORMALS_CHUNK`] points: a stopped
    /// estimation leaves the cloud without normals and returns [`CloudError::Stopped`].
    pub fn estimate_normals_with(
        &mut self,
        index: &PointIndex,
        k: usize,
        viewpoint: Point3<f32>,
        cancel: &crate::cancel::Cancel,
    ) -> Result<(), CloudError> {
        if self.is_empty() {
            return Err(CloudError::Empty);
        }
        check_normal_neighbours(k)?;
        let k = k.min(self.len());
        // Written in place, chunk by chunk: one allocation, however many chunks.
        let mut normals = vec![Vector3::zeros(); self.len()];
        // The silhouette points and their neighbours, kept from this pass for the orientation
        // pass (in point order: the chunks are collected in order).
        let silhouette: Vec<(usize, Vec<usize>)> = normals
            .par_chunks_mut(NORMALS_CHUNK)
            .zip(self.points.par_chunks(NORMALS_CHUNK))
            .enumerate()
            .map(|(c, (out, chunk))| {
                if let Some(why) = cancel.check() {
                    return Err(CloudError::Stopped(why));
                }
                let mut unsure = Vec::new();
                for (j, (n_out, p)) in out.iter_mut().zip(chunk).enumerate() {
                    let neighbours = index.nearest_n(p, k);
                    let n = pca_normal(neighbours.iter().map(|&i| &self.points[i]));
                    let to_view = viewpoint - p;
                    *n_out = if n.dot(&to_view) < 0.0 { -n } else { n };
                    if to_view
                        .try_normalize(1e-9)
                        .is_some_and(|v| n.dot(&v).abs() < SILHOUETTE_COS)
                    {
                        unsure.push((c * NORMALS_CHUNK + j, neighbours));
                    }
                }
                Ok(unsure)
            })
            .collect::<Result<Vec<_>, _>>()?
            .concat();
        orient_silhouette(&mut normals, &silhouette, cancel)?;
        self.normals = Some(normals);
        Ok(())
    }

    /// Drops every point with a non-finite coordinate (what a sensor reports for a missing
    /// pixel), returning the cleaned cloud and how many points were dropped.
    #[must_use]
    pub fn finite_only(points: &[Point3<f32>]) -> (Vec<Point3<f32>>, usize) {
        let kept: Vec<Point3<f32>> = points
            .iter()
            .copied()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .collect();
        let dropped = points.len() - kept.len();
        (kept, dropped)
    }

    /// Appends another cloud. Both must have normals, or neither keeps them.
    pub fn extend(&mut self, other: &Self) {
        self.points.extend_from_slice(&other.points);
        match (&mut self.normals, &other.normals) {
            (Some(a), Some(b)) => a.extend_from_slice(b),
            _ => self.normals = None,
        }
    }
}

fn check_points(points: &[Point3<f32>]) -> Result<(), CloudError> {
    for (index, p) in points.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            return Err(CloudError::NonFinitePoint {
                index,
                x: p.x,
                y: p.y,
                z: p.z,
            });
        }
    }
    Ok(())
}

/// A normal within this cosine of perpendicular to the ray to the viewpoint lies on the
/// part's silhouette as the sensor saw it (cos 70°): there the viewpoint does not decide which
/// way the surface faces (a cylinder's flank at and below its equator, flipped either way by
/// sensor noise), so its orientation comes from its neighbours.
pub const SILHOUETTE_COS: f32 = 0.34;

/// Neighbouring normals this far apart or more (cos 60°) pass no orientation across: the edge
/// between them is a crease, where "the same side" means nothing.
const ORIENTATION_MIN_COS: f32 = 0.5;

/// Re-orients the silhouette normals ([`SILHOUETTE_COS`]) from the surface they continue:
/// starting from the normals the viewpoint orients with confidence, each silhouette normal
/// takes the side of the neighbour it is most nearly parallel to, best-aligned first (the
/// minimum-spanning-tree propagation of Hoppe et al., 1992, seeded by the viewpoint). A
/// silhouette normal reached across no smooth edge keeps the viewpoint's side.
/// `silhouette` holds each silhouette point with the neighbours its normal was estimated
/// from, in point order; the propagation runs in one order, so the result is deterministic.
/// `cancel` is checked every [`NORMALS_CHUNK`] orientations.
fn orient_silhouette(
    normals: &mut [Vector3<f32>],
    silhouette: &[(usize, Vec<usize>)],
    cancel: &crate::cancel::Cancel,
) -> Result<(), CloudError> {
    use std::cmp::Reverse;
    use std::collections::{BinaryHeap, HashMap};

    let unsure: Vec<usize> = silhouette.iter().map(|(i, _)| *i).collect();
    let neighbours: Vec<&[usize]> = silhouette.iter().map(|(_, n)| n.as_slice()).collect();
    let slot: HashMap<usize, usize> = unsure.iter().enumerate().map(|(s, &i)| (i, s)).collect();
    let mut oriented = vec![false; unsure.len()];
    // (alignment as ordered bits, the slot to orient (lowest first on ties), the neighbour
    // whose side it takes).
    let mut heap: BinaryHeap<(u32, Reverse<usize>, usize)> = BinaryHeap::new();
    let offer = |heap: &mut BinaryHeap<_>, to: usize, from: usize, normals: &[Vector3<f32>]| {
        let alignment = normals[unsure[to]].dot(&normals[from]).abs();
        if alignment >= ORIENTATION_MIN_COS {
            heap.push((alignment.to_bits(), Reverse(to), from));
        }
    };
    for (s, list) in neighbours.iter().enumerate() {
        for &j in *list {
            if !slot.contains_key(&j) {
                offer(&mut heap, s, j, normals);
            }
        }
    }
    let mut done = 0usize;
    while let Some((_, Reverse(s), from)) = heap.pop() {
        if oriented[s] {
            continue;
        }
        oriented[s] = true;
        done += 1;
        if done.is_multiple_of(NORMALS_CHUNK)
            && let Some(why) = cancel.check()
        {
            return Err(CloudError::Stopped(why));
        }
        let i = unsure[s];
        if normals[i].dot(&normals[from]) < 0.0 {
            normals[i] = -normals[i];
        }
        for &j in neighbours[s] {
            if let Some(&t) = slot.get(&j)
                && !oriented[t]
            {
                offer(&mut heap, t, i, normals);
            }
        }
    }
    Ok(())
}

/// The eigenvector of the smallest eigenvalue of the neighbourhood covariance.
fn pca_normal<'a>(neighbours: impl Iterator<Item = &'a Point3<f32>>) -> Vector3<f32> {
    let pts: Vec<Vector3<f64>> = neighbours.map(|p| p.coords.cast::<f64>()).collect();
    let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let mut cov = Matrix3::<f64>::zeros();
    for p in &pts {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |best, (i, &v)| if v < best.1 { (i, v) } else { best },
        );
    let n = eig.eigenvectors.column(imin).into_owned();
    n.try_normalize(1e-12)
        .unwrap_or_else(Vector3::z)
        .cast::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, spacing: f32) -> Vec<Point3<f32>> {
        let mut pts = Vec::new();
        for i in 0..n {
            for j in 0..n {
                pts.push(Point3::new(i as f32 * spacing, j as f32 * spacing, 0.0));
            }
        }
        pts
    }

    #[test]
    fn nan_point_is_named() {
        let err =
            PointCloud::new(vec![Point3::origin(), Point3::new(0.0, f32::NAN, 1.0)]).unwrap_err();
        assert!(
            matches!(err, CloudError::NonFinitePoint { index: 1, .. }),
            "{err}"
        );
    }

    #[test]
    fn normals_must_be_unit_and_counted() {
        let pts = vec![Point3::origin(); 2];
        assert!(matches!(
            PointCloud::with_normals(pts.clone(), vec![Vector3::z()]),
            Err(CloudError::NormalCountMismatch {
                points: 2,
                normals: 1
            })
        ));
        assert!(matches!(
            PointCloud::with_normals(pts, vec![Vector3::z(), Vector3::new(0.0, 0.0, 2.0)]),
            Err(CloudError::BadNormal { index: 1, .. })
        ));
    }

    #[test]
    fn normals_of_a_plane_face_the_viewpoint() {
        let mut cloud = PointCloud::new(grid(20, 0.002)).unwrap();
        cloud
            .estimate_normals(10, Point3::new(0.0, 0.0, -1.0))
            .unwrap();
        for n in cloud.normals().unwrap() {
            assert!((n.z + 1.0).abs() < 1e-4, "{n:?}");
        }
    }

    #[test]
    fn voxel_downsample_keeps_one_point_per_voxel() {
        let cloud = PointCloud::new(grid(20, 0.001)).unwrap();
        let down = cloud.voxel_downsample(0.005).unwrap();
        assert_eq!(down.len(), 16);
        // Each 5x5 block's centroid is at 2 mm inside its voxel.
        assert!((down.points()[0].x - 0.002).abs() < 1e-6);
        assert!(cloud.voxel_downsample(0.0).is_err());
        assert!(cloud.voxel_downsample(f32::NAN).is_err());
    }

    #[test]
    fn crop_keeps_inside_points_only() {
        let cloud = PointCloud::new(grid(10, 0.01)).unwrap();
        let region = Aabb {
            min: [0.015, -1.0, -1.0],
            max: [0.035, 1.0, 1.0],
        };
        let cropped = cloud.crop(&region);
        assert_eq!(cropped.len(), 20);
        assert!(cropped.points().iter().all(|p| region.contains(p)));
    }

    #[test]
    fn finite_only_drops_missing_pixels() {
        let (kept, dropped) = PointCloud::finite_only(&[
            Point3::origin(),
            Point3::new(f32::NAN, 0.0, 0.0),
            Point3::new(0.0, f32::INFINITY, 0.0),
        ]);
        assert_eq!((kept.len(), dropped), (1, 2));
    }
}
