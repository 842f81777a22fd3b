//! The training set: seeded sim scenes planned by the baseline with a generous budget, every
//! ISF start recorded with its outcome and, for accepted grasps, the physics lift test.
//!
//! Half of each batch comes from the bandit and half from anchors drawn uniformly over the
//! region of interest (the shared start policy at a random jaw direction), so the labels cover
//! the whole scene rather than only where the bandit's arms pay.

use grasp_bench::planning::{request_for, scene_config};
use grasp_learned::input::input_channels;
use grasp_planner::math::{Point3, Real, Vector3};
use grasp_planner::plan::{Feedback, Outcome, Proposal, Scene, start_near};
use grasp_planner::render::HeightMap;
use grasp_planner::{Bandit, Cancel, Explorer, Grasp, Gripper, ObjectSurface, plan_with_explorer};
use grasp_sim::{LiftParams, Preset, generate_scene, lift_test};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Heights enter the network divided by this, metres.
pub const HEIGHT_SCALE_M: f32 = 0.05;
/// The height map's pixel is the stroke plus both start margins over this many pixels, so the
/// network's receptive field spans about two strokes whatever the gripper.
pub const PIXELS_PER_STROKE: f64 = 14.0;
/// Bounds of the pixel edge, metres.
pub const PIXEL_RANGE_M: (f64, f64) = (0.0015, 0.008);
/// The fraction of each batch started at uniformly drawn anchors.
pub const UNIFORM_FRACTION: f64 = 0.5;

/// The height map pixel edge for `gripper`, metres.
#[must_use]
pub fn pixel_for(gripper: &Gripper) -> f64 {
    ((gripper.d_max_m() + 2.0 * Bandit::START_MARGIN_M) / PIXELS_PER_STROKE)
        .clamp(PIXEL_RANGE_M.0, PIXEL_RANGE_M.1)
}

/// What became of one recorded start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunOutcome {
    /// No usable fit.
    FitFailed,
    /// The fit collides.
    Collision,
    /// Out of the cone, workspace or reach.
    Unreachable,
    /// A new grasp.
    Accepted,
    /// A grasp already found.
    Duplicate,
}

/// One ISF start and its outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StartRecord {
    /// The start's TCP pixel.
    pub u: u32,
    /// The start's TCP pixel row.
    pub v: u32,
    /// The outcome.
    pub outcome: RunOutcome,
    /// For an accepted or duplicate grasp: whether it lifted in physics.
    pub lifted: Option<bool>,
    /// The jaw direction in the image, radians (the grasp's when one was found, else the
    /// start's).
    pub jaw_angle_rad: f32,
    /// The jaw width over the stroke (the grasp's opening when one was found, else the
    /// start's).
    pub width_fraction: f32,
}

impl StartRecord {
    /// Whether the start is a positive example: its grasp lifted.
    #[must_use]
    pub fn positive(&self) -> bool {
        self.lifted == Some(true)
    }
}

/// One scene: the network's input and the recorded starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    /// Preset name.
    pub preset: String,
    /// Scene seed.
    pub seed: u64,
    /// Parts it was drawn from (empty = the whole library).
    pub parts: Vec<String>,
    /// Image width, pixels.
    pub width_px: u32,
    /// Image height, pixels.
    pub height_px: u32,
    /// The input channels, `[channel][row][column]`.
    pub channels: Vec<f32>,
    /// The starts.
    pub starts: Vec<StartRecord>,
}

/// A training set for one gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    /// The gripper's name.
    pub gripper: String,
    /// Pixel edge, metres.
    pub pixel_m: f64,
    /// Height scale, metres.
    pub height_scale_m: f32,
    /// The scenes.
    pub scenes: Vec<SceneRecord>,
}

impl Dataset {
    /// Whether this data is for `gripper` rendered at `pixel_m` with heights over
    /// `height_scale_m` (as a model's [`grasp_learned::ModelInfo`] says), to a part in 10⁹.
    #[must_use]
    pub fn is_for(&self, gripper: &str, pixel_m: f64, height_scale_m: f32) -> bool {
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs());
        self.gripper == gripper
            && close(self.pixel_m, pixel_m)
            && close(f64::from(self.height_scale_m), f64::from(height_scale_m))
    }

    /// Appends `other`'s scenes: both must be for the same gripper, pixel and height scale.
    pub fn merge(&mut self, other: Self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.is_for(&other.gripper, other.pixel_m, other.height_scale_m),
            "datasets differ: gripper {:?} at {} m a pixel against {:?} at {} m",
            self.gripper,
            self.pixel_m,
            other.gripper,
            other.pixel_m
        );
        self.scenes.extend(other.scenes);
        Ok(())
    }
}

