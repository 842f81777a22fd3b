//! Each scene point's neighbours within [`LocalPart::LINK_M`], queried from the KD-tree once
//! per plan and shared by every reading of the part around a start in that plan.
//!
//! Reading the part around a start ([`super::local::LocalPart::around`]) grows a region point
//! by point, each point asking the KD-tree for its neighbours. Within one plan the starts of
//! one part overlap, so they ask about the same points again and again: on heavy sim bins a
//! plan asked 3 to 13 times as many questions as there were distinct points asked about.
//! [`Neighbours`] answers each point's question once and keeps the answer (kiddo's own list,
//! in kiddo's order), so a growing visits exactly what it visited before. (The shorter steps
//! near one grasp, the score's segment and the one-part check, are answered by a
//! [`super::step_grid::StepGrid`] of that grasp's surroundings instead.)
//!
//! What it keeps is bounded: nothing for a scene of over [`Neighbours::MAX_CACHED_POINTS`]
//! points, and no more than [`Neighbours::MAX_CACHED_ENTRIES`] indices in all; past either,
//! the questions go to the KD-tree as before.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Point3;

use crate::kdtree::PointIndex;

use super::local::LocalPart;

/// The neighbours of each point of a scene's cloud within [`LocalPart::LINK_M`], found on
/// first use. Shared by the threads of a plan.
pub(crate) struct Neighbours<'a> {
    index: &'a PointIndex,
    points: &'a [Point3<f32>],
    /// Per point, its neighbours once asked for; empty when the cloud is too large to keep
    /// lists for.
    lists: Box<[OnceLock<Box<[u32]>>]>,
    /// Indices kept over all lists.
    kept: AtomicUsize,
}

impl std::fmt::Debug for Neighbours<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Neighbours")
            .field("points", &self.points.len())
            .field("kept", &self.kept.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl<'a> Neighbours<'a> {
    /// Clouds of more points than this keep no lists (each point costs a list head of 24
    /// bytes whether asked about or not: 3 MiB here).
    pub const MAX_CACHED_POINTS: usize = 1 << 17;
    /// At most this many indices are kept over all lists (16 MiB); the points asked about
    /// after that are answered by the KD-tree each time.
    pub const MAX_CACHED_ENTRIES: usize = 1 << 22;

    /// Neighbour lists over `points`, answered by `index` (built over the same points).
    pub fn new(index: &'a PointIndex, points: &'a [Point3<f32>]) -> Self {
        let lists = if points.len() <= Self::MAX_CACHED_POINTS {
            std::iter::repeat_with(OnceLock::new)
                .take(points.len())
                .collect()
        } else {
            Box::default()
        };
        Self {
            index,
            points,
            lists,
            kept: AtomicUsize::new(0),
        }
    }

    /// Calls `f` with every point within [`LocalPart::LINK_M`] of point `i` (`i` among them),
    /// in the order [`PointIndex::for_each_within`] gives them.
    pub fn for_each(&self, i: usize, mut f: impl FnMut(usize)) {
        match self.list(i) {
            Some(list) => list.iter().for_each(|&j| f(j as usize)),
            None => self
                .index
                .for_each_within(&self.points[i], LocalPart::LINK_M, f),
        }
    }

    /// Point `i`'s kept list, made now if there is room; `None` when there is none.
    fn list(&self, i: usize) -> Option<&[u32]> {
        let slot = self.lists.get(i)?;
        if let Some(list) = slot.get() {
            return Some(list);
        }
        if self.kept.load(Ordering::Relaxed) >= Self::MAX_CACHED_ENTRIES {
            return None;
        }
        let list = slot.get_or_init(|| {
            let list = exact_copy(|list| {
                self.index
                    .for_each_within(&self.points[i], LocalPart::LINK_M, |j| {
                        list.push(u32::try_from(j).expect("a KD-tree item is a u32"));
                    });
            });
            self.kept.fetch_add(list.len(), Ordering::Relaxed);
            list
        });
        Some(list)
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
    use super::super::step_grid::tests::wavy_sheets;
    use super::*;

    fn direct(index: &PointIndex, p: &Point3<f32>, radius_m: f32) -> Vec<usize> {
        let mut v = Vec::new();
        index.for_each_within(p, radius_m, |j| v.push(j));
        v
    }

    #[test]
    fn lists_are_the_kd_trees_answers_in_its_order() {
        let points = wavy_sheets(7, &[0.0]);
        let index = PointIndex::build(&points);
        let neighbours = Neighbours::new(&index, &points);
        let mut asked = 0;
        // Each point twice: the first asks the tree, the second reads the kept list.
        for round in 0..2 {
            for i in (0..points.len()).step_by(37) {
                let mut got = Vec::new();
                neighbours.for_each(i, |j| got.push(j));
                let want = direct(&index, &points[i], LocalPart::LINK_M);
                assert!(!want.is_empty(), "a point is its own neighbour");
                assert_eq!(got, want, "point {i}, round {round}");
                asked += 1;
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
        let points = wavy_sheets(8, &[0.0]);
        let index = PointIndex::build(&points);
        let mut neighbours = Neighbours::new(&index, &points);
        neighbours
            .kept
            .store(Neighbours::MAX_CACHED_ENTRIES, Ordering::Relaxed);
        let mut got = Vec::new();
        neighbours.for_each(500, |j| got.push(j));
        assert_eq!(got, direct(&index, &points[500], LocalPart::LINK_M));
        assert_eq!(neighbours.lists.len(), points.len());
        assert!(neighbours.lists.iter().all(|l| l.get().is_none()));
        // A cloud over the point bound has no list heads at all.
        neighbours.lists = Box::default();
        neighbours.kept.store(0, Ordering::Relaxed);
        let mut got = Vec::new();
        neighbours.for_each(501, |j| got.push(j));
        assert!(!got.is_empty());
        assert_eq!(got, direct(&index, &points[501], LocalPart::LINK_M));
    }
}
