//! k-means clustering of 3D points (k-means++ seeding, Lloyd iterations), seeded and
//! deterministic. Small on purpose: the planner clusters a few thousand points into K ≈ 6.

use nalgebra::{Point3, Vector3};
use rand::Rng;

/// The clusters of one k-means run.
#[derive(Debug, Clone, PartialEq)]
pub struct Clusters {
    /// Cluster centres (means of their members).
    pub centres: Vec<Point3<f64>>,
    /// For each input point, the index of its cluster.
    pub labels: Vec<usize>,
}

/// Clusters `points` into at most `k` groups (fewer when there are fewer distinct points).
/// Empty input gives no clusters.
#[must_use]
pub fn kmeans(
    points: &[Point3<f32>],
    k: usize,
    max_iterations: usize,
    rng: &mut impl Rng,
) -> Clusters {
    let pts: Vec<Point3<f64>> = points.iter().map(|p| p.cast::<f64>()).collect();
    if pts.is_empty() || k == 0 {
        return Clusters {
            centres: Vec::new(),
            labels: vec![0; pts.len()],
        };
    }
    // k-means++: each next centre is drawn with probability proportional to D².
    let mut centres = vec![pts[rng.random_range(0..pts.len())]];
    let mut d2: Vec<f64> = pts
        .iter()
        .map(|p| (p - centres[0]).norm_squared())
        .collect();
    while centres.len() < k {
        let total: f64 = d2.iter().sum();
        if total <= 0.0 {
            break;
        }
        let mut pick = rng.random_range(0.0..total);
        let mut chosen = pts.len() - 1;
        for (i, &w) in d2.iter().enumerate() {
            if pick < w {
                chosen = i;
                break;
            }
            pick -= w;
        }
        centres.push(pts[chosen]);
        for (d, p) in d2.iter_mut().zip(&pts) {
            *d = d.min((p - pts[chosen]).norm_squared());
        }
    }
    // Lloyd: assign to the nearest centre, move centres to their means, until stable.
    let mut labels = vec![0usize; pts.len()];
    for iteration in 0..max_iterations.max(1) {
        let mut changed = false;
        for (label, p) in labels.iter_mut().zip(&pts) {
            let nearest = nearest_centre(&centres, p);
            changed |= nearest != *label;
            *label = nearest;
        }
        let mut sums = vec![(Vector3::<f64>::zeros(), 0usize); centres.len()];
        for (label, p) in labels.iter().zip(&pts) {
            sums[*label].0 += p.coords;
            sums[*label].1 += 1;
        }
        for (c, (sum, n)) in centres.iter_mut().zip(&sums) {
            if *n > 0 {
                *c = Point3::from(sum / *n as f64);
            }
        }
        if !changed && iteration > 0 {
            break;
        }
    }
    // Drop centres that lost all members, relabelling densely.
    let mut used: Vec<usize> = labels.clone();
    used.sort_unstable();
    used.dedup();
    let remap: Vec<Option<usize>> = (0..centres.len())
        .map(|c| used.binary_search(&c).ok())
        .collect();
    let centres = used.iter().map(|&c| centres[c]).collect();
    let labels = labels.iter().map(|&l| remap[l].unwrap_or(0)).collect();
    Clusters { centres, labels }
}

fn nearest_centre(centres: &[Point3<f64>], p: &Point3<f64>) -> usize {
    let mut best = (0, f64::INFINITY);
    for (i, c) in centres.iter().enumerate() {
        let d = (p - c).norm_squared();
        if d < best.1 {
            best = (i, d);
        }
    }
    best.0
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn blobs() -> Vec<Point3<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let centres = [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.1]];
        let mut pts = Vec::new();
        for c in centres {
            for _ in 0..200 {
                pts.push(Point3::new(
                    c[0] + rng.random_range(-0.02..0.02),
                    c[1] + rng.random_range(-0.02..0.02),
                    c[2] + rng.random_range(-0.02..0.02),
                ));
            }
        }
        pts
    }

    #[test]
    fn separates_well_separated_blobs() {
        let pts = blobs();
        let c = kmeans(&pts, 3, 50, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(c.centres.len(), 3);
        for blob in 0..3 {
            let labels = &c.labels[blob * 200..(blob + 1) * 200];
            assert!(labels.iter().all(|&l| l == labels[0]), "blob {blob} split");
        }
        let mut firsts: Vec<usize> = (0..3).map(|b| c.labels[b * 200]).collect();
        firsts.dedup();
        assert_eq!(firsts.len(), 3);
    }

    #[test]
    fn same_seed_same_clusters() {
        let pts = blobs();
        let a = kmeans(&pts, 6, 50, &mut ChaCha8Rng::seed_from_u64(9));
        let b = kmeans(&pts, 6, 50, &mut ChaCha8Rng::seed_from_u64(9));
        assert_eq!(a, b);
    }

    #[test]
    fn fewer_points_than_k() {
        let pts = vec![Point3::new(0.0f32, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0)];
        let c = kmeans(&pts, 6, 10, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(c.centres.len(), 2);
        assert!(
            kmeans(&[], 6, 10, &mut ChaCha8Rng::seed_from_u64(1))
                .centres
                .is_empty()
        );
    }
}
