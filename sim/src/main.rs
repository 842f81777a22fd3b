//! `grasp-sim`: generate simulated bin scenes and run physics lift tests on grasps.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use grasp_planner::Gripper;
use grasp_sim::io::{GraspFile, read_scene_dir, stderr_progress, write_scene_dir};
use grasp_sim::{LiftParams, Preset, SceneConfig, generate_scene_with_progress, lift_test, parts};

#[derive(Parser)]
#[command(
    version,
    about = "Simulated bin-picking cell: scenes, stereo clouds, depth images and lift tests"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Drop parts into the bin, settle them, scan with both cameras and write the scene.
    Scene {
        /// single, light or heavy.
        #[arg(long, default_value = "single")]
        preset: String,
        /// Seed of everything random.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Draw only these library parts (repeatable); see `grasp-sim parts`.
        #[arg(long = "part")]
        parts: Vec<String>,
        /// Also draw this OBJ/STL part (repeatable).
        #[arg(long = "import")]
        imports: Vec<PathBuf>,
        /// Scale of imported coordinates to metres (0.001 for millimetres).
        #[arg(long, default_value_t = 0.001)]
        import_scale: f32,
        /// Density of imported parts, kg/m³.
        #[arg(long, default_value_t = 7850.0)]
        import_density: f64,
    },
    /// Run the physics lift test of a grasp in a scene written by `scene`.
    Lift {
        /// Scene directory.
        #[arg(long)]
        scene: PathBuf,
        /// Grasp JSON: `{"gripper", "position_m", "rotation_xyzw", "width_m"}`.
        #[arg(long)]
        grasp: PathBuf,
        /// Closing force bound, newtons.
        #[arg(long)]
        grip_force_n: Option<f64>,
    },
    /// List the library's parts.
    Parts,
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Scene {
            preset,
            seed,
            out,
            parts: names,
            imports,
            import_scale,
            import_density,
        } => {
            let preset: Preset = preset.parse()?;
            let mut config = SceneConfig::new(preset, seed);
            if !names.is_empty() {
                let known = parts::template_names();
                if let Some(bad) = names.iter().find(|n| !known.contains(&n.as_str())) {
                    bail!("unknown part {bad:?}; known parts: {}", known.join(", "));
                }
                config.templates = names;
            }
            for path in &imports {
                config.imported.push(
                    parts::import(path, import_scale, import_density)
                        .with_context(|| format!("importing {}", path.display()))?,
                );
            }
            let start = Instant::now();
            let sim = generate_scene_with_progress(&config, &mut stderr_progress)?;
            let elapsed = start.elapsed().as_secs_f64();
            write_scene_dir(&out, &sim)?;
            stderr_progress(&format!(
                "{} parts, {} points ({} + {}) in {elapsed:.2} s; wrote {}",
                sim.scene.parts.len(),
                sim.cloud.len(),
                sim.scans.first().map_or(0, |s| s.cloud.len()),
                sim.scans.get(1).map_or(0, |s| s.cloud.len()),
                out.display()
            ));
        }
        Command::Lift {
            scene,
            grasp,
            grip_force_n,
        } => {
            let scene = read_scene_dir(&scene)?;
            let grasp = GraspFile::read(&grasp)?;
            let gripper = if let Some(g) = grasp_planner::catalogue::builtin(&grasp.gripper) {
                g
            } else {
                let text = std::fs::read_to_string(&grasp.gripper).with_context(|| {
                    format!(
                        "gripper {:?} is neither a built-in name nor a readable TOML file",
                        grasp.gripper
                    )
                })?;
                Gripper::from_toml(&text)
                    .with_context(|| format!("gripper file {}", grasp.gripper))?
            };
            let mut params = LiftParams::default();
            if let Some(f) = grip_force_n {
                params.grip_force_n = f;
            }
            stderr_progress("running the lift test");
            let outcome = lift_test(&scene, &gripper, &grasp.pose(), grasp.width_m, &params)?;
            println!("{}", serde_json::to_string_pretty(&outcome)?);
            match &outcome.failure {
                None => stderr_progress(&format!(
                    "lifted part {:?} ({})",
                    outcome.part.unwrap_or_default(),
                    outcome.part_name.as_deref().unwrap_or("?")
                )),
                Some(why) => stderr_progress(&format!("lift failed: {why}")),
            }
        }
        Command::Parts => {
            for name in parts::template_names() {
                println!("{name}");
            }
        }
    }
    Ok(())
}
