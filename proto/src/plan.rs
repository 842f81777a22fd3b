//! Planning request and reply conversions.

use grasp_planner::collision::ExecutionError;
use grasp_planner::{
    ApproachConstraint, BinSpec, Grasp, Mode, PlanRequest, PlanResult, PlanStats, PlanStop,
    RobotModel,
};

use crate::convert::{ConversionError, aabb, pose, required_vec3, to_pose, to_vec3, vec3};
use crate::v1;

fn invalid(field: &str, why: impl Into<String>) -> ConversionError {
    ConversionError::Invalid {
        field: field.to_owned(),
        why: why.into(),
    }
}

/// The planner request for a wire request (everything but the cloud and the gripper, which
/// the server decodes and resolves itself). This checks structure only: presence, enums and
/// the wire's "0 or unset means the default"; the values are checked once, by
/// `PlanRequest::validate`, whose errors name the same wire fields. `time_budget_s` is the
/// request's own budget; the server tightens it to the deadline.
pub fn plan_request(r: &v1::PlanGraspsRequest) -> Result<PlanRequest, ConversionError> {
    let defaults = PlanRequest::default();
    let approach = match &r.approach {
        None => defaults.approach,
        Some(a) => ApproachConstraint {
            direction: match &a.direction {
                None => defaults.approach.direction,
                Some(d) => vec3("approach.direction", d)?,
            },
            max_tilt_rad: a.max_tilt_rad.unwrap_or(defaults.approach.max_tilt_rad),
        },
    };
    let bin = match &r.bin {
        None => None,
        Some(b) => Some(BinSpec {
            inner_min_m: required_vec3("bin.inner_min_m", b.inner_min_m.as_ref())?.into(),
            inner_max_m: required_vec3("bin.inner_max_m", b.inner_max_m.as_ref())?.into(),
            wall_thickness_m: b.wall_thickness_m,
        }),
    };
    let robot = match &r.robot {
        None => None,
        Some(m) => {
            if v1::RobotKind::try_from(m.kind).is_err() {
                return Err(invalid(
                    "robot.kind",
                    format!("unknown robot kind {}", m.kind),
                ));
            }
            Some(RobotModel {
                scene_from_base: pose(
                    "robot.scene_from_base",
                    m.scene_from_base.as_ref().unwrap_or(&v1::Pose::default()),
                )?,
                flange_from_tool: pose(
                    "robot.flange_from_tool",
                    m.flange_from_tool.as_ref().unwrap_or(&v1::Pose::default()),
                )?,
            })
        }
    };
    let mode = match v1::Mode::try_from(r.mode) {
        Ok(v1::Mode::Unspecified) => Mode::Auto,
        Ok(v1::Mode::Baseline) => Mode::Baseline,
        Ok(v1::Mode::Learned) => Mode::Learned,
        Err(_) => return Err(invalid("mode", format!("unknown mode {}", r.mode))),
    };
    // The wire's 0 is "none" (a proto3 scalar cannot be unset); anything else is the planner's
    // to judge.
    let time_budget_s = (r.time_budget_s != 0.0).then_some(r.time_budget_s);
    let or = |v: u32, d: usize| if v == 0 { d } else { v as usize };
    Ok(PlanRequest {
        region: r.region.as_ref().map(|b| aabb("region", b)).transpose()?,
        max_grasps: or(r.max_grasps, defaults.max_grasps),
        time_budget_s,
        max_isf_runs: or(r.max_isf_runs, defaults.max_isf_runs),
        batch_size: or(r.batch_size, defaults.batch_size),
        seed: r.seed,
        approach,
        bin,
        workspace: r
            .workspace
            .as_ref()
            .map(|b| aabb("workspace", b))
            .transpose()?,
        robot,
        mode,
        clusters: or(r.clusters, defaults.clusters),
        pregrasp_offset_m: r.pregrasp_offset_m.unwrap_or(defaults.pregrasp_offset_m),
        clearance_m: r.clearance_m.unwrap_or(defaults.clearance_m),
        execution_error: r
            .execution_error
            .as_ref()
            .map_or(defaults.execution_error, |e| ExecutionError {
                position_m: e.position_m,
                angle_rad: e.angle_rad,
            }),
        isf: defaults.isf,
    })
}

