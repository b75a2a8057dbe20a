//! Reference values from evo 1.38.1 on the files of `../shared/data/evo`, to relative 1e-6.
//!
//! Each case gives the exact command that produced the numbers (run in that folder; values
//! taken at full precision from `--save_results` `stats.json`, scale from `-v` output). The
//! first five are the ones of `REFERENCE.md`. KITTI files are associated by index, TUM and
//! EuRoC by timestamp (evo default max. difference 0.01 s).

use ssp_eval::input::{load_pair, LoadOptions};
use ssp_eval::metrics::parse_alignment;
use ssp_eval::{ape, rpe, DeltaUnit, Relation, RpeOptions, Statistics};
use std::path::PathBuf;

/// Relative tolerance required by the issue.
const REL_TOL: f64 = 1e-6;
/// Absolute floor for values that are ~0 (first pose of an unaligned trajectory).
const ABS_FLOOR: f64 = 1e-12;

fn data() -> Option<PathBuf> {
    ssp_testdata::shared("evo")
}

/// evo stats in its order: rmse, mean, median, std, min, max, sse.
struct Want {
    stats: [f64; 7],
    n: usize,
    scale: f64,
}

fn check(name: &str, got: &Statistics, scale: f64, want: &Want) {
    let g = [
        got.rmse, got.mean, got.median, got.std, got.min, got.max, got.sse,
    ];
    let names = ["rmse", "mean", "median", "std", "min", "max", "sse"];
    for k in 0..7 {
        let (a, b) = (g[k], want.stats[k]);
        let err = (a - b).abs();
        assert!(
            err <= REL_TOL * b.abs() || err <= ABS_FLOOR,
            "{name}: {} = {a:.12e}, evo {b:.12e} (rel {:.2e})",
            names[k],
            err / b.abs()
        );
    }
    assert_eq!(got.n, want.n, "{name}: n");
    assert!(
        (scale - want.scale).abs() <= REL_TOL * want.scale,
        "{name}: scale {scale} vs {}",
        want.scale
    );
}

fn case_ape(gt: &str, est: &str, align: &str, rel: Relation, want: Want) {
    let Some(d) = data() else { return };
    let p = load_pair(&d.join(gt), &d.join(est), &LoadOptions::default()).unwrap();
    let r = ape(
        &p.reference,
        &p.estimate,
        parse_alignment(align).unwrap(),
        rel,
    )
    .unwrap();
    check(
        &format!("ape {gt} {est} {align} {rel:?}"),
        &r.stats,
        r.scale(),
        &want,
    );
}

fn case_rpe(gt: &str, est: &str, opts: RpeOptions, want: Want) {
    let Some(d) = data() else { return };
    let p = load_pair(&d.join(gt), &d.join(est), &LoadOptions::default()).unwrap();
    let r = rpe(&p.reference, &p.estimate, &opts).unwrap();
    check(
        &format!("rpe {gt} {est} {opts:?}"),
        &r.stats,
        r.scale(),
        &want,
    );
}

fn rpe_opts(
    delta: f64,
    unit: DeltaUnit,
    all_pairs: bool,
    relation: Relation,
    align: &str,
) -> RpeOptions {
    RpeOptions {
        delta,
        unit,
        all_pairs,
        relation,
        align: parse_alignment(align).unwrap(),
    }
}

const GT: &str = "KITTI_00_gt.txt";
const ORB: &str = "KITTI_00_ORB.txt";
const SPTAM: &str = "KITTI_00_SPTAM.txt";

// ---- REFERENCE.md (KITTI_00_ORB.txt, index association) ----

