//! Experience: the robot agent's attempts as training scenes, so that a cell's model learns
//! from its own picks.
//!
//! The agent keeps every planned cloud beside its store (`[store] clouds_dir`, named by the
//! attempt's `cloud_hash`). Each kept cloud is prepared as the server prepares a request's
//! (the same decoding and normal estimation) and rendered as the learned explorer renders it
//! at inference. Each attempt that executed a grasp on it becomes a start at that grasp's
//! TCP, jaw and opening, labelled by whether the part was delivered. Attempts that a device
//! fault ended, that never completed or that executed no grasp carry no label of the grasp
//! and are left out, as are attempts made with another gripper or without a kept cloud; the
//! report counts each.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use grasp_agent::store::{Attempt, CloudArchive, Outcome, Store};
use grasp_learned::input::input_channels;
use grasp_planner::math::{Point3, Pose, Vector3};
use grasp_planner::plan::{Feedback, Proposal, Scene};
use grasp_planner::render::HeightMap;
use grasp_planner::{Cancel, Explorer, Grasp, Gripper, ObjectSurface, PlanRequest};
use serde::Serialize;

use crate::dataset::{Dataset, HEIGHT_SCALE_M, RunOutcome, SceneRecord, StartRecord, pixel_for};

/// The preset name experience scenes carry in a [`Dataset`].
pub const EXPERIENCE_PRESET: &str = "experience";

/// What became of the store's attempts.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ExperienceReport {
    /// Attempts in the store.
    pub attempts: usize,
    /// Attempts made into labelled starts.
    pub used: usize,
    /// Of those, delivered parts (positive starts).
    pub delivered: usize,
    /// Left out: ended by a device fault.
    pub faults: usize,
    /// Left out: never completed (`started`).
    pub unfinished: usize,
    /// Left out: no grasp executed (nothing planned, or none reachable).
    pub no_grasp: usize,
    /// Left out: planned for another gripper.
    pub other_gripper: usize,
    /// Left out: the cloud was not kept, is no longer there, or does not read back as a
    /// cloud the planner accepts.
    pub no_cloud: usize,
    /// Why each of those clouds was left out: `HASH: reason`.
    pub unusable_clouds: Vec<String>,
    /// Left out: the grasp's TCP is outside the rendered region.
    pub outside_map: usize,
    /// Distinct clouds, one scene each.
    pub scenes: usize,
}

