//! Each scene point's neighbours, queried from the KD-tree once per plan and shared by every
//! region growing of that plan.
//!
//! Reading the part around a start ([`super::local::LocalPart::around`]) and the score's local
//! segment both grow regions point by point, each point asking the KD-tree for its
//! neighbours. Within one plan they ask about the same points again and again: the starts of
//! one part overlap, and a grasp's score grows over the part its start was read from. On heavy
//! sim bins a plan asked 3 to 13 times as many questions as there were distinct points asked
//! about. [`Neighbours`] answers each point's question once and keeps the answer (kiddo's own
//! list, in kiddo's order), so a growing visits exactly what it visited before.
//!
//! What it keeps is bounded: nothing for a scene of over [`Neighbours::MAX_CACHED_POINTS`]
//! points, and no more than [`Neighbours::MAX_CACHED_ENTRIES`] indices in all; past either,
//! the questions go to the KD-tree as before.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Point3;

use crate::kdtree::PointIndex;

use super::local::LocalPart;
use super::score::ScoreWeights;

/// The neighbours of each point of a scene's cloud within the two radii the region growings
/// link by, found on first use. Shared by the threads of a plan.
pub(crate) struct Neighbours<'a> {
    index: &'a PointIndex,
    points: &'a [Point3<f32>],
    /// Per radius ([`Radius`]) and point, its neighbours once asked for; empty when the cloud
    /// is too large to keep lists for.
    lists: [Heads; 2],
    /// Indices kept over all lists.
    kept: AtomicUsize,
}

/// One list head per point: its neighbours once asked for.
type Heads = Box<[OnceLock<Box<[u32]>>]>;

/// The radii [`Neighbours`] keeps lists for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Radius {
    /// [`LocalPart::LINK_M`], the part around a start.
    Link,
    /// [`ScoreWeights::SEGMENT_STEP_M`], the score's local segment (the shorter).
    Step,
}

impl Radius {
    /// The radius, metres.
    pub const fn metres(self) -> f32 {
        match self {
            Self::Link => LocalPart::LINK_M,
            Self::Step => ScoreWeights::SEGMENT_STEP_M,
        }
    }
}

// A step list is the link list filtered.
const _: () = assert!(Radius::Step.metres() <= Radius::Link.metres());

