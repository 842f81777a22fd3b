//! Planning on simulated scenes: time to the first and the N-th grasp, the planner's
//! statistics, and whether the rank-1 grasp (and, for comparison, a random accepted one)
//! survives the sim's physics lift test.

use std::time::Instant;

use grasp_agent::cell::CellConfig;
use grasp_planner::{
    Gripper, ObjectSurface, PlanError, PlanRequest, PlanResult, PlanStats, PlanStop, RobotModel,
    plan,
};
use grasp_sim::{LiftParams, Preset, SceneConfig, generate_scene, lift_test};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// One planned scene.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioReport {
    /// Preset name.
    pub preset: String,
    /// Scene seed.
    pub seed: u64,
    /// Points in the merged cloud.
    pub points: usize,
    /// Generating the scene (physics settling and both scans), ms.
    pub scene_ms: f64,
    /// Building the KD-tree of the cloud, ms.
    pub index_ms: f64,
    /// Planning until the first accepted grasp, ms.
    pub time_to_first_ms: Option<f64>,
    /// Planning until N grasps, ms (absent when fewer were found).
    pub time_to_n_ms: Option<f64>,
    /// Grasps returned.
    pub grasps_found: usize,
    /// ISF runs made.
    pub isf_runs: usize,
    /// ISF iterations over all runs and pyramid levels.
    pub isf_iterations: usize,
    /// Runs whose fit failed.
    pub fit_failures: usize,
    /// Accepted fits that duplicated a grasp already found.
    pub duplicates: usize,
    /// Candidates rejected for collision.
    pub collision_rejections: usize,
    /// Of those, the ones that hit the declared bin.
    pub bin_collisions: usize,
    /// Candidates rejected as unreachable.
    pub reach_rejections: usize,
    /// ISF time summed over the runs, ms (CPU time across threads).
    pub isf_ms: f64,
    /// Check time summed over the runs, ms.
    pub checks_ms: f64,
    /// Proposing the starts (the explorer), ms.
    pub explore_ms: f64,
    /// Grasps whose start the learned explorer proposed.
    pub learned_grasps: usize,
    /// Lift test of the rank-1 grasp (absent when no grasp or lifts not run).
    pub lift_top1: Option<bool>,
    /// Why the rank-1 lift failed.
    pub lift_top1_failure: Option<String>,
    /// Lift test of a uniformly drawn returned grasp.
    pub lift_random: Option<bool>,
    /// Lift test of every returned grasp, best-ranked first (with [`Lifts::Every`] only).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub lift_by_rank: Vec<bool>,
}

/// The cell the benchmarks plan for and fill: the example simulated cell
/// (`robot-agent/examples/sim-cell.toml`), whose robot, tool and bin are the one description
/// of the cell that the agent, the benchmarks and the training data share.
///
/// # Panics
/// If the example file does not parse (a unit test holds it valid).
#[must_use]
pub fn sim_cell() -> &'static CellConfig {
    static CELL: std::sync::OnceLock<CellConfig> = std::sync::OnceLock::new();
    CELL.get_or_init(|| {
        toml::from_str(include_str!("../../robot-agent/examples/sim-cell.toml"))
            .expect("robot-agent/examples/sim-cell.toml is a valid cell description")
    })
}

/// The cell's robot ([`sim_cell`]): a FANUC LR Mate 200iD/7L whose base frame is the sim's
/// frame (the bin 0.3–0.7 m in front of it, its floor at the base's height), with the cell's
/// tool.
#[must_use]
pub fn cell_robot() -> RobotModel {
    sim_cell().robot_model()
}

/// The planning request for a sim scene: the scene's bin declared, the cell's robot must
/// reach the grasp and pre-grasp, defaults otherwise.
#[must_use]
pub fn request_for(bin: &grasp_sim::Bin, n: usize, seed: u64) -> PlanRequest {
    PlanRequest {
        max_grasps: n,
        seed,
        bin: Some(bin.spec()),
        robot: Some(cell_robot()),
        ..PlanRequest::default()
    }
}

/// The parts a bin holds in the benchmark by default: the part the default gripper's fingertips
/// are shaped for (10 mm-radius grooves, a 20 mm pin), as in a cell whose gripper is customised
/// to its part.
pub const DEFAULT_PARTS: &[&str] = &["pin_d20"];

