//! The per-exposure truth file (`sim/README.md`): one row per exposure, including exposures with
//! no star on the detector, whose `fault` and `delivered` the per-star truth CSV cannot hold.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use sim_support::{read_truth, scratch, Sim};
use std::collections::BTreeMap;
use std::time::Duration;

fn run(dir: &std::path::Path, extra: &[&str]) -> (Vec<sim_support::Row>, Vec<sim_support::Row>) {
    let (out, truth) = (dir.join("cap.bin"), dir.join("truth.csv"));
    let mut args = vec![
        "--out-file",
        out.to_str().unwrap(),
        "--rate",
        "0",
        "--exposures",
        "40",
        "--seed",
        "9",
        "--truth",
        truth.to_str().unwrap(),
    ];
    args.extend(extra);
    assert!(Sim::spawn(&args).wait(Duration::from_secs(60)));
    let (_, stars) = read_truth(&truth);
    let (header, exposures) = read_truth(&dir.join("truth.exposures.csv"));
    assert_eq!(header.join(","), "exposure,time_us,ccd_temp_c,optics_temp_c,q_stu_icrs_w,q_stu_icrs_x,q_stu_icrs_y,q_stu_icrs_z,q_body_icrs_w,q_body_icrs_x,q_body_icrs_y,q_body_icrs_z,stars,fault,delivered");
    (stars, exposures)
}

#[test]
fn every_exposure_has_a_row_even_without_stars() {
    let dir = scratch("truth-exposures");
    // No star is brighter than V -5: every exposure is star-less; half the frames are dropped.
    let (stars, exposures) = run(&dir, &["--vmag-max", "-5", "--drop-rate", "0.5"]);
    assert!(stars.is_empty());
    assert_eq!(exposures.len(), 40);
    for (i, e) in exposures.iter().enumerate() {
        assert_eq!(e.u("exposure"), i as u64);
        assert_eq!(e.u("stars"), 0);
    }
    let dropped = exposures
        .iter()
        .filter(|e| e.s("fault").contains("dropped"))
        .count();
    assert!((5..=35).contains(&dropped), "{dropped} of 40 dropped");
    assert!(exposures
        .iter()
        .all(|e| e.s("fault") == "none" || e.s("fault").contains("dropped")));

    // With stars, `stars` counts the exposure's rows of truth.csv and the shared fields agree.
    let (stars, exposures) = run(&dir, &[]);
    let mut per: BTreeMap<u64, Vec<&sim_support::Row>> = BTreeMap::new();
    for s in &stars {
        per.entry(s.u("exposure")).or_default().push(s);
    }
    assert_eq!(exposures.len(), 40);
    for e in &exposures {
        let rows = per.get(&e.u("exposure")).map_or(&[][..], |v| &v[..]);
        assert_eq!(e.u("stars"), rows.len() as u64);
        for r in rows {
            for c in [
                "time_us",
                "fault",
                "delivered",
                "q_stu_icrs_w",
                "ccd_temp_c",
            ] {
                assert_eq!(e.s(c), r.s(c), "{c}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
