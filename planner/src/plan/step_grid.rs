//! The scene points within a ball around a grasp, bucketed into cubic cells at least a step
//! across, for the region growings that link points by short steps near one grasp: the
//! score's local segment and the one-part check.
//!
//! Each of them grows over a few hundred to a few thousand points within a few centimetres of
//! the TCP, asking each point for its neighbours within the step. On heavy sim bins of pins a
//! score segment holds about 1,600 points with 29 neighbours each; asked of the KD-tree, each
//! question took about 1.7 µs, and those questions were over a third of a learned plan's
//! evaluation time. A [`StepGrid`] asks the tree once, for the ball, and answers each point
//! from the 27 cells around it (about 90 points scanned, 0.6 µs).
//!
//! What the growings compute does not depend on the order neighbours come in (each grows a
//! connected set under a symmetric rule), so the grid's order, cell by cell, changes nothing
//! they report.

use nalgebra::{Point3, Vector3};

use crate::kdtree::PointIndex;

/// A ball of scene points in cells; see the module documentation.
pub(super) struct StepGrid {
    /// The low corner of the grid's box: the box bounding the ball's points.
    origin: Point3<f32>,
    /// Cells per metre: a cell's edge is at least the step.
    per_m: f32,
    /// Cells along x, y and z.
    cells: [usize; 3],
    /// Per cell (x fastest, then y, then z), where its points start in `items`, and one entry
    /// past the last cell.
    starts: Vec<u32>,
    /// The ball's points (indices into `points`), cell by cell.
    items: Vec<u32>,
    /// Their coordinates, in the same order (read where they lie, not through `points`).
    coordinates: Vec<[f32; 3]>,
    /// The step, squared, m².
    step2: f32,
}

impl StepGrid {
    /// At most this many cells across the ball, plus one (a box of 274,625 cells at most,
    /// 1 MiB of starts): a ball wider than this many steps gets cells coarser than the step,
    /// which only makes each answer scan more points.
    pub const MAX_CELLS_PER_AXIS: usize = 64;
    /// A cell is this much wider than the step, so that a neighbour within the step lies in
    /// one of the 27 cells around a point whatever the rounding of their cell coordinates.
    const CELL_SLACK: f32 = 1.001;

    /// The points of `index` (built over `points`) within `radius_m` plus `step_m` of
    /// `centre`, ready to answer which of them lie within `step_m` of a point. Every point a
    /// growing confined to `radius_m` of `centre` may reach is there.
    pub fn around(
        points: &[Point3<f32>],
        index: &PointIndex,
        centre: &Point3<f32>,
        radius_m: f32,
        step_m: f32,
    ) -> Self {
        let half = radius_m + step_m;
        let cell_m = (step_m * Self::CELL_SLACK).max(2.0 * half / Self::MAX_CELLS_PER_AXIS as f32);
        let per_m = cell_m.recip();
        let mut inside = Vec::new();
        index.for_each_within(centre, half, |j| inside.push(j));
        // The box bounds the points found (on a bin's parts, a slab rather than the ball's
        // cube); coordinates within it run from 0 to its extent in cells, the end included.
        let (low, high) = inside.iter().fold(
            (
                Vector3::repeat(f32::INFINITY),
                Vector3::repeat(f32::NEG_INFINITY),
            ),
            |(low, high), &j| (low.inf(&points[j].coords), high.sup(&points[j].coords)),
        );
        let (origin, cells) = if inside.is_empty() {
            (*centre, [1; 3])
        } else {
            let cells = [0, 1, 2].map(|a| ((high[a] - low[a]) * per_m).floor() as usize + 1);
            (Point3::from(low), cells)
        };
        let mut grid = Self {
            origin,
            per_m,
            cells,
            starts: vec![0; cells.iter().product::<usize>() + 1],
            items: vec![0; inside.len()],
            coordinates: vec![[0.0; 3]; inside.len()],
            step2: step_m * step_m,
        };
        // A counting sort by cell: counts, their running sums (each cell's end), then each
        // point put just before its cell's end, last first, which leaves each cell's start.
        let cell_of: Vec<u32> = inside
            .iter()
            .map(|&j| {
                let c = grid.cell(&points[j]);
                let [x, y, z] = [0, 1, 2].map(|a| c[a].clamp(0, cells[a] as i64 - 1) as usize);
                u32::try_from((z * cells[1] + y) * cells[0] + x).expect("at most 65³ cells")
            })
            .collect();
        for &c in &cell_of {
            grid.starts[c as usize] += 1;
        }
        for c in 1..grid.starts.len() {
            grid.starts[c] += grid.starts[c - 1];
        }
        for (&j, &c) in inside.iter().zip(&cell_of).rev() {
            let c = c as usize;
            grid.starts[c] -= 1;
            let at = grid.starts[c] as usize;
            grid.items[at] = u32::try_from(j).expect("a KD-tree item is a u32");
            grid.coordinates[at] = points[j].coords.into();
        }
        grid
    }

    /// `p`'s cell coordinates (outside the box's cells when `p` is outside the box).
    fn cell(&self, p: &Point3<f32>) -> [i64; 3] {
        let d = (p - self.origin) * self.per_m;
        [d.x, d.y, d.z].map(|c| c.floor() as i64)
    }

