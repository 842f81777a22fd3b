//! The learned explorer: starts at the peaks of the model's quality map, then the bandit.

use grasp_planner::cancel::Cancel;
use grasp_planner::math::Real;
use grasp_planner::plan::{
    Feedback, Outcome, Proposal, SameGrasp, Scene, over_known_grasp, start_below, start_near,
};
use grasp_planner::{
    Bandit, Explorer, Grasp, Gripper, ObjectSurface, PlanError, PlanRequest, PlanResult,
    plan_with_explorer,
};

use crate::model::{Maps, Model, ModelError};
use rayon::prelude::*;

/// The [`Proposal::source`] of the learned explorer's starts.
pub const SOURCE: &str = grasp_planner::plan::LEARNED_EXPLORER;

/// Proposes ISF starts at the model's best pixels, in order of predicted quality. At a peak of
/// at least [`LearnedExplorer::TRUSTED_QUALITY`] the start is the model's: the jaw direction
/// and opening it predicts there, the TCP below the pixel's highest point ([`start_below`]:
/// the model was trained on the starts' TCP pixels, so the part is not read again). At a
/// weaker peak the start reads the part around the pixel's highest point ([`start_near`],
/// the bandit's policy) with the predicted jaw direction, so that a model unsure of the place
/// is not trusted with the TCP's position and the opening either. It falls back to the
/// [`Bandit`] when the peaks run out, fall below [`LearnedExplorer::MIN_QUALITY`], or
/// [`LearnedExplorer::MISSES_BEFORE_FALLBACK`] learned starts in a row bring no new grasp. A
/// scene the model cannot read (too large an image, a runtime error) is planned by the bandit
/// alone; [`LearnedExplorer::model_error`] says why.
pub struct LearnedExplorer {
    peaks: Vec<Peak>,
    next: usize,
    misses_in_row: usize,
    fallback: Option<Bandit>,
    /// Scratch space of [`start_near`], one per start read at once.
    seen: Vec<Vec<bool>>,
    error: Option<ModelError>,
    inference_s: f64,
}

/// One peak of the quality map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    /// The cloud point at the peak pixel (its highest).
    pub point: usize,
    /// The jaw direction, scene frame.
    pub jaw: grasp_planner::math::Vector3,
    /// The jaw opening the model predicts, metres (from zero to the widest the stroke opens;
    /// [`start_below`] clamps it to the stroke).
    pub width_m: Real,
    /// The predicted quality.
    pub quality: f32,
}

impl LearnedExplorer {
    /// Peaks below this predicted quality are not proposed.
    pub const MIN_QUALITY: f32 = 0.05;
    /// From this predicted quality up, a peak's start is the model's own jaw and TCP
    /// ([`start_below`]); below it the part is read from the cloud ([`start_near`]). Seven in
    /// ten starts at such a pixel gave a grasp that lifted, as far as the model knows. The
    /// default gripper's shipped model puts its top peaks on heavy pin bins at 0.83–0.99; a
    /// model of the `flat` jaw trained on the default dataset, at 0.22–0.54.
    pub const TRUSTED_QUALITY: f32 = 0.7;
    /// At most this many peaks are proposed.
    pub const MAX_PEAKS: usize = 64;
    /// Learned starts in a row without a new grasp before the bandit takes over.
    pub const MISSES_BEFORE_FALLBACK: usize = 6;
    /// Peaks are at least this far apart (non-maximum suppression), metres: the distance two
    /// grasps count as the same.
    pub const PEAK_SPACING_M: Real = SameGrasp::DISTANCE_M * 2.0;

    /// Renders the scene's region of interest along the request's approach, runs the model
    /// and keeps the non-maximum-suppressed peaks.
    #[must_use]
    pub fn new(scene: &Scene<'_>, model: &Model) -> Self {
        let t = std::time::Instant::now();
        let (peaks, error) = match peaks(scene, model) {
            Ok(p) => (p, None),
            Err(e) => (Vec::new(), Some(e)),
        };
        Self {
            peaks,
            next: 0,
            misses_in_row: 0,
            fallback: None,
            seen: Vec::new(),
            error,
            inference_s: t.elapsed().as_secs_f64(),
        }
    }