/// One run seen by the survey.
struct Run {
    tcp: Point3,
    jaw: Vector3,
    width_m: Real,
    outcome: RunOutcome,
    grasp: Option<Grasp>,
}

#[derive(Default)]
struct Collected {
    map: Option<HeightMap>,
    runs: Vec<Run>,
}

/// The dataset's explorer: the bandit and uniform anchors, everything recorded.
struct Survey<'c> {
    bandit: Bandit,
    rng: ChaCha8Rng,
    seen: Vec<bool>,
    /// The gripper's jaw axis, tool frame.
    jaw_axis: Vector3,
    out: &'c mut Collected,
}

impl<'c> Survey<'c> {
    fn new(scene: &Scene<'_>, pixel_m: f64, out: &'c mut Collected) -> Self {
        out.map = grasp_learned::input::render_scene(scene, pixel_m).ok();
        Self {
            bandit: Bandit::new(scene),
            rng: ChaCha8Rng::seed_from_u64(scene.request.seed ^ 0x5EED),
            seen: Vec::new(),
            jaw_axis: scene.gripper.jaw_axis(),
            out,
        }
    }
}

impl Explorer for Survey<'_> {
    fn propose(
        &mut self,
        scene: &Scene<'_>,
        accepted: &[Grasp],
        count: usize,
        out: &mut Vec<Proposal>,
    ) {
        let uniform = (count as f64 * UNIFORM_FRACTION).round() as usize;
        let approach = scene.request.approach.direction;
        let mut tries = 0;
        let start_len = out.len();
        while out.len() - start_len < uniform && tries < 4 * count {
            tries += 1;
            let anchor = scene.region[self.rng.random_range(0..scene.region.len())];
            let angle = self.rng.random_range(0.0..std::f64::consts::PI);
            let Some(map) = &self.out.map else { break };
            let jaw = map.direction_at(angle);
            if let Some(start) = start_near(scene, anchor, approach, &mut self.seen, |_| jaw) {
                out.push(Proposal {
                    start,
                    arm: usize::MAX,
                    source: "uniform",
                });
            }
        }
        let left = count - (out.len() - start_len);
        self.bandit.propose(scene, accepted, left, out);
    }

    fn record(&mut self, proposal: &Proposal, feedback: &Feedback<'_>) {
        if proposal.arm != usize::MAX {
            self.bandit.record(proposal, feedback);
        }
        let (outcome, grasp) = match feedback.outcome {
            Outcome::FitFailed => (RunOutcome::FitFailed, None),
            Outcome::Collision { .. } => (RunOutcome::Collision, None),
            Outcome::Unreachable => (RunOutcome::Unreachable, None),
            Outcome::Accepted(g) if feedback.duplicate => {
                (RunOutcome::Duplicate, Some((**g).clone()))
            }
            Outcome::Accepted(g) => (RunOutcome::Accepted, Some((**g).clone())),
        };
        let pose = &proposal.start.scene_from_tool;
        self.out.runs.push(Run {
            tcp: Point3::from(pose.translation.vector),
            jaw: pose.rotation * self.jaw_axis,
            width_m: proposal.start.width_m,
            outcome,
            grasp,
        });
    }
}

/// Progress of dataset generation, for the caller to print.
pub struct Progress<'a> {
    /// Scenes done.
    pub done: usize,
    /// Scenes in all.
    pub total: usize,
    /// The scene just recorded.
    pub scene: &'a SceneRecord,
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct DatasetConfig {
    /// Presets to draw scenes from.
    pub presets: Vec<Preset>,
    /// Seeds, per preset.
    pub seeds: Vec<u64>,
    /// Parts the bins are filled from (empty = the whole library).
    pub parts: Vec<String>,
    /// ISF runs per scene.
    pub max_runs: usize,
}