    /// Calls `f` with every point of the ball within the step of `p` (the distance squared
    /// and summed over x, y and z, the bound included: the KD-tree's own rule), `p`'s own
    /// point among them if it is one.
    pub fn for_each_near(&self, p: &Point3<f32>, mut f: impl FnMut(usize)) {
        let c = self.cell(p);
        // Per axis, the cells within one of `p`'s, inside the box.
        let [xs, ys, zs] =
            [0, 1, 2].map(|a| (c[a] - 1).max(0)..=(c[a] + 1).min(self.cells[a] as i64 - 1));
        if xs.is_empty() {
            return;
        }
        let [nx, ny, _] = self.cells;
        let (x0, x1) = (*xs.start() as usize, *xs.end() as usize);
        for z in zs {
            for y in ys.clone() {
                let row = (z as usize * ny + y as usize) * nx;
                let (from, to) = (
                    self.starts[row + x0] as usize,
                    self.starts[row + x1 + 1] as usize,
                );
                for (&j, q) in self.items[from..to].iter().zip(&self.coordinates[from..to]) {
                    let (dx, dy, dz) = (q[0] - p.x, q[1] - p.y, q[2] - p.z);
                    if dx * dx + dy * dy + dz * dz <= self.step2 {
                        f(j as usize);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Points about 1 mm apart on wavy 10 cm sheets, one at each height offset (metres),
    /// jittered: a scanned surface (and others close under it).
    pub(in crate::plan) fn wavy_sheets(seed: u64, offsets_m: &[f32]) -> Vec<Point3<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut points = Vec::new();
        for &sheet in offsets_m {
            for ix in 0..100 {
                for iy in 0..100 {
                    let (x, y) = (
                        ix as f32 * 1e-3 + rng.random_range(-3e-4..3e-4),
                        iy as f32 * 1e-3 + rng.random_range(-3e-4..3e-4),
                    );
                    points.push(Point3::new(
                        x,
                        y,
                        sheet + 0.01 * (x * 60.0).sin() * (y * 40.0).cos(),
                    ));
                }
            }
        }
        points
    }

    /// The points within `step` of `p` and within `reach` of `centre`, by brute force, in
    /// index order.
    fn brute(
        points: &[Point3<f32>],
        p: &Point3<f32>,
        step: f32,
        centre: &Point3<f32>,
        reach: f32,
    ) -> Vec<usize> {
        (0..points.len())
            .filter(|&j| {
                let q = points[j];
                let (dx, dy, dz) = (q.x - p.x, q.y - p.y, q.z - p.z);
                dx * dx + dy * dy + dz * dz <= step * step && (q - centre).norm() <= reach
            })
            .collect()
    }

    #[test]
    fn it_answers_what_brute_force_finds_within_the_ball_in_fine_and_coarse_cells() {
        let points = wavy_sheets(3, &[0.0, -0.002]);
        let index = PointIndex::build(&points);
        let centre = Point3::new(0.05, 0.05, 0.0);
        let mut checked = 0;
        // 20 mm (cells a step across), 0.3 m (coarser cells than the step: 606 mm / 64),
        // and 3 mm steps as the score's segment takes.
        for (radius, step) in [(0.02, 0.003), (0.3, 0.003), (0.02, 0.0011)] {
            let grid = StepGrid::around(&points, &index, &centre, radius, step);
            if radius > 0.1 {
                assert!(
                    grid.per_m * step < 0.7,
                    "coarse cells: {} per m",
                    grid.per_m
                );
            }
            // Points inside the ball, near its rim, outside it and far away.
            let probes = (0..points.len()).step_by(97).map(|i| points[i]).chain([
                Point3::new(0.05, 0.05, 0.5),
                Point3::new(-1.0, 0.05, 0.0),
                centre + Vector3::new(radius + 0.5 * step, 0.0, 0.0),
            ]);
            for p in probes {
                let mut got = Vec::new();
                grid.for_each_near(&p, |j| got.push(j));
                got.sort_unstable();
                let want = brute(&points, &p, step, &centre, radius);
                // The grid holds the whole ball and a step more: what it adds beyond the ball
                // lies within the step of its rim.
                let beyond: Vec<usize> =
                    got.iter().copied().filter(|j| !want.contains(j)).collect();
                assert!(
                    beyond.iter().all(|&j| (points[j] - centre).norm() > radius),
                    "{p:?}: {beyond:?} are within the ball but not within the step"
                );
                let missing: Vec<&usize> = want.iter().filter(|j| !got.contains(j)).collect();
                assert!(
                    missing.is_empty(),
                    "{p:?}, radius {radius}: missed {missing:?}"
                );
                checked += want.len();
            }
        }
        assert!(checked > 1000, "the probes found {checked} neighbours");
    }

    #[test]
    fn an_empty_cloud_gives_a_grid_that_finds_nothing() {
        let index = PointIndex::build(&[]);
        let grid = StepGrid::around(&[], &index, &Point3::origin(), 0.05, 0.003);
        let mut found = 0;
        grid.for_each_near(&Point3::origin(), |_| found += 1);
        assert_eq!(found, 0);
    }
}