    /// The peaks, best first.
    #[must_use]
    pub fn peaks(&self) -> &[Peak] {
        &self.peaks
    }

    /// Why the model gave no peaks, if it failed.
    #[must_use]
    pub fn model_error(&self) -> Option<&ModelError> {
        self.error.as_ref()
    }

    /// Rendering and inference time, seconds.
    #[must_use]
    pub fn inference_s(&self) -> f64 {
        self.inference_s
    }

    fn learned_done(&self) -> bool {
        self.next >= self.peaks.len() || self.misses_in_row >= Self::MISSES_BEFORE_FALLBACK
    }
}

impl Explorer for LearnedExplorer {
    fn propose(
        &mut self,
        scene: &Scene<'_>,
        accepted: &[Grasp],
        count: usize,
        out: &mut Vec<Proposal>,
    ) {
        let start_len = out.len();
        let approach = scene.request.approach.direction;
        let points = scene.surface.cloud().points();
        while out.len() - start_len < count && !self.learned_done() && !scene.out_of_time() {
            // The next peaks not over a known grasp, as many as starts are still wanted: the
            // starts that read the part are read in parallel, then all are taken in peak
            // order, which proposes exactly what making them one by one would.
            let want = count - (out.len() - start_len);
            let mut candidates = Vec::with_capacity(want);
            while candidates.len() < want && self.next < self.peaks.len() {
                let k = self.next;
                self.next += 1;
                if !over_known_grasp(&points[self.peaks[k].point].cast::<Real>(), accepted) {
                    candidates.push(k);
                }
            }
            if self.seen.len() < candidates.len() {
                self.seen.resize_with(candidates.len(), Vec::new);
            }
            let peaks = &self.peaks;
            let starts: Vec<_> = candidates
                .par_iter()
                .zip(self.seen.par_iter_mut())
                .map(|(&k, seen)| {
                    let peak = peaks[k];
                    if peak.quality >= Self::TRUSTED_QUALITY {
                        let top = points[peak.point].cast::<Real>();
                        let g = scene.gripper;
                        Some(start_below(g, top, approach, peak.jaw, peak.width_m))
                    } else {
                        start_near(scene, peak.point, approach, seen, |_| peak.jaw)
                    }
                    .map(|start| (k, start))
                })
                .collect();
            out.extend(starts.into_iter().flatten().map(|(k, start)| Proposal {
                start,
                arm: k,
                source: SOURCE,
            }));
        }
        let left = count - (out.len() - start_len);
        if left > 0 && self.learned_done() {
            self.fallback
                .get_or_insert_with(|| Bandit::new(scene))
                .propose(scene, accepted, left, out);
        }
    }

    fn record(&mut self, proposal: &Proposal, feedback: &Feedback<'_>) {
        if proposal.source == SOURCE {
            let new_grasp = matches!(feedback.outcome, Outcome::Accepted(_)) && !feedback.duplicate;
            self.misses_in_row = if new_grasp { 0 } else { self.misses_in_row + 1 };
        } else if let Some(bandit) = &mut self.fallback {
            bandit.record(proposal, feedback);
        }
    }
}

/// The model's peaks over the scene's region of interest, best first; none when the time is
/// up before rendering or before inference.
fn peaks(scene: &Scene<'_>, model: &Model) -> Result<Vec<Peak>, ModelError> {
    let info = model.info();
    if scene.out_of_time() {
        return Ok(Vec::new());
    }
    let map = crate::input::render_scene(scene, info.pixel_m)
        .map_err(|e| ModelError::Scene(e.to_string()))?;
    if scene.out_of_time() {
        return Ok(Vec::new());
    }
    let maps = model.predict(&map)?;
    let d_max = scene.gripper.d_max_m();
    let radius = (LearnedExplorer::PEAK_SPACING_M / info.pixel_m)
        .ceil()
        .max(1.0) as i64;
    Ok(suppress(&maps, radius)
        .into_iter()
        .filter(|&cell| map.point[cell] != u32::MAX)
        .take(LearnedExplorer::MAX_PEAKS)
        .map(|cell| Peak {
            point: map.point[cell] as usize,
            jaw: map.direction_at(f64::from(maps.angle_rad(cell))),
            width_m: f64::from(maps.width_fraction(cell)) * d_max,
            quality: maps.quality[cell],
        })
        .collect())
}

