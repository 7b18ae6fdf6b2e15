//! Scanner-simulator tests: geometry of noiseless views, labels, noise
//! statistics, merging back through the table kinematics.

use super::scan::{PosedScene, ScanScene, Surface};
use super::*;
use crate::math::{Point3, Vector3};

/// A quarter-resolution scanner: enough points on a 40 mm part, quick to run.
fn small_scanner() -> ScannerModel {
    ScannerModel {
        columns: 516,
        rows: 386,
        ..ScannerModel::default()
    }
}

fn die_scene(case: DamageCase) -> ScanScene {
    default_scene(standard_case(PartKind::Die, case).expect("standard case"))
}

#[test]
fn synth_noiseless_points_lie_on_the_damaged_part_and_plate() {
    for part in [PartKind::Die, PartKind::Bracket] {
        let scene = default_scene(standard_case(part, DamageCase::TwoSites).expect("case"));
        let scanner = ScannerModel::default().noiseless();
        let (a, b) = (0.0, -20.0);
        let view = simulate_view(&scene, &scanner, a, b, 7).expect("view");
        let home_from_scanner = scene
            .table
            .home_from_scanner(&scene.machine_from_scanner, a, b);
        let nominal_from_scanner = scene.machine_from_nominal.inverse() * home_from_scanner;
        let (mut part_points, mut damaged_points, mut plate_points) = (0, 0, 0);
        for (p, truth) in view.cloud_in_scanner.points.iter().zip(&view.truth) {
            match *truth {
                PointTruth::Part { damaged } => {
                    let q = nominal_from_scanner * p;
                    let to_nominal = scene.part.distance_to_nominal_surface(&q);
                    let to_solid = scene
                        .part
                        .distance_to_removal_boundary(&q)
                        .unwrap_or(f64::INFINITY);
                    if damaged {
                        damaged_points += 1;
                        assert!(to_solid <= 1e-6, "{q}: {to_solid} from a removal boundary");
                        assert!(to_nominal > 0.0, "{q}");
                        assert!(scene.part.inside_nominal(&q) || to_nominal <= 1e-6, "{q}");
                    } else {
                        part_points += 1;
                        assert!(to_nominal <= 1e-6, "{q}: {to_nominal} off the nominal");
                        assert!(!scene.part.removed(&q) || to_solid <= 1e-6, "{q}");
                    }
                }
                PointTruth::Plate => {
                    plate_points += 1;
                    let q = home_from_scanner * p;
                    let c = scene.table.yaw_axis_point;
                    assert!((q.z - c.z).abs() <= 1e-6, "{q}");
                    assert!((q.x - c.x).abs() <= scene.plate_half_size_mm + 1e-6);
                    assert!((q.y - c.y).abs() <= scene.plate_half_size_mm + 1e-6);
                }
                PointTruth::Outlier => panic!("a noiseless view has no outliers"),
            }
        }
        let name = part.name();
        assert!(part_points > 2000, "{name}: {part_points} part points");
        assert!(
            damaged_points > 20,
            "{name}: {damaged_points} damaged points"
        );
        assert!(plate_points > 10_000, "{name}: {plate_points} plate points");
    }
}

#[test]
fn synth_labels_agree_with_casting_and_normals_face_the_scanner() {
    let scene = die_scene(DamageCase::One(DamageKind::Cavity));
    let scanner = small_scanner().noiseless();
    let view = simulate_view(&scene, &scanner, 120.0, -20.0, 1).expect("view");
    let posed = PosedScene::new(&scene, 120.0, -20.0);
    let normals = view.cloud_in_scanner.normals.as_ref().expect("normals");
    for (i, (p, truth)) in view
        .cloud_in_scanner
        .points
        .iter()
        .zip(&view.truth)
        .enumerate()
    {
        let dir = p.coords.normalize();
        let hit = posed.cast(&dir, 2000.0).expect("the ray hits again");
        assert!((hit.point_in_scanner - p).norm() < 1e-6);
        let expected = match hit.surface {
            Surface::Part { damaged } => PointTruth::Part { damaged },
            Surface::Plate => PointTruth::Plate,
        };
        assert_eq!(*truth, expected, "point {i}");
        assert!(
            normals[i].dot(&dir) < 0.0,
            "normal {i} faces away from the scanner"
        );
        assert!((normals[i] - hit.normal_in_scanner).norm() < 1e-9);
    }
}