/// Generates the dataset for `gripper`, calling `progress` after each scene.
///
/// # Panics
///
/// Never: the scene reported is the one just pushed.
pub fn generate(
    gripper: &Gripper,
    config: &DatasetConfig,
    progress: &mut dyn FnMut(Progress<'_>),
) -> anyhow::Result<Dataset> {
    let pixel_m = pixel_for(gripper);
    let total = config.presets.len() * config.seeds.len();
    let mut scenes = Vec::with_capacity(total);
    for &preset in &config.presets {
        for &seed in &config.seeds {
            let record = record_scene(gripper, preset, seed, config, pixel_m)?;
            scenes.push(record);
            progress(Progress {
                done: scenes.len(),
                total,
                scene: scenes.last().expect("just pushed"),
            });
        }
    }
    Ok(Dataset {
        gripper: gripper.name().to_owned(),
        pixel_m,
        height_scale_m: HEIGHT_SCALE_M,
        scenes,
    })
}

fn record_scene(
    gripper: &Gripper,
    preset: Preset,
    seed: u64,
    config: &DatasetConfig,
    pixel_m: f64,
) -> anyhow::Result<SceneRecord> {
    let sim = generate_scene(&scene_config(preset, seed, &config.parts))?;
    let surface = ObjectSurface::new(sim.cloud)?;
    // As many grasps as the runs find: every run's outcome is a label.
    let mut request = request_for(&sim.scene.bin, config.max_runs, seed);
    request.max_isf_runs = config.max_runs;
    let mut collected = Collected::default();
    match plan_with_explorer(
        &surface,
        gripper,
        &request,
        |scene| Survey::new(scene, pixel_m, &mut collected),
        &Cancel::new(),
        &mut |_| true,
    ) {
        Ok(_) | Err(grasp_planner::PlanError::EmptyRegion) => {}
        Err(e) => return Err(e.into()),
    }
    let name = grasp_bench::planning::preset_name(preset).to_owned();
    let Some(map) = collected.map.take() else {
        return Ok(SceneRecord {
            preset: name,
            seed,
            parts: config.parts.clone(),
            width_px: 0,
            height_px: 0,
            channels: Vec::new(),
            starts: Vec::new(),
        });
    };
    // The physics is deterministic and a duplicate is the same grasp: each distinct grasp is
    // lift-tested once, and a duplicate takes the outcome of the distinct grasp nearest it.
    let params = LiftParams::default();
    let mut distinct: Vec<(Point3, bool)> = Vec::new();
    for run in &collected.runs {
        if let (RunOutcome::Accepted, Some(g)) = (run.outcome, &run.grasp) {
            let lift = lift_test(
                &sim.scene,
                gripper,
                &g.scene_from_tool,
                g.width_m,
                &LiftParams {
                    open_width_m: Some(g.open_width_m),
                    ..params
                },
            )?;
            distinct.push((
                Point3::from(g.scene_from_tool.translation.vector),
                lift.success,
            ));
        }
    }
    let d_max = gripper.d_max_m();
    let mut starts = Vec::with_capacity(collected.runs.len());
    for run in &collected.runs {
        let Some((u, v)) = map.pixel_of(&run.tcp) else {
            continue;
        };
        let (lifted, jaw, width) = match &run.grasp {
            Some(g) => {
                let tcp = Point3::from(g.scene_from_tool.translation.vector);
                let nearest = distinct
                    .iter()
                    .min_by(|a, b| (a.0 - tcp).norm().total_cmp(&(b.0 - tcp).norm()))
                    .map(|d| d.1);
                (nearest, g.jaw_axis, g.open_width_m)
            }
            None => (None, run.jaw, run.width_m),
        };
        starts.push(StartRecord {
            u,
            v,
            outcome: run.outcome,
            lifted,
            jaw_angle_rad: map.angle_of(&jaw) as f32,
            width_fraction: (width / d_max) as f32,
        });
    }
    Ok(SceneRecord {
        preset: name,
        seed,
        parts: config.parts.clone(),
        width_px: map.width_px,
        height_px: map.height_px,
        channels: input_channels(&map, HEIGHT_SCALE_M),
        starts,
    })
}

/// Parts held out of training by default, for evaluation on parts the model never saw.
pub const DEFAULT_HOLD_OUT: &[&str] = &["tube_d20", "stepped_shaft", "block_30x20x20"];

/// [`DEFAULT_HOLD_OUT`] as owned names.
#[must_use]
pub fn default_hold_out() -> Vec<String> {
    DEFAULT_HOLD_OUT.iter().map(|s| (*s).to_owned()).collect()
}

/// The parts to draw from: `parts` (`all` = the whole library) less `hold_out`, every name
/// checked against the library.
pub fn training_parts(parts: &[String], hold_out: &[String]) -> anyhow::Result<Vec<String>> {
    let known = grasp_sim::parts::template_names();
    for name in parts.iter().filter(|p| *p != "all").chain(hold_out) {
        anyhow::ensure!(
            known.contains(&name.as_str()),
            "unknown part {name:?}; known parts: {}",
            known.join(", ")
        );
    }
    let base: Vec<String> = if parts.iter().any(|p| p == "all") {
        known.iter().map(|s| (*s).to_owned()).collect()
    } else {
        parts.to_vec()
    };
    let chosen: Vec<String> = base.into_iter().filter(|p| !hold_out.contains(p)).collect();
    anyhow::ensure!(!chosen.is_empty(), "every part is held out");
    Ok(chosen)
}
