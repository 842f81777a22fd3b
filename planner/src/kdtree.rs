//! A KD-tree over a point set (kiddo's `ImmutableKdTree`: the mutable tree degrades on flat
//! clouds such as a bin floor, where many points share one coordinate).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;

/// Nearest-neighbour and radius queries over a fixed set of points; items are indices into
/// the slice the index was built from.
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    len: usize,
}

impl std::fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointIndex")
            .field("len", &self.len)
            .finish_non_exhaustive()
    }
}

/// Clouds of at least this many points are indexed on the rayon pool's threads (kiddo's
/// recursive parallel construction, which builds the same tree as its serial one: see the
/// test). Below it a build takes about a millisecond; kiddo's own default threshold (262,144)
/// would leave a 220k-point bin cloud to one core.
pub const PARALLEL_BUILD_POINTS: usize = 32_768;

impl PointIndex {
    /// Builds the tree. An empty slice gives an index whose queries find nothing.
    #[must_use]
    pub fn build(points: &[Point3<f32>]) -> Self {
        let entries: Vec<[f32; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = if entries.is_empty() {
            None
        } else {
            ImmutableKdTree::builder()
                .with_parallel_construction_threshold(PARALLEL_BUILD_POINTS)
                .build_from_slice(&entries)
                .ok()
        };
        Self {
            tree,
            len: points.len(),
        }
    }

    /// Number of indexed points.
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index holds no points.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The nearest point: `(index, squared distance in m²)`.
    #[must_use]
    pub fn nearest(&self, p: &Point3<f32>) -> Option<(usize, f32)> {
        let tree = self.tree.as_ref()?;
        let found = tree
            .query(&[p.x, p.y, p.z])
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((found.item as usize, found.distance))
    }

    /// Indices of the `k` nearest points, nearest first.
    #[must_use]
    pub fn nearest_n(&self, p: &Point3<f32>, k: usize) -> Vec<usize> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(&[p.x, p.y, p.z])
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .collect()
    }

    /// Indices of every point within `radius_m` of `p`, in no particular order.
    #[must_use]
    pub fn within(&self, p: &Point3<f32>, radius_m: f32) -> Vec<usize> {
        let mut found = Vec::new();
        self.for_each_within(p, radius_m, |i| found.push(i));
        found
    }

    /// Calls `f` with the index of every point within `radius_m` of `p`, in the order
    /// [`PointIndex::within`] lists them, without collecting them.
    pub fn for_each_within(&self, p: &Point3<f32>, radius_m: f32, mut f: impl FnMut(usize)) {
        let Some(tree) = self.tree.as_ref() else {
            return;
        };
        tree.query(&[p.x, p.y, p.z])
            .within::<SquaredEuclidean<f32>>(radius_m * radius_m)
            .unsorted()
            .visit(|r| f(r.item as usize));
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn brute_nearest(points: &[Point3<f32>], q: &Point3<f32>) -> f32 {
        points
            .iter()
            .map(|p| (p - q).norm_squared())
            .fold(f32::INFINITY, f32::min)
    }

    fn arb_points() -> impl Strategy<Value = Vec<Point3<f32>>> {
        prop::collection::vec((-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0), 1..400).prop_map(|v| {
            v.into_iter()
                .map(|(x, y, z)| Point3::new(x, y, z))
                .collect()
        })
    }

    proptest! {
        #[test]
        fn nearest_matches_brute_force(points in arb_points(), q in (-1.5f32..1.5, -1.5f32..1.5, -1.5f32..1.5)) {
            let q = Point3::new(q.0, q.1, q.2);
            let index = PointIndex::build(&points);
            let (i, d2) = index.nearest(&q).unwrap();
            let brute = brute_nearest(&points, &q);
            // Ties may pick another index; the distance must be the minimum.
            prop_assert!((d2 - brute).abs() <= 1e-6, "kd {} brute {}", d2, brute);
            prop_assert!(((points[i] - q).norm_squared() - brute).abs() <= 1e-6);
        }

        #[test]
        fn within_matches_brute_force(points in arb_points(), r in 0.05f32..0.8) {
            let q = Point3::origin();
            let index = PointIndex::build(&points);
            let mut got = index.within(&q, r);
            got.sort_unstable();
            let want: Vec<usize> = (0..points.len()).filter(|&i| points[i].coords.norm_squared() <= r * r).collect();
            // Points exactly on the boundary may round either way.
            let boundary = |i: &usize| (points[*i].coords.norm_squared() - r * r).abs() < 1e-6;
            let got_core: Vec<usize> = got.iter().copied().filter(|i| !boundary(i)).collect();
            let want_core: Vec<usize> = want.iter().copied().filter(|i| !boundary(i)).collect();
            prop_assert_eq!(got_core, want_core);
        }

        #[test]
        fn knn_matches_brute_force(points in arb_points(), k in 1usize..12) {
            let q = Point3::new(0.1, -0.2, 0.3);
            let index = PointIndex::build(&points);
            let got = index.nearest_n(&q, k);
            let mut d: Vec<f32> = points.iter().map(|p| (p - q).norm_squared()).collect();
            d.sort_by(f32::total_cmp);
            prop_assert_eq!(got.len(), k.min(points.len()));
            for (rank, i) in got.iter().enumerate() {
                prop_assert!(((points[*i] - q).norm_squared() - d[rank]).abs() <= 1e-6);
            }
        }
    }

    #[test]
    fn flat_cloud_is_handled() {
        // A bin floor: every point has z = 0. The mutable kiddo tree fails on such input.
        let points: Vec<Point3<f32>> = (0..100_000)
            .map(|i| Point3::new((i % 400) as f32 * 1e-3, (i / 400) as f32 * 1e-3, 0.0))
            .collect();
        let index = PointIndex::build(&points);
        let q = Point3::new(0.1005, 0.0502, 0.01);
        let (_, d2) = index.nearest(&q).unwrap();
        assert!((d2 - brute_nearest(&points, &q)).abs() < 1e-9);
    }

    /// The parallel build gives the tree the serial build gives, item for item, whatever
    /// the pool's thread count: the same request gets the same answer on any machine.
    #[test]
    fn the_parallel_build_is_the_serial_tree() {
        let points: Vec<[f32; 3]> = (0..3 * PARALLEL_BUILD_POINTS as u32)
            .map(|i| {
                let t = i as f32 * 0.618_034;
                [t.fract(), (t * 0.37).fract(), (i % 9) as f32 * 1e-3]
            })
            .collect();
        let serial: ImmutableKdTree<f32, 3> = ImmutableKdTree::builder()
            .with_serial_construction()
            .build_from_slice(&points)
            .unwrap();
        let want: Vec<(u32, [f32; 3])> = serial.iter().collect();
        assert_eq!(want.len(), points.len());
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let cloud: Vec<Point3<f32>> = points.iter().map(|p| Point3::from(*p)).collect();
            let index = pool.install(|| PointIndex::build(&cloud));
            let got: Vec<(u32, [f32; 3])> = index.tree.as_ref().unwrap().iter().collect();
            assert!(got == want, "{threads} threads built another tree");
        }
    }

    #[test]
    fn empty_index_finds_nothing() {
        let index = PointIndex::build(&[]);
        assert!(index.nearest(&Point3::origin()).is_none());
        assert!(index.within(&Point3::origin(), 1.0).is_empty());
        assert!(index.nearest_n(&Point3::origin(), 3).is_empty());
    }
}