#[test]
fn synth_depth_noise_outliers_and_dropout_follow_the_model() {
    let scene = die_scene(DamageCase::None);
    let scanner = ScannerModel::default();
    let (a, b) = (60.0, -20.0);
    let view = simulate_view(&scene, &scanner, a, b, 42).expect("view");
    let posed = PosedScene::new(&scene, a, b);
    let (mut sum, mut sum2, mut n, mut strays) = (0.0, 0.0, 0usize, 0usize);
    let mut outliers = 0usize;
    for (p, truth) in view.cloud_in_scanner.points.iter().zip(&view.truth) {
        let dir = p.coords.normalize();
        let hit = posed.cast(&dir, 2000.0);
        let residual = hit.map(|h| p.coords.norm() - h.t);
        match truth {
            PointTruth::Outlier => {
                outliers += 1;
                let r = residual.expect("an outlier's ray hits a surface").abs();
                assert!(
                    (2.0 - 1e-9..=30.0 + 1e-9).contains(&r),
                    "outlier offset {r}"
                );
            }
            _ => {
                let Some(hit) = hit else {
                    strays += 1;
                    continue;
                };
                // A noisy point near an edge can re-cast onto the other face.
                let r = p.coords.norm() - hit.t;
                if r.abs() > 5.0 {
                    strays += 1;
                    continue;
                }
                sum += r;
                sum2 += r * r;
                n += 1;
                let incidence = (-dir.dot(&hit.normal_in_scanner)).acos().to_degrees();
                assert!(incidence < 85.0 + 0.5, "a point at {incidence}° survived");
            }
        }
    }
    let total = view.truth.len();
    assert!(n > 50_000, "{n} points");
    assert!(strays * 1000 < total, "{strays} strays of {total}");
    let mean = sum / n as f64;
    let std = (sum2 / n as f64 - mean * mean).sqrt();
    assert!(mean.abs() < 0.01, "mean depth error {mean}");
    assert!((std - 0.3).abs() < 0.03, "depth std {std}");
    let fraction = outliers as f64 / total as f64;
    assert!(
        (0.004..=0.006).contains(&fraction),
        "outlier fraction {fraction}"
    );
}

#[test]
fn synth_grazing_faces_drop_out() {
    // With the die yawed 10° its -x face is seen at ~87° from its normal:
    // past the 85° limit, so only the noiseless model keeps it.
    let part = standard_case(PartKind::Die, DamageCase::None).expect("case");
    let mut scene = default_scene(part);
    scene.machine_from_nominal =
        scan::part_pose_on_plate(&scene.part, &scene.table, 10.0, 0.0, [0.0, 0.0]);
    let dropout_only = ScannerModel {
        depth_sigma_mm: 0.0,
        outlier_fraction: 0.0,
        ..ScannerModel::default()
    };
    let with_dropout = simulate_view(&scene, &dropout_only, 0.0, 0.0, 3).expect("view");
    let clean = simulate_view(&scene, &dropout_only.noiseless(), 0.0, 0.0, 3).expect("view");
    let nominal_from_scanner = scene.machine_from_nominal.inverse()
        * scene
            .table
            .home_from_scanner(&scene.machine_from_scanner, 0.0, 0.0);
    let count = |v: &SimView, face: &dyn Fn(&Point3) -> bool| {
        v.cloud_in_scanner
            .points
            .iter()
            .zip(&v.truth)
            .filter(|(p, t)| {
                matches!(t, PointTruth::Part { .. }) && face(&(nominal_from_scanner * *p))
            })
            .count()
    };
    let minus_x = |q: &Point3| q.x < -19.999 && q.y > -19.99 && q.z < 37.0;
    assert!(count(&clean, &minus_x) > 20, "{}", count(&clean, &minus_x));
    assert_eq!(count(&with_dropout, &minus_x), 0);
    // The -y face (55°) and the top (35°) are inside the 70° start: all kept.
    let front = |q: &Point3| q.y < -19.999 && q.z < 37.0;
    let top = |q: &Point3| q.z > 39.999;
    assert_eq!(count(&with_dropout, &top), count(&clean, &top));
    assert_eq!(count(&with_dropout, &front), count(&clean, &front));
    assert!(count(&clean, &front) > 1000);
}