impl std::fmt::Debug for Neighbours<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Neighbours")
            .field("points", &self.points.len())
            .field("kept", &self.kept.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl<'a> Neighbours<'a> {
    /// Clouds of more points than this keep no lists (each point costs two list heads of 24
    /// bytes whether asked about or not: 6 MiB here).
    pub const MAX_CACHED_POINTS: usize = 1 << 17;
    /// At most this many indices are kept over all lists (16 MiB); the points asked about
    /// after that are answered by the KD-tree each time.
    pub const MAX_CACHED_ENTRIES: usize = 1 << 22;

    /// Neighbour lists over `points`, answered by `index` (built over the same points).
    pub fn new(index: &'a PointIndex, points: &'a [Point3<f32>]) -> Self {
        let heads = || {
            if points.len() <= Self::MAX_CACHED_POINTS {
                std::iter::repeat_with(OnceLock::new)
                    .take(points.len())
                    .collect()
            } else {
                Box::default()
            }
        };
        Self {
            index,
            points,
            lists: [heads(), heads()],
            kept: AtomicUsize::new(0),
        }
    }

    /// Calls `f` with every point within `radius` of point `i` (`i` among them), in the order
    /// [`PointIndex::for_each_within`] gives them for that radius.
    pub fn for_each(&self, i: usize, radius: Radius, mut f: impl FnMut(usize)) {
        match self.list(i, radius) {
            Some(list) => list.iter().for_each(|&j| f(j as usize)),
            None => self
                .index
                .for_each_within(&self.points[i], radius.metres(), f),
        }
    }

    /// Point `i`'s kept list for `radius`, made now if there is room; `None` when there is
    /// none.
    fn list(&self, i: usize, radius: Radius) -> Option<&[u32]> {
        let slot = self.lists[radius as usize].get(i)?;
        if let Some(list) = slot.get() {
            return Some(list);
        }
        if self.kept.load(Ordering::Relaxed) >= Self::MAX_CACHED_ENTRIES {
            return None;
        }
        let list = slot.get_or_init(|| {
            let list = match radius {
                Radius::Link => self.query(i, radius),
                // The link list if there is one (it is not made for this: a step's query
                // costs less), filtered by kiddo's own distance (squared, summed over x, y,
                // z, the bound included): the tree's answer for the step, in its order.
                Radius::Step => self.lists[Radius::Link as usize][i].get().map_or_else(
                    || self.query(i, radius),
                    |link| {
                        let p = self.points[i];
                        let bound = radius.metres() * radius.metres();
                        exact_copy(|list| {
                            list.extend(link.iter().copied().filter(|&j| {
                                let q = self.points[j as usize];
                                let (dx, dy, dz) = (q.x - p.x, q.y - p.y, q.z - p.z);
                                dx * dx + dy * dy + dz * dz <= bound
                            }));
                        })
                    },
                ),
            };
            self.kept.fetch_add(list.len(), Ordering::Relaxed);
            list
        });
        Some(list)
    }

    /// The KD-tree's answer for point `i` and `radius`.
    fn query(&self, i: usize, radius: Radius) -> Box<[u32]> {
        exact_copy(|list| {
            self.index
                .for_each_within(&self.points[i], radius.metres(), |j| {
                    list.push(u32::try_from(j).expect("a KD-tree item is a u32"));
                });
        })
    }
}

/// The list `fill` writes, made in a buffer the thread keeps and then copied into one
/// allocation of its exact size (a list grown on its own would be reallocated as it grows,
/// and again when boxed: most of the cost of keeping it).
fn exact_copy(fill: impl FnOnce(&mut Vec<u32>)) -> Box<[u32]> {
    thread_local! {
        static BUFFER: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    BUFFER.with_borrow_mut(|list| {
        list.clear();
        fill(list);
        Box::from(list.as_slice())
    })
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Points 1 mm apart on a wavy 10 cm square, jittered: a scanned surface.
    fn surface_points(seed: u64) -> Vec<Point3<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut points = Vec::new();
        for ix in 0..100 {
            for iy in 0..100 {
                let (x, y) = (
                    ix as f32 * 1e-3 + rng.random_range(-3e-4..3e-4),
                    iy as f32 * 1e-3 + rng.random_range(-3e-4..3e-4),
                );
                points.push(Point3::new(
                    x,
                    y,
                    0.01 * (x * 60.0).sin() * (y * 40.0).cos(),
                ));
            }
        }
        points
    }

    fn direct(index: &PointIndex, p: &Point3<f32>, radius_m: f32) -> Vec<usize> {
        let mut v = Vec::new();
        index.for_each_within(p, radius_m, |j| v.push(j));
        v
    }

    #[test]
    fn lists_are_the_kd_trees_answers_in_its_order_for_every_radius() {
        let points = surface_points(7);
        let index = PointIndex::build(&points);
        let neighbours = Neighbours::new(&index, &points);
        let mut asked = 0;
        // Each point twice: the first asks the tree, the second reads the kept list.
        for round in 0..2 {
            for i in (0..points.len()).step_by(37) {
                // The step's list first on odd points, so that it is made both from the
                // link's list and from the tree.
                let radii = if i % 2 == 0 {
                    [Radius::Link, Radius::Step]
                } else {
                    [Radius::Step, Radius::Link]
                };
                for radius in radii {
                    let radius_m = radius.metres();
                    let mut got = Vec::new();
                    neighbours.for_each(i, radius, |j| got.push(j));
                    let want = direct(&index, &points[i], radius_m);
                    assert!(!want.is_empty(), "a point is its own neighbour");
                    assert_eq!(got, want, "point {i}, radius {radius_m} m, round {round}");
                    asked += 1;
                }
            }
        }
        assert!(asked > 500);
        assert!(
            neighbours.kept.load(Ordering::Relaxed) > 0,
            "lists were kept"
        );
    }

    #[test]
    fn past_its_bounds_it_answers_from_the_tree_and_keeps_nothing() {
        let points = surface_points(8);
        let index = PointIndex::build(&points);
        let mut neighbours = Neighbours::new(&index, &points);
        neighbours
            .kept
            .store(Neighbours::MAX_CACHED_ENTRIES, Ordering::Relaxed);
        for radius in [Radius::Link, Radius::Step] {
            let mut got = Vec::new();
            neighbours.for_each(500, radius, |j| got.push(j));
            assert_eq!(got, direct(&index, &points[500], radius.metres()));
        }
        assert!(
            neighbours
                .lists
                .iter()
                .all(|heads| heads.len() == points.len())
        );
        assert!(neighbours.lists.iter().flatten().all(|l| l.get().is_none()));
        // A cloud over the point bound has no list heads at all.
        neighbours.lists = [Box::default(), Box::default()];
        neighbours.kept.store(0, Ordering::Relaxed);
        for radius in [Radius::Link, Radius::Step] {
            let mut got = Vec::new();
            neighbours.for_each(501, radius, |j| got.push(j));
            assert!(!got.is_empty());
            assert_eq!(got, direct(&index, &points[501], radius.metres()));
        }
    }
}