/// [`DEFAULT_PARTS`] as the owned names [`scene_config`] takes.
#[must_use]
pub fn default_parts() -> Vec<String> {
    DEFAULT_PARTS.iter().map(|s| (*s).to_owned()).collect()
}

/// The library parts a part set names, as [`scene_config`] takes them: `all` (the whole
/// library, an empty list), `everyday` (the sim's everyday objects,
/// [`grasp_sim::parts::EVERYDAY_OBJECTS`]), or library part names joined by `+`.
pub fn part_set(set: &str) -> anyhow::Result<Vec<String>> {
    match set {
        "all" => Ok(Vec::new()),
        "everyday" => Ok(grasp_sim::parts::EVERYDAY_OBJECTS
            .iter()
            .map(|s| (*s).to_owned())
            .collect()),
        _ => {
            let known = grasp_sim::parts::template_names();
            set.split('+')
                .map(|name| {
                    anyhow::ensure!(
                        known.contains(&name),
                        "unknown part {name:?} in part set {set:?}: `all`, `everyday`, or parts \
                         joined by `+` from {}",
                        known.join(", ")
                    );
                    Ok(name.to_owned())
                })
                .collect()
        }
    }
}

/// The scene configuration for `preset`/`seed` with parts drawn from `parts` (library template
/// names; empty = the whole library).
#[must_use]
pub fn scene_config(preset: Preset, seed: u64, parts: &[String]) -> SceneConfig {
    let mut config = SceneConfig::new(preset, seed);
    config.bin = sim_cell().bin;
    if !parts.is_empty() {
        config.templates = parts.to_vec();
    }
    config
}

/// Which returned grasps a scenario lift-tests in the sim's physics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lifts {
    /// None.
    None,
    /// The rank-1 grasp and one drawn at random.
    TopAndRandom,
    /// Every returned grasp (the random one is then drawn among them).
    Every,
}