#[test]
fn synth_merged_views_land_on_the_part_and_cover_every_face() {
    let scene = die_scene(DamageCase::None);
    let scanner = ScannerModel::default();
    let plan = default_scan_plan();
    let views = simulate_views(&scene, &scanner, &plan, 11).expect("views");
    assert_eq!(views.len(), plan.len());
    let nominal_from_machine = scene.machine_from_nominal.inverse();
    let mut faces = [0usize; 5]; // +x, -x, +y, -y, top
    let (mut n, mut close, mut sum) = (0usize, 0usize, 0.0);
    for view in &views {
        let home_from_scanner = scene.table.home_from_scanner(
            &scene.machine_from_scanner,
            view.alpha_deg,
            view.beta_deg,
        );
        for (p, truth) in view.cloud_in_scanner.points.iter().zip(&view.truth) {
            if !matches!(truth, PointTruth::Part { .. }) {
                continue;
            }
            let q = nominal_from_machine * (home_from_scanner * p);
            let d = scene.part.distance_to_nominal_surface(&q);
            n += 1;
            sum += d;
            if d < 1.0 {
                close += 1;
            }
            let h = 20.0 - 0.5;
            if q.z > 39.5 {
                faces[4] += 1;
            } else if q.z < 37.0 && q.z > 0.5 {
                if q.x > h {
                    faces[0] += 1;
                } else if q.x < -h {
                    faces[1] += 1;
                } else if q.y > h {
                    faces[2] += 1;
                } else if q.y < -h {
                    faces[3] += 1;
                }
            }
        }
    }
    assert!(n > 20_000, "{n} part points");
    assert!(close as f64 > 0.99 * n as f64, "{close} of {n} within 1 mm");
    assert!(sum / (n as f64) < 0.35, "mean distance {}", sum / n as f64);
    assert!(faces.iter().all(|&c| c > 500), "points per face {faces:?}");
}

#[test]
fn synth_views_are_deterministic_in_the_seed() {
    let scene = die_scene(DamageCase::One(DamageKind::Abrasion));
    let scanner = ScannerModel {
        columns: 200,
        rows: 150,
        ..ScannerModel::default()
    };
    let a = simulate_view(&scene, &scanner, 30.0, -20.0, 5).expect("view");
    let b = simulate_view(&scene, &scanner, 30.0, -20.0, 5).expect("view");
    let c = simulate_view(&scene, &scanner, 30.0, -20.0, 6).expect("view");
    assert_eq!(a.cloud_in_scanner, b.cloud_in_scanner);
    assert_eq!(a.truth, b.truth);
    assert_ne!(a.cloud_in_scanner, c.cloud_in_scanner);
    let cloud = &a.cloud_in_scanner;
    cloud.validate().expect("one attribute per point");
    let colors = cloud.colors.as_ref().expect("colours");
    let conf = cloud.confidence.as_ref().expect("confidence");
    for ((col, q), t) in colors.iter().zip(conf).zip(&a.truth) {
        assert!((0.0..=1.0).contains(q));
        match t {
            PointTruth::Part { .. } => assert!(col[0] > 180, "{col:?}"),
            PointTruth::Plate => assert!(col[0] < 60, "{col:?}"),
            PointTruth::Outlier => {}
        }
    }
}

#[test]
fn synth_refuses_bad_scanner_settings() {
    let scene = die_scene(DamageCase::None);
    for bad in [
        ScannerModel {
            depth_sigma_mm: -1.0,
            ..ScannerModel::default()
        },
        ScannerModel {
            columns: 0,
            ..ScannerModel::default()
        },
        ScannerModel {
            horizontal_fov_deg: f64::NAN,
            ..ScannerModel::default()
        },
        ScannerModel {
            outlier_fraction: 2.0,
            ..ScannerModel::default()
        },
    ] {
        assert!(matches!(
            simulate_view(&scene, &bad, 0.0, 0.0, 0),
            Err(SynthError::InvalidParameter { .. })
        ));
    }
    assert!(simulate_view(&scene, &ScannerModel::default(), f64::NAN, 0.0, 0).is_err());
}

#[test]
fn synth_scene_places_the_part_on_the_plate() {
    let scene = die_scene(DamageCase::None);
    let lowest = scene
        .part
        .nominal()
        .vertices
        .iter()
        .map(|v| (scene.machine_from_nominal * v).z)
        .fold(f64::INFINITY, f64::min);
    assert!(lowest.abs() < 1e-9);
    // A tilted pose still rests on the plate, tilted by the asked angle.
    let tilted = scan::part_pose_on_plate(&scene.part, &scene.table, 45.0, 10.0, [0.0, 0.0]);
    let up = tilted * Vector3::z();
    assert!((up.z.acos().to_degrees() - 10.0).abs() < 1e-9);
    let lowest = scene
        .part
        .nominal()
        .vertices
        .iter()
        .map(|v| (tilted * v).z)
        .fold(f64::INFINITY, f64::min);
    assert!(lowest.abs() < 1e-9);
    // The scanner is 500 mm from its target, 35° off vertical.
    let axis = scene.machine_from_scanner * Vector3::z();
    assert!(((-axis.z).acos().to_degrees() - 35.0).abs() < 1e-9);
}
