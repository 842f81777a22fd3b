//! `grasp-train`: make a dataset for a gripper from the sim, train the learned explorer's
//! network on it, and write the ONNX model the server loads from `--models-dir`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand};
use grasp_bench::planning::load_gripper;
use grasp_learned::ModelInfo;
use grasp_learned::net::Fcn;
use grasp_train::dataset::{self, Dataset, DatasetConfig};
use grasp_train::experience;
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
    /// Make a dataset of the robot agent's attempts: each executed grasp on a kept cloud,
    /// labelled by whether the part was delivered.
    Experience {
        /// The agent's experience store (its `[store] path`).
        #[arg(long)]
        store: PathBuf,
        /// The folder the agent kept its clouds in (its `[store] clouds_dir`).
        #[arg(long)]
        clouds: PathBuf,
        /// The gripper: a built-in name or a gripper TOML file; only attempts made with it
        /// (by its catalogue name) are read.
        #[arg(long, default_value = "default")]
        gripper: String,
        /// Where to write the dataset (JSON).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the network on datasets and write the model.
    Train {
        /// Datasets (from `grasp-train dataset` or `experience`), comma-separated; they must
        /// be for the same gripper.
        #[arg(long, value_delimiter = ',', required = true)]
        data: Vec<PathBuf>,
        /// Fine-tune this model (`GRIPPER.onnx`) instead of training from scratch; a lower
        /// `--learning-rate` (such as 5e-4) keeps what it learned.
        #[arg(long)]
        init: Option<PathBuf>,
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
        /// Channels of the network's hidden layers, when training from scratch.
        #[arg(long, default_value_t = TrainConfig::default().hidden)]
        hidden: usize,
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
        Command::Experience {
            store,
            clouds,
            gripper,
            out,
        } => make_experience(&store, &clouds, &gripper, &out),
        Command::Train {
            data,
            init,
            out,
            epochs,
            batch,
            learning_rate,
            seed,
            hidden,
        } => {
            anyhow::ensure!(
                (1..=256).contains(&hidden),
                "--hidden must be 1 to 256 channels"
            );
            let config = TrainConfig {
                epochs,
                batch,
                learning_rate,
                seed,
                hidden,
                ..TrainConfig::default()
            };
            train_model(&data, init.as_deref(), &config, &out)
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

/// `grasp-train experience`.
fn make_experience(store: &Path, clouds: &Path, gripper: &str, out: &Path) -> anyhow::Result<()> {
    let loaded = load_gripper(gripper)?;
    // A gripper file stands for the catalogue entry of its name.
    let path = Path::new(gripper);
    let name = path
        .file_stem()
        .filter(|_| {
            path.extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("toml"))
        })
        .map_or(gripper.to_owned(), |s| s.to_string_lossy().into_owned());
    let (data, report) = experience::from_store(store, clouds, &loaded, &name)?;
    eprintln!(
        "experience: {} attempts: {} used ({} delivered) in {} scenes; left out: {} faults, {} unfinished, {} without a grasp, {} other gripper, {} without a usable kept cloud, {} outside the region",
        report.attempts,
        report.used,
        report.delivered,
        report.scenes,
        report.faults,
        report.unfinished,
        report.no_grasp,
        report.other_gripper,
        report.no_cloud,
        report.outside_map
    );
    for why in &report.unusable_clouds {
        eprintln!("experience: cloud left out: {why}");
    }
    anyhow::ensure!(
        report.used > 0,
        "no attempt of {} could be used",
        store.display()
    );
    std::fs::write(out, serde_json::to_string(&data)?)
        .with_context(|| format!("writing {}", out.display()))?;
    eprintln!("experience: written to {}", out.display());
    Ok(())
}

/// Reads and merges the datasets.
fn read_datasets(paths: &[PathBuf]) -> anyhow::Result<Dataset> {
    let mut merged: Option<Dataset> = None;
    for path in paths {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let data: Dataset = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a grasp-train dataset", path.display()))?;
        match &mut merged {
            None => merged = Some(data),
            Some(m) => m.merge(data).with_context(|| path.display().to_string())?,
        }
    }
    merged.context("no dataset given")
}

/// The network and metadata of the model to fine-tune, checked against the dataset.
fn read_init(path: &Path, dataset: &Dataset) -> anyhow::Result<(Fcn, ModelInfo)> {
    let bytes = grasp_learned::model::read_model_file(path)?;
    let info = ModelInfo::from_onnx(&bytes).with_context(|| path.display().to_string())?;
    let net = Fcn::from_onnx(&bytes).with_context(|| path.display().to_string())?;
    anyhow::ensure!(
        dataset.is_for(&info.gripper, info.pixel_m, info.height_scale_m),
        "{} is a model for gripper {:?} at {} m a pixel; the data is for {:?} at {} m",
        path.display(),
        info.gripper,
        info.pixel_m,
        dataset.gripper,
        dataset.pixel_m
    );
    Ok((net, info))
}

/// `grasp-train train`.
fn train_model(
    data: &[PathBuf],
    init: Option<&Path>,
    config: &TrainConfig,
    out: &Path,
) -> anyhow::Result<()> {
    let dataset = read_datasets(data)?;
    let init = init.map(|p| read_init(p, &dataset)).transpose()?;
    let (start, before) = init.map_or((None, None), |(net, info)| (Some(net), Some(info)));
    let epochs = config.epochs;
    let t = std::time::Instant::now();
    let (net, reports) = train(&dataset, start, config, &mut |r| {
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
            "{} scenes ({} from experience), {starts} starts, {epochs} epochs, seed {}{}",
            dataset.scenes.len(),
            dataset
                .scenes
                .iter()
                .filter(|s| s.preset == experience::EXPERIENCE_PRESET)
                .count(),
            config.seed,
            before.map_or(String::new(), |b| format!(
                "; fine-tuned from: {}",
                b.trained_on
            ))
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

#[cfg(test)]
mod tests {
    use super::*;

    fn dataset(gripper: &str, pixel_m: f64) -> Dataset {
        Dataset {
            gripper: gripper.into(),
            pixel_m,
            height_scale_m: dataset::HEIGHT_SCALE_M,
            scenes: Vec::new(),
        }
    }

    #[test]
    fn a_model_to_fine_tune_must_be_for_the_datas_gripper_and_pixel() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
        let info = ModelInfo::from_onnx(&std::fs::read(&path).unwrap()).unwrap();
        let (net, read) = read_init(&path, &dataset("default", info.pixel_m)).unwrap();
        assert_eq!((net.parameters(), read.gripper.as_str()), (4420, "default"));

        let other = read_init(&path, &dataset("flat", info.pixel_m)).unwrap_err();
        assert!(other.to_string().contains("\"flat\""), "{other}");
        let coarser = read_init(&path, &dataset("default", 2.0 * info.pixel_m)).unwrap_err();
        assert!(coarser.to_string().contains("a pixel"), "{coarser}");
        assert!(
            read_init(
                Path::new("/nonexistent/model.onnx"),
                &dataset("default", 0.002)
            )
            .is_err()
        );
    }

    #[test]
    fn datasets_of_different_grippers_do_not_merge() {
        let mut a = dataset("default", 0.0027);
        assert!(a.merge(dataset("default", 0.0027)).is_ok());
        let err = a.merge(dataset("flat", 0.0027)).unwrap_err();
        assert!(err.to_string().contains("datasets differ"), "{err}");
    }
}