#[test]
fn kitti_orb_ape_none() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt
    case_ape(
        GT,
        ORB,
        "none",
        Relation::Trans,
        Want {
            stats: [
                7.790288882656827,
                7.01175040166684,
                6.801631674560281,
                3.3946954473076767,
                4.000000055511189e-09,
                13.458508807381891,
                275586.9365744946,
            ],
            n: 4541,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_orb_ape_se3() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a
    case_ape(
        GT,
        ORB,
        "se3",
        Relation::Trans,
        Want {
            stats: [
                1.303449714565045,
                1.1569971285389946,
                1.0656247695558074,
                0.6002822693968386,
                0.06931322021483205,
                3.587949120678975,
                7715.073440293025,
            ],
            n: 4541,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_orb_ape_sim3() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -as   (scale 1.0046980764526638)
    case_ape(
        GT,
        ORB,
        "sim3",
        Relation::Trans,
        Want {
            stats: [
                0.937709073611404,
                0.8726926319693136,
                0.8446910134863976,
                0.3430829008266512,
                0.17951466687995615,
                2.693499863613383,
                3992.8936108752687,
            ],
            n: 4541,
            scale: 1.0046980764526638,
        },
    );
}

#[test]
fn kitti_orb_rpe_trans() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 1 --delta_unit f
    case_rpe(
        GT,
        ORB,
        RpeOptions::default(),
        Want {
            stats: [
                0.028120377017393856,
                0.019301310981393958,
                0.01470904343858892,
                0.020450305572286533,
                0.00031240026309761656,
                0.30271249059536337,
                3.5900304403456915,
            ],
            n: 4540,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_orb_rpe_angle() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 1 --delta_unit f -r angle_deg
    case_rpe(
        GT,
        ORB,
        rpe_opts(1.0, DeltaUnit::Frames, false, Relation::AngleDeg, "none"),
        Want {
            stats: [
                0.11497352125979227,
                0.059583454923114204,
                0.04107440527534105,
                0.09832966231153813,
                0.0022435537758804243,
                2.196615406942412,
                60.01385408257661,
            ],
            n: 4540,
            scale: 1.0,
        },
    );
}

// ---- S-PTAM (KITTI, index association) ----

#[test]
fn kitti_sptam_ape_sim3() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -as   (scale 1.0045265524039813)
    case_ape(
        GT,
        SPTAM,
        "sim3",
        Relation::Trans,
        Want {
            stats: [
                3.635293564338599,
                3.357305778620563,
                3.4798637552963627,
                1.394222797031597,
                0.22699281394826779,
                7.291831027981561,
                60010.946576403134,
            ],
            n: 4541,
            scale: 1.0045265524039813,
        },
    );
}

#[test]
fn kitti_sptam_ape_scale_only() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -s   (scale 1.0045265524039813)
    case_ape(
        GT,
        SPTAM,
        "scale",
        Relation::Trans,
        Want {
            stats: [
                8.871464612435021,
                8.27851912008115,
                7.911296489297437,
                3.188887823072124,
                5.578801530853849e-16,
                15.048365518339732,
                357389.797922748,
            ],
            n: 4541,
            scale: 1.0045265524039813,
        },
    );
}

#[test]
fn kitti_sptam_ape_se3_angle() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -a -r angle_deg
    case_ape(
        GT,
        SPTAM,
        "se3",
        Relation::AngleDeg,
        Want {
            stats: [
                1.7255397220511255,
                1.37712860994452,
                1.0407174490389552,
                1.0397134817095282,
                0.0866296938332659,
                9.979460604256174,
                13520.769976320667,
            ],
            n: 4541,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_ape_full() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -r full
    case_ape(
        GT,
        SPTAM,
        "none",
        Relation::Full,
        Want {
            stats: [
                9.224733316434383,
                8.623959171884897,
                8.28235776110964,
                3.274604244942713,
                1.0000057852103687e-07,
                14.912341595004273,
                386419.5953121379,
            ],
            n: 4541,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_ape_rot() {
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -r rot_part
    case_ape(
        GT,
        SPTAM,
        "none",
        Relation::Rot,
        Want {
            stats: [
                0.05945163825245457,
                0.054191594527834834,
                0.04987262019192749,
                0.024449302105202554,
                1.0000057852103687e-07,
                0.2793642277015602,
                16.050152197980168,
            ],
            n: 4541,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_rpe_meters() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 100 --delta_unit m
    case_rpe(
        GT,
        SPTAM,
        rpe_opts(100.0, DeltaUnit::Meters, false, Relation::Trans, "none"),
        Want {
            stats: [
                2.6114856788807708,
                2.1758875613326394,
                1.6696166449496115,
                1.444081289760815,
                0.5648991637876112,
                6.8496393099308674,
                252.33472568697633,
            ],
            n: 37,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_rpe_meters_all_pairs() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 100 --delta_unit m --all_pairs
    case_rpe(
        GT,
        SPTAM,
        rpe_opts(100.0, DeltaUnit::Meters, true, Relation::Trans, "none"),
        Want {
            stats: [
                2.714585998251639,
                2.1620066955850157,
                1.69102756686517,
                1.6415554179342868,
                0.09324186130292529,
                16.410085267348325,
                32843.53112146545,
            ],
            n: 4457,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_rpe_frames_all_pairs_angle() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 10 --delta_unit f --all_pairs -r angle_deg
    case_rpe(
        GT,
        SPTAM,
        rpe_opts(10.0, DeltaUnit::Frames, true, Relation::AngleDeg, "none"),
        Want {
            stats: [
                1.256450938510324,
                0.8660358072234892,
                0.547645377037602,
                0.9103026647715766,
                0.013398803733773147,
                9.78079122133108,
                7152.94906176302,
            ],
            n: 4531,
            scale: 1.0,
        },
    );
}

#[test]
fn kitti_sptam_rpe_full_sim3() {
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 5 --delta_unit f -r full -as
    case_rpe(
        GT,
        SPTAM,
        rpe_opts(5.0, DeltaUnit::Frames, false, Relation::Full, "sim3"),
        Want {
            stats: [
                0.13493726950805648,
                0.09915581636230085,
                0.08336447889341767,
                0.09152153180435488,
                0.010681812400096496,
                1.143113408849521,
                16.532924565679203,
            ],
            n: 908,
            scale: 1.0045265524039813,
        },
    );
}

// ---- TUM (timestamp association, max. diff 0.01 s) ----

const FR1_GT: &str = "freiburg1_xyz-groundtruth.txt";
const FR1_EST: &str = "freiburg1_xyz-rgbdslam.txt";

#[test]
fn tum_fr1_ape_none() {
    // evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt
    case_ape(
        FR1_GT,
        FR1_EST,
        "none",
        Relation::Trans,
        Want {
            stats: [
                0.020079418378506592,
                0.01806251843069654,
                0.016517756173282168,
                0.008770887660884508,
                0.0012561023047507462,
                0.04328943388403233,
                0.31649868829899996,
            ],
            n: 785,
            scale: 1.0,
        },
    );
}

#[test]
fn tum_fr1_ape_se3() {
    // evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -a
    case_ape(
        FR1_GT,
        FR1_EST,
        "se3",
        Relation::Trans,
        Want {
            stats: [
                0.013470088849733695,
                0.012024498709110232,
                0.011183186775061079,
                0.006070809205890624,
                0.0009550461813178077,
                0.03475954589500904,
                0.14243298549148023,
            ],
            n: 785,
            scale: 1.0,
        },
    );
}

#[test]
fn tum_fr1_rpe_angle() {
    // evo_rpe tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -r angle_deg
    case_rpe(
        FR1_GT,
        FR1_EST,
        rpe_opts(1.0, DeltaUnit::Frames, false, Relation::AngleDeg, "none"),
        Want {
            stats: [
                0.35361316104479856,
                0.3003065811400405,
                0.262138999669449,
                0.186703575188251,
                0.016937143523711364,
                1.6332960623334578,
                98.0331378486502,
            ],
            n: 784,
            scale: 1.0,
        },
    );
}

#[test]
fn tum_fr2_desk_ape_sim3() {
    // evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB.txt -as   (scale 0.9969698308032563)
    case_ape(
        "fr2_desk_groundtruth.txt",
        "fr2_desk_ORB.txt",
        "sim3",
        Relation::Trans,
        Want {
            stats: [
                0.006123163030157291,
                0.005586197318706158,
                0.005305225075852879,
                0.0025074937707530087,
                0.0001897958096084112,
                0.021476785562787627,
                0.08151005482370602,
            ],
            n: 2174,
            scale: 0.9969698308032563,
        },
    );
}

#[test]
fn tum_fr2_desk_rpe_meters_sim3() {
    // evo_rpe tum fr2_desk_groundtruth.txt fr2_desk_ORB.txt -as --delta 1 --delta_unit m
    case_rpe(
        "fr2_desk_groundtruth.txt",
        "fr2_desk_ORB.txt",
        rpe_opts(1.0, DeltaUnit::Meters, false, Relation::Trans, "sim3"),
        Want {
            stats: [
                0.013191686136857127,
                0.0117270928465699,
                0.010722241157046414,
                0.006041181713975963,
                0.002865873024605444,
                0.026626872776074135,
                0.0031323704964002735,
            ],
            n: 18,
            scale: 0.9969698308032563,
        },
    );
}

// ---- EuRoC (CSV ground truth in ns, TUM estimate; timestamp association) ----

#[test]
fn euroc_v102_ape_sim3() {
    // evo_ape euroc V102_groundtruth.csv V102.txt -as   (scale 0.9796982521745786)
    case_ape(
        "V102_groundtruth.csv",
        "V102.txt",
        "sim3",
        Relation::Trans,
        Want {
            stats: [
                0.08384138804295284,
                0.0748410847826337,
                0.07194517866622532,
                0.03779140613324187,
                0.0070002905794235674,
                0.22665179238276975,
                5.609443922477258,
            ],
            n: 798,
            scale: 0.9796982521745786,
        },
    );
}

#[test]
fn euroc_v102_rpe_angle_se3() {
    // evo_rpe euroc V102_groundtruth.csv V102.txt -a -r angle_deg --delta 10 --delta_unit f
    case_rpe(
        "V102_groundtruth.csv",
        "V102.txt",
        rpe_opts(10.0, DeltaUnit::Frames, false, Relation::AngleDeg, "se3"),
        Want {
            stats: [
                1.2943706668898767,
                0.6017503071129581,
                0.2550882267350715,
                1.1459895249060543,
                0.03100546717714591,
                8.264774820267249,
                132.35623844109057,
            ],
            n: 79,
            scale: 1.0,
        },
    );
}

/// Half a unit in the 6th decimal: REFERENCE.md prints its numbers rounded to 6 decimals.
const PRINTED_HALF_ULP: f64 = 5.0e-7 * (1.0 + 1e-9);

/// Reads `REFERENCE.md` itself and checks the five rows (in its order) against our numbers, to
/// relative 1e-6 or the printed rounding, whichever is larger.
#[test]
fn reference_md_table() {
    let Some(d) = data() else { return };
    let text = std::fs::read_to_string(d.join("REFERENCE.md")).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| l.starts_with("| `evo") || l.starts_with("| same"))
        .map(|l| {
            l.split('|')
                .skip(2)
                .filter_map(|c| c.trim().parse::<f64>().ok())
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), 5, "REFERENCE.md rows");
    let p = load_pair(&d.join(GT), &d.join(ORB), &LoadOptions::default()).unwrap();
    let (q, e) = (&p.reference, &p.estimate);
    let ours = [
        ape(q, e, parse_alignment("none").unwrap(), Relation::Trans)
            .unwrap()
            .stats,
        ape(q, e, parse_alignment("se3").unwrap(), Relation::Trans)
            .unwrap()
            .stats,
        ape(q, e, parse_alignment("sim3").unwrap(), Relation::Trans)
            .unwrap()
            .stats,
        rpe(q, e, &RpeOptions::default()).unwrap().stats,
        rpe(
            q,
            e,
            &rpe_opts(1.0, DeltaUnit::Frames, false, Relation::AngleDeg, "none"),
        )
        .unwrap()
        .stats,
    ];
    for (row, s) in rows.iter().zip(&ours) {
        assert_eq!(row.len(), 7, "{row:?}");
        let got = [s.rmse, s.mean, s.median, s.std, s.min, s.max, s.sse];
        for (a, b) in got.iter().zip(row) {
            let tol = (REL_TOL * b.abs()).max(PRINTED_HALF_ULP);
            assert!((a - b).abs() <= tol, "{a} vs REFERENCE.md {b}");
        }
    }
    // The Sim3 scale printed in the table's third row.
    assert!(text.contains("scale 1.0046980764526638"));
}