/// Generates the scene `preset`/`seed` from `parts` (see [`scene_config`]), plans `n` grasps
/// (with the learned explorer on `model` when one is given, else the baseline), and
/// lift-tests the grasps `lifts` names.
#[allow(clippy::too_many_arguments)]
pub fn run_scenario(
    preset: Preset,
    seed: u64,
    parts: &[String],
    gripper: &Gripper,
    n: usize,
    lifts: Lifts,
    model: Option<&grasp_learned::Model>,
) -> anyhow::Result<ScenarioReport> {
    let t = Instant::now();
    let sim = generate_scene(&scene_config(preset, seed, parts))?;
    let scene_ms = ms(t);
    let points = sim.cloud.len();
    let t = Instant::now();
    let surface = ObjectSurface::new(sim.cloud)?;
    let index_ms = ms(t);
    let request = request_for(&sim.scene.bin, n, seed);
    // A scene whose parts all bounced out of the bin leaves nothing to plan on.
    let planned = match model {
        Some(model) => grasp_learned::plan_learned(
            &surface,
            gripper,
            &request,
            model,
            &grasp_planner::Cancel::new(),
            &mut |_| true,
        )
        .map(|p| {
            if let Some(e) = p.model_error {
                eprintln!("seed {seed}: the model gave no starts ({e}); the bandit planned alone");
            }
            p.result
        }),
        None => plan(&surface, gripper, &request),
    };
    let result = match planned {
        Err(PlanError::EmptyRegion) => PlanResult {
            grasps: Vec::new(),
            stats: PlanStats::default(),
        },
        other => other?,
    };
    let s = &result.stats;
    let (mut lift_top1, mut lift_top1_failure, mut lift_random) = (None, None, None);
    let mut lift_by_rank = Vec::new();
    if lifts != Lifts::None && !result.grasps.is_empty() {
        let params = LiftParams::default();
        // The jaw opens as the plan says, as a cell executing it would.
        let test = |g: &grasp_planner::Grasp| {
            let params = LiftParams {
                open_width_m: Some(g.open_width_m),
                ..params
            };
            lift_test(&sim.scene, gripper, &g.scene_from_tool, g.width_m, &params)
        };
        let outcome = test(&result.grasps[0])?;
        lift_top1 = Some(outcome.success);
        lift_top1_failure = outcome.failure.map(|f| f.to_string());
        if lifts == Lifts::Every {
            lift_by_rank.push(outcome.success);
            for g in &result.grasps[1..] {
                lift_by_rank.push(test(g)?.success);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA11CE);
        let k = rng.random_range(0..result.grasps.len());
        // The physics is deterministic: a grasp already tested needs no second run.
        lift_random = Some(match lift_by_rank.get(k) {
            Some(&ok) => ok,
            None => test(&result.grasps[k])?.success,
        });
    }
    Ok(ScenarioReport {
        preset: preset_name(preset).to_owned(),
        seed,
        points,
        scene_ms,
        index_ms,
        time_to_first_ms: s.time_to_first_s.map(|v| v * 1e3),
        time_to_n_ms: (s.stop == PlanStop::GraspsFound).then_some(s.elapsed_s * 1e3),
        grasps_found: result.grasps.len(),
        isf_runs: s.isf_runs,
        isf_iterations: s.isf_iterations,
        fit_failures: s.fit_failures,
        duplicates: s.duplicates,
        collision_rejections: s.collision_rejections,
        bin_collisions: s.bin_collisions,
        reach_rejections: s.reach_rejections,
        isf_ms: s.isf_s * 1e3,
        checks_ms: s.checks_s * 1e3,
        explore_ms: s.explore_s * 1e3,
        learned_grasps: result
            .grasps
            .iter()
            .filter(|g| g.explorer == grasp_planner::plan::LEARNED_EXPLORER)
            .count(),
        lift_top1,
        lift_top1_failure,
        lift_random,
        lift_by_rank,
    })
}

/// A built-in gripper by name, or a gripper TOML file.
pub fn load_gripper(name_or_path: &str) -> anyhow::Result<Gripper> {
    if let Some(g) = grasp_planner::catalogue::builtin(name_or_path) {
        return Ok(g);
    }
    let path = std::path::Path::new(name_or_path);
    anyhow::ensure!(
        path.extension().is_some_and(|e| e == "toml"),
        "--gripper {name_or_path:?} is neither a built-in ({}) nor a .toml file",
        grasp_planner::catalogue::BUILTIN_NAMES.join(", ")
    );
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("reading --gripper {}: {e}", path.display()))?;
    Gripper::from_toml(&text).map_err(|e| anyhow::anyhow!("--gripper {}: {e}", path.display()))
}

/// The preset a CLI name names.
pub fn preset_from_name(name: &str) -> anyhow::Result<Preset> {
    [Preset::Single, Preset::Light, Preset::Heavy]
        .into_iter()
        .find(|p| preset_name(*p) == name)
        .ok_or_else(|| anyhow::anyhow!("unknown preset {name:?}: single, light or heavy"))
}

/// The CLI name of a preset.
#[must_use]
pub fn preset_name(p: Preset) -> &'static str {
    match p {
        Preset::Single => "single",
        Preset::Light => "light",
        Preset::Heavy => "heavy",
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_part_set_is_all_everyday_or_parts_joined_by_plus() {
        assert!(part_set("all").unwrap().is_empty());
        assert_eq!(
            part_set("everyday").unwrap(),
            grasp_sim::parts::EVERYDAY_OBJECTS.map(String::from)
        );
        assert_eq!(
            part_set("pin_d20+tube_d20").unwrap(),
            ["pin_d20", "tube_d20"].map(String::from)
        );
        let err = part_set("pin_d20+sprocket").unwrap_err().to_string();
        assert!(
            err.contains("\"sprocket\"") && err.contains("everyday"),
            "{err}"
        );
    }

    #[test]
    fn the_benchmarks_cell_is_the_valid_example_cell() {
        let cell = sim_cell();
        cell.validate().unwrap();
        // The bin the scenes are filled in and declared to the planner is the cell's.
        let config = scene_config(Preset::Heavy, 1, &[]);
        assert_eq!(config.bin, cell.bin);
        let robot = cell_robot();
        let tool = robot.flange_from_tool.translation.vector;
        assert!((tool - nalgebra::Vector3::new(0.0, 0.0, 0.16)).norm() < 1e-12);
    }
}
