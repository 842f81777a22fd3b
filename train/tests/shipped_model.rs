//! The shipped model of the default gripper, on scenes it was not trained on (seeds below the
//! dataset's, the benchmark's pins): its top proposals become new grasps that lift in physics
//! far more often than starts at random anchors (measured: 39 of 48 against 21 of 48), which
//! a random or constant model would not do (a constant model's peaks are a raster of the
//! image, random anchors in effect).

use grasp_bench::planning::{request_for, scene_config};
use grasp_learned::{LearnedExplorer, Model};
use grasp_planner::plan::{Feedback, Outcome, Proposal, Scene, start_near};
use grasp_planner::{Cancel, Explorer, Grasp, ObjectSurface, catalogue, plan_with_explorer};
use grasp_sim::{LiftParams, Preset, generate_scene, lift_test};
use rand::{Rng, SeedableRng};

/// Starts proposed, per scene and explorer.
const STARTS: usize = 16;
/// Held-out heavy scenes (the dataset's seeds start at 1000).
const SEEDS: [u64; 3] = [3, 5, 7];
/// The least fraction of the model's starts that must give a new grasp that lifts.
const MIN_LEARNED_RATE: f64 = 0.6;
/// How much more often than random starts.
const MIN_MARGIN: f64 = 0.2;

/// Runs and new grasps of an explorer's own starts.
#[derive(Debug, Default, Clone)]
struct Tally {
    runs: usize,
    new_grasps: Vec<Grasp>,
    /// Of the new grasps, those that lifted in physics.
    lifted: usize,
}

/// Passes on only the starts an explorer proposes itself (not its fallback's) and counts what
/// became of them.
struct Counting<'t, E> {
    inner: E,
    source: &'static str,
    tally: &'t mut Tally,
}

impl<E: Explorer> Explorer for Counting<'_, E> {
    fn propose(
        &mut self,
        scene: &Scene<'_>,
        accepted: &[Grasp],
        count: usize,
        out: &mut Vec<Proposal>,
    ) {
        let before = out.len();
        self.inner.propose(scene, accepted, count, out);
        let source = self.source;
        let mut k = before;
        while k < out.len() {
            if out[k].source == source {
                k += 1;
            } else {
                out.remove(k);
            }
        }
    }

    fn record(&mut self, proposal: &Proposal, feedback: &Feedback<'_>) {
        self.tally.runs += 1;
        if let (Outcome::Accepted(g), false) = (feedback.outcome, feedback.duplicate) {
            self.tally.new_grasps.push((**g).clone());
        }
        self.inner.record(proposal, feedback);
    }
}

/// Starts at uniformly drawn anchors of the region, at a random jaw direction.
struct Random {
    rng: rand_chacha::ChaCha8Rng,
    seen: Vec<bool>,
}

impl Explorer for Random {
    fn propose(&mut self, scene: &Scene<'_>, _: &[Grasp], count: usize, out: &mut Vec<Proposal>) {
        let approach = scene.request.approach.direction;
        for _ in 0..count * 4 {
            if out.len() >= count {
                break;
            }
            let anchor = scene.region[self.rng.random_range(0..scene.region.len())];
            let angle: f64 = self.rng.random_range(0.0..std::f64::consts::PI);
            // A direction across the approach, whatever the approach.
            let u = approach.cross(&grasp_planner::math::Vector3::x());
            let u = if u.norm() > 1e-6 {
                u.normalize()
            } else {
                approach
                    .cross(&grasp_planner::math::Vector3::y())
                    .normalize()
            };
            let jaw = u * angle.cos() + approach.cross(&u) * angle.sin();
            if let Some(start) = start_near(scene, anchor, approach, &mut self.seen, |_| jaw) {
                out.push(Proposal {
                    start,
                    arm: 0,
                    source: "random",
                });
            }
        }
    }

    fn record(&mut self, _: &Proposal, _: &Feedback<'_>) {}
}

#[test]
fn the_shipped_model_proposes_far_better_starts_than_random() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
    let model = Model::load(&path).expect("the shipped model loads through ort");
    assert_eq!(model.info().gripper, "default");
    let gripper = catalogue::builtin("default").expect("built-in");
    let (mut learned, mut random) = (Tally::default(), Tally::default());
    for seed in SEEDS {
        let sim = generate_scene(&scene_config(Preset::Heavy, seed, &["pin_d20".to_owned()]))
            .expect("scene");
        let surface = ObjectSurface::new(sim.cloud).expect("surface");
        let mut request = request_for(&sim.scene.bin, 100, seed);
        request.max_isf_runs = STARTS;
        plan_with_explorer(
            &surface,
            &gripper,
            &request,
            |scene| {
                let e = LearnedExplorer::new(scene, &model);
                assert!(e.model_error().is_none(), "{:?}", e.model_error());
                assert!(e.peaks().len() >= STARTS, "{} peaks", e.peaks().len());
                Counting {
                    inner: e,
                    source: grasp_learned::explorer::SOURCE,
                    tally: &mut learned,
                }
            },
            &Cancel::new(),
            &mut |_| true,
        )
        .expect("plans");
        plan_with_explorer(
            &surface,
            &gripper,
            &request,
            |_| Counting {
                inner: Random {
                    rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
                    seen: Vec::new(),
                },
                source: "random",
                tally: &mut random,
            },
            &Cancel::new(),
            &mut |_| true,
        )
        .expect("plans");
        // What the model was trained to predict: a start that gives a new grasp that lifts.
        for tally in [&mut learned, &mut random] {
            for g in tally.new_grasps.drain(..) {
                let params = LiftParams {
                    open_width_m: Some(g.open_width_m),
                    ..LiftParams::default()
                };
                let lift = lift_test(&sim.scene, &gripper, &g.scene_from_tool, g.width_m, &params)
                    .expect("lift test");
                tally.lifted += usize::from(lift.success);
            }
        }
    }
    let rate = |t: &Tally| t.lifted as f64 / t.runs.max(1) as f64;
    let (l, r) = (rate(&learned), rate(&random));
    eprintln!(
        "learned: {} of {} starts lifted ({l:.2}); random: {} of {} ({r:.2})",
        learned.lifted, learned.runs, random.lifted, random.runs
    );
    assert!(learned.runs >= STARTS && random.runs >= STARTS);
    assert!(
        l >= MIN_LEARNED_RATE && l >= r + MIN_MARGIN,
        "learned starts give a grasp that lifts {l:.2} of the time, random ones {r:.2}"
    );
}