// `suppress` orders pixels by the bits of positive qualities, their index in the low 32 bits.
const _: () = assert!(LearnedExplorer::MIN_QUALITY > 0.0);
const _: () = assert!(grasp_planner::render::HeightMap::MAX_PIXELS <= 1 << 32);

/// Greedy non-maximum suppression: pixels at least [`LearnedExplorer::MIN_QUALITY`], best
/// first, each suppressing the square of `radius` pixels around it.
fn suppress(maps: &Maps, radius: i64) -> Vec<usize> {
    let (w, h) = (i64::from(maps.width_px), i64::from(maps.height_px));
    // Best first, ties broken by pixel index (one input, one order), as one integer key: a
    // positive quality's bits order as the quality does, so their complement orders best
    // first, and the index below them makes every key distinct.
    let mut order: Vec<u64> = (0..maps.quality.len())
        .filter(|&i| maps.quality[i] >= LearnedExplorer::MIN_QUALITY)
        .map(|i| (u64::from(!maps.quality[i].to_bits()) << 32) | i as u64)
        .collect();
    order.sort_unstable();
    let mut taken = vec![false; maps.quality.len()];
    let mut out = Vec::new();
    for i in order
        .into_iter()
        .map(|key| (key & u64::from(u32::MAX)) as usize)
    {
        if taken[i] {
            continue;
        }
        out.push(i);
        let (u, v) = (i as i64 % w, i as i64 / w);
        for y in (v - radius).max(0)..=(v + radius).min(h - 1) {
            for x in (u - radius).max(0)..=(u + radius).min(w - 1) {
                taken[(y * w + x) as usize] = true;
            }
        }
    }
    out
}

/// A plan by the learned explorer, and why the model gave no starts when it failed (the plan
/// was then the bandit's alone).
#[derive(Debug, Clone, PartialEq)]
pub struct LearnedPlan {
    /// The plan.
    pub result: PlanResult,
    /// The model's failure on this scene (a region too large for it, an inference error).
    pub model_error: Option<ModelError>,
}

/// Plans with the learned explorer on `model` (see [`grasp_planner::plan_streaming`] for the
/// rest of the contract).
pub fn plan_learned(
    surface: &ObjectSurface,
    gripper: &Gripper,
    request: &PlanRequest,
    model: &Model,
    cancel: &Cancel,
    on_grasp: &mut dyn FnMut(&Grasp) -> bool,
) -> Result<LearnedPlan, PlanError> {
    let mut model_error = None;
    let result = plan_with_explorer(
        surface,
        gripper,
        request,
        |scene| {
            let explorer = LearnedExplorer::new(scene, model);
            model_error = explorer.model_error().cloned();
            explorer
        },
        cancel,
        on_grasp,
    )?;
    Ok(LearnedPlan {
        result,
        model_error,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suppression_keeps_the_best_pixel_of_each_neighbourhood() {
        let mut quality = vec![0.0f32; 10 * 10];
        quality[2 * 10 + 2] = 0.9;
        quality[2 * 10 + 3] = 0.8; // next to the best: suppressed
        quality[7 * 10 + 7] = 0.5;
        quality[9 * 10] = 0.01; // below the floor
        let maps = Maps {
            width_px: 10,
            height_px: 10,
            jaw: vec![[0.0; 3]; 100],
            quality,
        };
        assert_eq!(suppress(&maps, 2), vec![22, 77]);
    }
}
