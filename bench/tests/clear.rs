//! The clutter-removal protocol in bounded form: one light bin of pins cleared with the
//! default gripper by the planner and by the naive baseline, the accounting checked.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

use grasp_bench::clear::{ClearEnd, ClearReport, ClearSettings, Picker, clear_bin};
use grasp_planner::catalogue;
use grasp_sim::Preset;

fn clear(picker: Picker) -> ClearReport {
    let gripper = catalogue::builtin("default").unwrap();
    clear_bin(
        picker,
        Preset::Light,
        1,
        &["pin_d20".to_owned()],
        &gripper,
        &ClearSettings::default(),
        &mut |_| {},
    )
    .unwrap()
}

fn check_accounting(r: &ClearReport) {
    assert_eq!(
        r.successes + r.approach_collisions + r.nothing_grasped + r.slipped,
        r.attempts,
        "{r:?}"
    );
    assert!(r.cleared_fitting <= r.successes && r.cleared_fitting <= r.fitting());
    assert!(r.fit_within_cone <= r.fitting() && r.cleared_within_cone <= r.cleared_fitting);
    assert!(r.cleared_within_cone <= r.fit_within_cone, "{r:?}");
    assert_eq!(
        r.plan_ms.len(),
        r.attempts + usize::from(r.end == ClearEnd::NoGrasp)
    );
    assert!(r.attempts <= 2 * r.parts, "{r:?}");
}

#[test]
fn the_planner_clears_most_of_a_light_bin_of_pins() {
    let r = clear(Picker::Planner);
    check_accounting(&r);
    assert_eq!(r.parts, 5);
    assert_eq!(r.excluded, 0, "a 20 mm pin fits the 10-30 mm jaw");
    assert_eq!(
        r.fit_within_cone, 5,
        "a jaw across a lying pin is horizontal"
    );
    assert!(r.attempts > 0);
    assert!(
        r.cleared_fitting >= 3,
        "{} of {} pins lifted out: {r:?}",
        r.cleared_fitting,
        r.parts
    );
}

#[test]
fn the_naive_baseline_runs_the_same_protocol() {
    let r = clear(Picker::Naive);
    check_accounting(&r);
    assert!(r.attempts > 0, "{r:?}");
}