/// The wire form of a grasp.
#[must_use]
pub fn to_grasp(rank: usize, g: &Grasp) -> v1::Grasp {
    let p = &g.score_parts;
    v1::Grasp {
        rank: u32::try_from(rank).unwrap_or(u32::MAX),
        scene_from_tool: Some(to_pose(&g.scene_from_tool)),
        pregrasp: Some(to_pose(&g.pregrasp)),
        width_m: g.width_m,
        fitting_error: g.fitting_error,
        score: g.score,
        score_parts: Some(v1::ScoreParts {
            fit: p.fit,
            coverage: p.coverage,
            antipodality: p.antipodality,
            centring: p.centring,
            clearance: p.clearance,
        }),
        coverage: g.coverage.clone(),
        open_width_m: g.open_width_m,
        approach: Some(to_vec3(&g.approach)),
        jaw_axis: Some(to_vec3(&g.jaw_axis)),
        explorer: g.explorer.to_owned(),
    }
}

fn count(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// The wire form of plan statistics; `mode` is the one planning ran in and `learned_grasps`
/// how many of the grasps the learned explorer's starts gave.
#[must_use]
pub fn to_stats(
    s: &PlanStats,
    points: usize,
    prepare_s: f64,
    mode: Mode,
    learned_grasps: usize,
) -> v1::PlanStats {
    v1::PlanStats {
        isf_runs: count(s.isf_runs),
        isf_iterations: s.isf_iterations as u64,
        fit_failures: count(s.fit_failures),
        collision_rejections: count(s.collision_rejections),
        reach_rejections: count(s.reach_rejections),
        duplicates: count(s.duplicates),
        time_to_first_s: s.time_to_first_s,
        elapsed_s: s.elapsed_s,
        stop: match s.stop {
            PlanStop::GraspsFound => v1::PlanStop::GraspsFound,
            PlanStop::TimeBudget => v1::PlanStop::TimeBudget,
            PlanStop::RunBudget => v1::PlanStop::RunBudget,
            PlanStop::Cancelled => v1::PlanStop::Cancelled,
            PlanStop::Exhausted => v1::PlanStop::Exhausted,
        }
        .into(),
        points: count(points),
        prepare_s,
        mode: match mode {
            Mode::Learned => v1::Mode::Learned,
            Mode::Baseline | Mode::Auto => v1::Mode::Baseline,
        }
        .into(),
        learned_grasps: count(learned_grasps),
    }
}

/// The wire form of a plan result (ranks from 1); `mode` is the one planning ran in.
#[must_use]
pub fn to_response(
    result: &PlanResult,
    frame_id: &str,
    points: usize,
    prepare_s: f64,
    mode: Mode,
) -> v1::PlanGraspsResponse {
    let learned = result
        .grasps
        .iter()
        .filter(|g| g.explorer == grasp_planner::plan::LEARNED_EXPLORER)
        .count();
    v1::PlanGraspsResponse {
        grasps: result
            .grasps
            .iter()
            .enumerate()
            .map(|(i, g)| to_grasp(i + 1, g))
            .collect(),
        stats: Some(to_stats(&result.stats, points, prepare_s, mode, learned)),
        frame_id: frame_id.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wire request edited by `edit` is refused, by the conversion or by the planner's
    /// validation, with an error that names `field`.
    fn check(edit: impl FnOnce(&mut v1::PlanGraspsRequest), field: &str) {
        let mut r = v1::PlanGraspsRequest::default();
        edit(&mut r);
        let err = match plan_request(&r) {
            Err(e) => e.to_string(),
            Ok(request) => request.validate().expect_err("accepted").to_string(),
        };
        assert!(
            err.starts_with(field),
            "expected an error naming {field}, got: {err}"
        );
    }

    #[test]
    fn defaults_match_the_planner() {
        let r = plan_request(&v1::PlanGraspsRequest::default()).unwrap();
        assert_eq!(r, PlanRequest::default());
        r.validate().unwrap();
    }

    #[test]
    fn clearance_and_execution_error_reach_the_planner() {
        let r = plan_request(&v1::PlanGraspsRequest {
            clearance_m: Some(0.003),
            execution_error: Some(v1::ExecutionError {
                position_m: 0.005,
                angle_rad: 0.08,
            }),
            ..v1::PlanGraspsRequest::default()
        })
        .unwrap();
        // Passed through unchanged, so compared exactly.
        assert!(r.clearance_m.to_bits() == 0.003f64.to_bits());
        assert!(
            r.execution_error
                == ExecutionError {
                    position_m: 0.005,
                    angle_rad: 0.08
                }
        );
        r.validate().unwrap();
    }

    #[test]
    fn zero_time_budget_means_none() {
        let r = plan_request(&v1::PlanGraspsRequest::default()).unwrap();
        assert_eq!(r.time_budget_s, None);
    }

    #[test]
    fn bad_fields_are_named() {
        let v = |x, y, z| Some(v1::Vec3 { x, y, z });
        let approach = |direction, max_tilt_rad| {
            Some(v1::ApproachConstraint {
                direction,
                max_tilt_rad,
            })
        };
        check(|r| r.time_budget_s = f64::NAN, "time_budget_s");
        check(|r| r.time_budget_s = -1.0, "time_budget_s");
        check(|r| r.clearance_m = Some(-0.001), "clearance_m");
        check(|r| r.clearance_m = Some(1.0), "clearance_m");
        check(
            |r| {
                r.execution_error = Some(v1::ExecutionError {
                    position_m: f64::NAN,
                    angle_rad: 0.0,
                });
            },
            "execution_error.position_m",
        );
        check(
            |r| {
                r.execution_error = Some(v1::ExecutionError {
                    position_m: 0.0,
                    angle_rad: 1.0,
                });
            },
            "execution_error.angle_rad",
        );
        check(
            |r| r.approach = approach(v(0.0, 0.0, -2.0), None),
            "approach.direction",
        );
        check(
            |r| r.approach = approach(v(0.0, f64::NAN, -1.0), None),
            "approach.direction",
        );
        check(
            |r| r.approach = approach(None, Some(4.0)),
            "approach.max_tilt_rad",
        );
        check(
            |r| r.approach = approach(None, Some(0.0)),
            "approach.max_tilt_rad",
        );
        check(
            |r| {
                r.region = Some(v1::Box3 {
                    min_m: v(0.0, 0.0, 0.0),
                    max_m: v(1.0, -1.0, 1.0),
                });
            },
            "region",
        );
        check(
            |r| {
                r.workspace = Some(v1::Box3 {
                    min_m: None,
                    max_m: v(1.0, 1.0, 1.0),
                });
            },
            "workspace.min_m",
        );
        check(
            |r| {
                r.bin = Some(v1::BinSpec {
                    inner_min_m: v(0.0, 0.0, 0.0),
                    inner_max_m: v(1.0, 1.0, 1.0),
                    wall_thickness_m: 0.0,
                });
            },
            "bin",
        );
        check(|r| r.mode = 7, "mode");
        check(|r| r.pregrasp_offset_m = Some(-0.1), "pregrasp_offset_m");
        check(|r| r.batch_size = 100_000, "batch_size");
        check(
            |r| {
                r.robot = Some(v1::RobotModel {
                    kind: 0,
                    scene_from_base: Some(v1::Pose {
                        position_m: None,
                        orientation: Some(v1::Quaternion::default()),
                    }),
                    flange_from_tool: None,
                });
            },
            "robot.scene_from_base.orientation",
        );
    }
}
