//! `grasp-train`: make a dataset for a gripper from the sim, train the learned explorer's
//! network on it, and write the ONNX model the server loads from `--models-dir`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use grasp_bench::planning::load_gripper;
use grasp_learned::ModelInfo;
use grasp_train::dataset::{self, Dataset, DatasetConfig};
use grasp_train::train::{TrainConfig, train};

#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Plan seeded sim scenes with the baseline and record every ISF start's outcome.
    Dataset {
        /// The gripper: a built-in name or a gripper TOML file.
        #[arg(long, default_value = "default")]
        gripper: String,
        /// Scenes per preset; seeds `--first-seed` onward (the benchmarks use seeds from 1,
        /// so the default first seed keeps them held out).
        #[arg(long, default_value_t = 24)]
        scenes: u64,
        /// The first scene seed.
        #[arg(long, default_value_t = 1000)]
        first_seed: u64,
        /// Presets, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = ["light".to_owned(), "heavy".to_owned()])]
        presets: Vec<String>,
        /// Library parts the bins are filled from, comma-separated, or `all`.
        #[arg(long, value_delimiter = ',', default_values_t = ["all".to_owned()])]
        parts: Vec<String>,
        /// Parts never drawn (held out for evaluation), comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = dataset::default_hold_out())]
        hold_out: Vec<String>,
        /// ISF runs per scene.
        #[arg(long, default_value_t = 160)]
        max_runs: usize,
        /// Where to write the dataset (JSON).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the network on a dataset and write the model.
    Train {
        /// The dataset (from `grasp-train dataset`).
        #[arg(long)]
        data: PathBuf,
        /// Where to write the model; name it `GRIPPER.onnx` for `--models-dir`.
        #[arg(long)]
        out: PathBuf,
        /// Passes over the data.
        #[arg(long, default_value_t = TrainConfig::default().epochs)]
        epochs: usize,
        /// Samples per step.
        #[arg(long, default_value_t = TrainConfig::default().batch)]
        batch: usize,
        /// Adam's step size.
        #[arg(long, default_value_t = TrainConfig::default().learning_rate)]
        learning_rate: f32,
        /// Seed of initialisation, shuffling and augmentation.
        #[arg(long, default_value_t = TrainConfig::default().seed)]
        seed: u64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Dataset {
            gripper,
            scenes,
            first_seed,
            presets,
            parts,
            hold_out,
            max_runs,
            out,
        } => {
            let config = DatasetConfig {
                presets: presets
                    .iter()
                    .map(|p| grasp_bench::planning::preset_from_name(p))
                    .collect::<anyhow::Result<_>>()?,
                seeds: (first_seed..first_seed + scenes).collect(),
                parts: dataset::training_parts(&parts, &hold_out)?,
                max_runs,
            };
            anyhow::ensure!(scenes > 0, "--scenes must be at least 1");
            anyhow::ensure!(max_runs > 0, "--max-runs must be at least 1");
            make_dataset(&gripper, &config, &out)
        }
        Command::Train {
            data,
            out,
            epochs,
            batch,
            learning_rate,
            seed,
        } => {
            let config = TrainConfig {
                epochs,
                batch,
                learning_rate,
                seed,
                ..TrainConfig::default()
            };
            train_model(&data, &config, &out)
        }
    }
}

/// `grasp-train dataset`.
fn make_dataset(gripper: &str, config: &DatasetConfig, out: &Path) -> anyhow::Result<()> {
    let gripper = load_gripper(gripper)?;
    let t = std::time::Instant::now();
    let data = dataset::generate(&gripper, config, &mut |p| {
        let positives = p.scene.starts.iter().filter(|s| s.positive()).count();
        eprintln!(
            "dataset: scene {}/{} ({} seed {}): {} starts, {} lifted, {:.0} s",
            p.done,
            p.total,
            p.scene.preset,
            p.scene.seed,
            p.scene.starts.len(),
            positives,
            t.elapsed().as_secs_f64()
        );
    })?;
    let text = serde_json::to_string(&data)?;
    std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
    let starts: usize = data.scenes.iter().map(|s| s.starts.len()).sum();
    eprintln!(
        "dataset: {} scenes, {starts} starts, written to {}",
        data.scenes.len(),
        out.display()
    );
    Ok(())
}

/// `grasp-train train`.
fn train_model(data: &Path, config: &TrainConfig, out: &Path) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(data).with_context(|| format!("reading {}", data.display()))?;
    let dataset: Dataset = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a grasp-train dataset", data.display()))?;
    let epochs = config.epochs;
    let t = std::time::Instant::now();
    let (net, reports) = train(&dataset, None, config, &mut |r| {
        eprintln!(
            "train: epoch {}/{epochs}: loss {:.4}, validation loss {:.4}, AUC {:.3}, {:.0} s",
            r.epoch,
            r.train_loss,
            r.validation_loss,
            r.validation_auc,
            t.elapsed().as_secs_f64()
        );
    })?;
    let starts: usize = dataset.scenes.iter().map(|s| s.starts.len()).sum();
    // The epoch `train` kept: the first with the best validation AUC.
    let kept = reports.iter().filter(|r| !r.validation_auc.is_nan()).fold(
        None,
        |best: Option<&grasp_train::train::EpochReport>, r| {
            if best.is_none_or(|b| r.validation_auc > b.validation_auc) {
                Some(r)
            } else {
                best
            }
        },
    );
    if let Some(r) = kept {
        eprintln!(
            "train: keeping epoch {} (validation AUC {:.3})",
            r.epoch, r.validation_auc
        );
    }
    let info = ModelInfo {
        gripper: dataset.gripper.clone(),
        pixel_m: dataset.pixel_m,
        height_scale_m: dataset.height_scale_m,
        trained_on: format!(
            "{} sim scenes, {starts} ISF starts, {epochs} epochs, seed {}",
            dataset.scenes.len(),
            config.seed
        ),
    };
    let bytes = net.to_onnx(&info);
    // Written beside the target and renamed over it: a server watching the directory never
    // reads half a file.
    let tmp = out.with_extension("onnx.tmp");
    std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out).with_context(|| format!("renaming onto {}", out.display()))?;
    eprintln!(
        "train: {} parameters, {} bytes, written to {}",
        net.parameters(),
        bytes.len(),
        out.display()
    );
    Ok(())
}