/// The attempts of `store` made with the gripper `gripper_name` (`gripper` as loaded) as a
/// dataset, with the clouds from `clouds_dir`.
pub fn from_store(
    store: &Path,
    clouds_dir: &Path,
    gripper: &Gripper,
    gripper_name: &str,
) -> anyhow::Result<(Dataset, ExperienceReport)> {
    anyhow::ensure!(store.exists(), "no experience store at {}", store.display());
    let attempts = Store::open(store)
        .with_context(|| format!("opening {}", store.display()))?
        .attempts()?;
    let mut report = ExperienceReport {
        attempts: attempts.len(),
        ..ExperienceReport::default()
    };
    // Labelled attempts by cloud, in the store's order, each with its executed grasp's open
    // width and pose (read once).
    let mut by_cloud: BTreeMap<String, Vec<Executed<'_>>> = BTreeMap::new();
    for a in &attempts {
        match a.outcome {
            Outcome::Fault => report.faults += 1,
            Outcome::Started => report.unfinished += 1,
            Outcome::Success | Outcome::Failed => {
                if a.gripper_name() != Some(gripper_name) {
                    report.other_gripper += 1;
                } else if let Some(executed) = Executed::of(a) {
                    by_cloud
                        .entry(a.cloud_hash.clone())
                        .or_default()
                        .push(executed);
                } else {
                    report.no_grasp += 1;
                }
            }
        }
    }
    let pixel_m = pixel_for(gripper);
    let mut ordered: Vec<(String, Vec<Executed<'_>>)> = by_cloud.into_iter().collect();
    ordered.sort_by_key(|(_, list)| list[0].attempt.id);
    let mut scenes = Vec::new();
    for (hash, list) in ordered {
        let rendered = CloudArchive::read(clouds_dir, &hash)
            .map_err(anyhow::Error::from)
            .and_then(|cloud| render(&cloud, gripper, list[0].attempt, pixel_m));
        let map = match rendered {
            Ok(Some(map)) => map,
            Ok(None) => {
                report.outside_map += list.len();
                continue;
            }
            Err(e) => {
                report.no_cloud += list.len();
                report.unusable_clouds.push(format!("{hash}: {e:#}"));
                continue;
            }
        };
        let mut starts = Vec::new();
        for Executed {
            attempt: a,
            open_width_m,
            pose,
        } in &list
        {
            let Some((u, v)) = map.pixel_of(&Point3::from(pose.translation.vector)) else {
                report.outside_map += 1;
                continue;
            };
            let delivered = a.outcome == Outcome::Success;
            let jaw: Vector3 = pose.rotation * gripper.jaw_axis();
            starts.push(StartRecord {
                u,
                v,
                outcome: RunOutcome::Accepted,
                lifted: Some(delivered),
                jaw_angle_rad: map.angle_of(&jaw) as f32,
                width_fraction: (open_width_m / gripper.d_max_m()) as f32,
            });
            report.used += 1;
            report.delivered += usize::from(delivered);
        }
        if starts.is_empty() {
            continue;
        }
        scenes.push(SceneRecord {
            preset: EXPERIENCE_PRESET.into(),
            seed: list[0].attempt.id.max(0) as u64,
            parts: Vec::new(),
            width_px: map.width_px,
            height_px: map.height_px,
            channels: input_channels(&map, HEIGHT_SCALE_M),
            starts,
        });
    }
    report.scenes = scenes.len();
    Ok((
        Dataset {
            gripper: gripper_name.to_owned(),
            pixel_m,
            height_scale_m: HEIGHT_SCALE_M,
            scenes,
        },
        report,
    ))
}

/// An attempt that executed a grasp: the grasp's open width and its pose in the robot base
/// frame, read once from the stored plan.
struct Executed<'a> {
    attempt: &'a Attempt,
    open_width_m: f64,
    pose: Pose,
}

impl<'a> Executed<'a> {
    /// `attempt`'s executed grasp, if it has one with a pose.
    fn of(attempt: &'a Attempt) -> Option<Self> {
        let grasp = attempt.executed_grasp()?;
        Some(Self {
            attempt,
            open_width_m: grasp.open_width_m,
            pose: grasp.base_from_tool.as_ref()?.pose(),
        })
    }
}

/// The height map the learned explorer renders of `cloud` planned as `attempt` asked
/// (`None`: nothing of the cloud is in the region of interest).
fn render(
    cloud: &grasp_planner::PointCloud,
    gripper: &Gripper,
    attempt: &Attempt,
    pixel_m: f64,
) -> anyhow::Result<Option<HeightMap>> {
    // Through the server's own conversion: the same defaults, normals and viewpoint.
    let decoded = grasp_proto::convert::decode_cloud(
        Some(&grasp_proto::convert::encode_cloud(cloud, "base")),
        usize::MAX,
    )?;
    let cancel = Cancel::new();
    let surface = ObjectSurface::with_normals_estimated(
        decoded.cloud,
        decoded.normal_neighbours,
        decoded.viewpoint_m,
        &cancel,
    )?;
    let request = PlanRequest {
        bin: attempt.bin().map(|b| b.spec()),
        ..PlanRequest::default()
    };
    let mut map = None;
    match grasp_planner::plan_with_explorer(
        &surface,
        gripper,
        &request,
        |scene| Renderer::new(scene, pixel_m, &mut map),
        &cancel,
        &mut |_| true,
    ) {
        Ok(_) | Err(grasp_planner::PlanError::EmptyRegion) => Ok(map),
        Err(e) => Err(e.into()),
    }
}

/// An explorer that only renders the prepared scene and proposes nothing.
struct Renderer;

impl Renderer {
    fn new(scene: &Scene<'_>, pixel_m: f64, out: &mut Option<HeightMap>) -> Self {
        *out = grasp_learned::input::render_scene(scene, pixel_m).ok();
        Self
    }
}

impl Explorer for Renderer {
    fn propose(&mut self, _: &Scene<'_>, _: &[Grasp], _: usize, _: &mut Vec<Proposal>) {}

    fn record(&mut self, _: &Proposal, _: &Feedback<'_>) {}
}
