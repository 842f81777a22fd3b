//! The dataset and training pipeline in bounded form: a small sim dataset, a short training
//! run that is deterministic whatever the thread count, and the exported ONNX graph computing
//! through ort what the trainer computed.

use grasp_learned::input::CHANNELS;
use grasp_learned::net::Fcn;
use grasp_learned::{Model, ModelInfo};
use grasp_planner::catalogue;
use grasp_planner::render::HeightMap;
use grasp_sim::Preset;
use grasp_train::dataset::{DatasetConfig, generate};
use grasp_train::fcn::predict;
use grasp_train::train::{TrainConfig, train};

fn small_dataset() -> grasp_train::dataset::Dataset {
    let gripper = catalogue::builtin("default").expect("built-in");
    let config = DatasetConfig {
        presets: vec![Preset::Light],
        seeds: vec![2001, 2002],
        parts: vec!["pin_d20".to_owned()],
        max_runs: 48,
    };
    generate(&gripper, &config, &mut |_| {}).expect("dataset")
}

#[test]
fn a_small_dataset_trains_deterministically_whatever_the_thread_count() {
    let data = small_dataset();
    assert_eq!(data.scenes.len(), 2);
    let starts: Vec<_> = data.scenes.iter().flat_map(|s| &s.starts).collect();
    assert!(
        starts.len() >= 40,
        "most of the 96 runs are recorded: {}",
        starts.len()
    );
    assert!(
        starts.iter().any(|s| s.positive()),
        "some start lifted a pin"
    );
    assert!(starts.iter().any(|s| !s.positive()), "some start failed");
    for s in &data.scenes {
        assert_eq!(
            s.channels.len(),
            CHANNELS * s.width_px as usize * s.height_px as usize
        );
    }
    let config = TrainConfig {
        epochs: 2,
        batch: 16,
        validate_every: 2,
        ..TrainConfig::default()
    };
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
            .install(|| train(&data, None, &config, &mut |_| {}).expect("trains"))
    };
    let (one, reports) = run(1);
    let (two, _) = run(2);
    assert_eq!(one, two, "the same weights with one thread and with two");
    assert_eq!(reports.len(), 2);
    assert!(reports.iter().all(|r| r.train_loss.is_finite()));
    assert!(
        reports[1].train_loss < reports[0].train_loss,
        "the loss falls: {reports:?}"
    );
}

#[test]
fn the_exported_graph_computes_what_the_trainer_computes() {
    // A network with random weights: exported, loaded through ort, run on a whole image;
    // the trainer's patch computation at a pixel must give the same four outputs.
    let mut net = Fcn::standard();
    let mut state = 12_345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    for layer in &mut net.layers {
        layer.weights.iter_mut().for_each(|w| *w = 0.4 * next());
        layer.bias.iter_mut().for_each(|b| *b = 0.1 * next());
    }
    let info = ModelInfo {
        gripper: "default".into(),
        pixel_m: 0.002,
        height_scale_m: 0.05,
        trained_on: "random weights".into(),
    };
    let model = Model::from_bytes(&net.to_onnx(&info)).expect("loads through ort");
    assert_eq!(model.info(), &info);
    let (w, h) = (64usize, 56usize);
    let mut map = HeightMap {
        width_px: w as u32,
        height_px: h as u32,
        pixel_m: 0.002,
        approach: grasp_planner::math::Vector3::new(0.0, 0.0, -1.0),
        axes: [
            grasp_planner::math::Vector3::x(),
            grasp_planner::math::Vector3::new(0.0, -1.0, 0.0),
        ],
        origin: grasp_planner::math::Point3::origin(),
        height_m: vec![f32::NAN; w * h],
        point: vec![u32::MAX; w * h],
        normal: vec![[0.0; 3]; w * h],
    };
    for v in 10..46 {
        for u in 8..56 {
            let i = v * w + u;
            map.height_m[i] = 0.01 * ((u as f32) * 0.3).sin() + 0.002 * v as f32;
            map.normal[i] = [0.1 * next(), 0.1 * next(), 0.99];
        }
    }
    let maps = model.predict(&map).expect("runs");
    let input = grasp_learned::input::input_channels(&map, 0.05);
    let size = net.receptive_field_px();
    let half = size / 2;
    // Pixels whose receptive field lies inside the image (the explorer renders a border of
    // half the field around the region of interest, so every pixel it reads is one).
    for (u, v) in [(32usize, 28usize), (15, 15), (48, 40), (20, 33)] {
        // The patch around (u, v), `[pixel][channel]`, zero outside the image.
        let mut patch = vec![0.0f32; size * size * CHANNELS];
        for py in 0..size {
            for px in 0..size {
                let (x, y) = ((u + px) as i64 - half as i64, (v + py) as i64 - half as i64);
                if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                    continue;
                }
                for c in 0..CHANNELS {
                    patch[(py * size + px) * CHANNELS + c] =
                        input[c * w * h + y as usize * w + x as usize];
                }
            }
        }
        let out = predict(&net, &patch, size);
        let i = v * w + u;
        let quality = 1.0 / (1.0 + (-out[0]).exp());
        assert!(
            (quality - maps.quality[i]).abs() < 1e-4,
            "quality at ({u}, {v}): trainer {quality}, ort {}",
            maps.quality[i]
        );
        let angle = 0.5 * out[2].atan2(out[1]);
        assert!((angle - maps.angle_rad(i)).abs() < 1e-3);
        assert!((out[3].clamp(0.0, 1.0) - maps.width_fraction(i)).abs() < 1e-4);
    }
}
