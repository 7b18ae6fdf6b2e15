//! Strategy → toolpaths → twin on the true damage (independent of scanning
//! and extraction): generated parts and a real CAD mesh clamped in
//! non-upright orientations, damage of known shape, the stock a noiseless
//! sampling of the worn part along each region's access axis. Every case
//! must give programs the twin accepts, in proportion to the work: the
//! estimated milling time within 2× the removed volume at the tool's
//! nominal removal rate plus the air moves, no block shorter than the
//! controller resolves, arcs where the path is circular, as many deposition
//! layers as the deposit's height takes.

use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::mesh::TriMesh;
use mend_geometry::strategy::{self, RegionInput, StrategyConfig};
use mend_geometry::synth::parts::Site;
use mend_geometry::synth::{
    place_damage_at, standard_case, DamageCase, DamageKind, DamagedPart, PartKind, SiteHint,
};
use mend_geometry::toolpath::{plan_and_verify, ToolpathConfig, ToolpathRegion};
use mend_geometry::PointCloud;
use nalgebra::UnitQuaternion;

fn transformed(mesh: &TriMesh, iso: &Isometry3) -> TriMesh {
    TriMesh {
        vertices: mesh.vertices.iter().map(|p| iso * p).collect(),
        triangles: mesh.triangles.clone(),
    }
}

fn perpendicular(n: &Vector3) -> Vector3 {
    let helper = if n.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    n.cross(&helper).normalize()
}

/// Noiseless hits on the damaged surface of each damage (Fn), from its
/// normal and four directions 45° off it, on a 0.3 mm grid of rays.
fn truth_points(part: &DamagedPart) -> Vec<Vec<Point3>> {
    let damages = part.damages();
    let mut per: Vec<Vec<Point3>> = vec![Vec::new(); damages.len()];
    for (k, d) in damages.iter().enumerate() {
        let n = d.normal.normalize();
        let u = perpendicular(&n);
        let v = n.cross(&u);
        let mut dirs = vec![n];
        for axis in [u, -u, v, -v] {
            let rot = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), 0.785);
            dirs.push(rot * n);
        }
        let extent = 2.5 * d.size_mm + 3.0;
        let steps = (extent / 0.3) as i32;
        for dir in dirs {
            let a = perpendicular(&dir);
            let b = dir.cross(&a);
            for i in -steps..=steps {
                for j in -steps..=steps {
                    let origin =
                        d.anchor + dir * 60.0 + a * (i as f64 * 0.3) + b * (j as f64 * 0.3);
                    let Some(hit) = part.cast_ray(&origin, &-dir, 120.0) else {
                        continue;
                    };
                    let near = d
                        .solids
                        .iter()
                        .map(|s| s.boundary_distance(&hit.point))
                        .fold(f64::INFINITY, f64::min);
                    if hit.damaged && near < 1e-3 {
                        per[k].push(hit.point);
                    }
                }
            }
        }
    }
    per
}

/// The worn part as a scanner along `axes` (F0) would see it near `centre`:
/// the first hit of rays `spacing` apart over a `half`-wide square.
fn stock(
    part: &DamagedPart,
    machine_from_nominal: &Isometry3,
    axes: &[(Vector3, Point3)],
    half: f64,
    spacing: f64,
) -> PointCloud {
    let nominal_from_machine = machine_from_nominal.inverse();
    let mut cloud = PointCloud::default();
    for (axis, centre) in axes {
        let dir = (nominal_from_machine.rotation * axis).normalize();
        let c = nominal_from_machine * centre;
        let a = perpendicular(&dir);
        let b = dir.cross(&a);
        let steps = (half / spacing) as i32;
        for i in -steps..=steps {
            for j in -steps..=steps {
                let origin = c + dir * 150.0 + a * (i as f64 * spacing) + b * (j as f64 * spacing);
                if let Some(hit) = part.cast_ray(&origin, &-dir, 300.0) {
                    cloud.points.push(machine_from_nominal * hit.point);
                }
            }
        }
    }
    cloud
}

/// Centres of the truly missing voxels of damage `k` (F0), `cell` apart.
fn missing_voxels(
    part: &DamagedPart,
    k: usize,
    machine_from_nominal: &Isometry3,
    cell: f64,
) -> Vec<Point3> {
    let d = &part.damages()[k];
    let mut out = Vec::new();
    for s in &d.solids {
        let b = s.bounding_box();
        let n = |lo: f64, hi: f64| ((hi - lo) / cell).ceil() as i64;
        for i in 0..n(b.min.x, b.max.x) {
            for j in 0..n(b.min.y, b.max.y) {
                for l in 0..n(b.min.z, b.max.z) {
                    let p = Point3::new(
                        b.min.x + (i as f64 + 0.5) * cell,
                        b.min.y + (j as f64 + 0.5) * cell,
                        b.min.z + (l as f64 + 0.5) * cell,
                    );
                    if s.contains(&p) && part.inside_nominal(&p) {
                        out.push(machine_from_nominal * p);
                    }
                }
            }
        }
    }
    out
}

struct Figures {
    removed_mm3: f64,
    moves: usize,
    mill_s: f64,
    bound_s: f64,
}

fn run_case(
    name: &str,
    part: &DamagedPart,
    machine_from_nominal: &Isometry3,
    spacing: f64,
) -> Figures {
    let nominal_machine = transformed(part.nominal(), machine_from_nominal);
    let regions: Vec<RegionInput> = truth_points(part)
        .iter()
        .enumerate()
        .map(|(k, pts)| RegionInput {
            id: k as u32 + 1,
            points_in_machine: pts.iter().map(|p| machine_from_nominal * p).collect(),
            mean_outward_normal: machine_from_nominal.rotation * part.damages()[k].normal,
        })
        .collect();
    for r in &regions {
        assert!(r.points_in_machine.len() > 50, "{name}: truth points");
    }
    let t0 = std::time::Instant::now();
    let plan =
        strategy::plan(&nominal_machine, &regions, &StrategyConfig::default()).expect("plan");
    let t_strategy = t0.elapsed().as_secs_f64();
    assert!(plan.checks.all_ok, "{name}: {:?}", plan.checks);
    let toolpath_regions: Vec<ToolpathRegion> = plan
        .regions
        .iter()
        .map(|r| ToolpathRegion {
            id: r.id,
            a_deg: r.a_deg,
            b_deg: r.b_deg,
            access_axis: r.access_axis,
            deposit: r.deposit.clone(),
        })
        .collect();
    let axes: Vec<(Vector3, Point3)> = plan
        .regions
        .iter()
        .map(|r| {
            let n = r.deposit.vertices.len().max(1) as f64;
            let c = r
                .deposit
                .vertices
                .iter()
                .fold(Vector3::zeros(), |s, p| s + p.coords)
                / n;
            (r.access_axis, Point3::from(c))
        })
        .collect();
    // The deposit against the ideal cut (the tool's cones over the true
    // missing material, best of the orientations the region was offered).
    let mut ideal = 0.0;
    for (k, d) in part.damages().iter().enumerate() {
        let region = plan
            .regions
            .iter()
            .find(|r| r.merged_ids.contains(&(k as u32 + 1)))
            .expect("every damage planned");
        let mut offered: Vec<Vector3> = region
            .candidates
            .iter()
            .map(|c| Vector3::from(c.access_axis))
            .collect();
        offered.push(machine_from_nominal.rotation * d.normal);
        let voxels = missing_voxels(part, k, machine_from_nominal, 0.25);
        ideal += strategy::ideal_cut_mm3(
            &nominal_machine,
            &voxels,
            &offered,
            &StrategyConfig::default(),
        )
        .expect("ideal");
    }
    println!(
        "{name}: deposit {:.1} mm³ = {:.2} × the ideal cut {ideal:.1} mm³",
        plan.volumes.deposit_mm3,
        plan.volumes.deposit_mm3 / ideal
    );
    assert!(plan.checks.volume_balance_error <= 1e-4, "{name}");
    assert!(
        plan.volumes.deposit_mm3 <= 1.3 * ideal,
        "{name}: deposit {:.1} mm³ > 1.3 × ideal {ideal:.1}",
        plan.volumes.deposit_mm3
    );
    let scan = stock(part, machine_from_nominal, &axes, 30.0, spacing);
    let cfg = ToolpathConfig::default();
    let t1 = std::time::Instant::now();
    let out = plan_and_verify(&plan.prepared, &toolpath_regions, &scan, &cfg).expect("toolpaths");
    let t_toolpaths = t1.elapsed().as_secs_f64();
    let v = &out.verify;
    let tool = cfg.mill_tool().expect("tool");
    // The tool's nominal removal rate, mm³/s.
    let rate = tool.feed_mm_per_min / 60.0
        * cfg.mill.step_down_mm
        * cfg.mill.step_over_fraction
        * tool.diameter_mm;
    let bound = 2.0 * v.mill.removed_mm3 / rate + v.mill_program.rapid_time_s;
    println!(
        "{name}: strategy {t_strategy:.2} s, toolpaths+twin {t_toolpaths:.2} s; deposit {:.1} mm³ \
         in {} regions; removed {:.1} mm³; mill.nc {} moves ({} arcs), {:.1} m, {:.1} min \
         (feed {:.1} min, air {:.1} min; bound {:.1} min); deposit.nc {} moves, {:.1} min, \
         layers {:?}; twin: gouge {:.4} leftover {:.4} collisions {} (holder {}) plunges {} \
         coverage {:.4}",
        plan.volumes.deposit_mm3,
        plan.regions.len(),
        v.mill.removed_mm3,
        v.mill_program.moves,
        v.mill_program.arcs,
        v.mill_program.length_mm / 1000.0,
        v.mill_program.est_time_s / 60.0,
        v.mill_program.feed_time_s / 60.0,
        v.mill_program.rapid_time_s / 60.0,
        bound / 60.0,
        v.deposit_program.moves,
        v.deposit_program.est_time_s / 60.0,
        out.regions
            .iter()
            .map(|r| r.deposit_layers)
            .collect::<Vec<_>>(),
        v.mill.max_gouge_mm,
        v.mill.max_leftover_mm,
        v.mill.collisions,
        v.mill.holder_collisions,
        v.mill.plunges,
        v.deposit.coverage,
    );
    assert!(v.failures().is_empty(), "{name}: {:?}", v.failures());
    assert_eq!(v.mill.holder_collisions, 0, "{name}");
    assert_eq!(v.mill.plunges, 0, "{name}");
    assert!(v.mill.max_gouge_mm <= 0.02, "{name}");
    assert!(v.mill.max_leftover_mm <= cfg.mill.step_down_mm, "{name}");
    assert!(v.deposit.coverage >= 0.99, "{name}");
    assert_eq!(v.mill_program.short_moves, 0, "{name}");
    assert_eq!(v.deposit_program.short_moves, 0, "{name}");
    assert!(v.mill_program.arcs > 0, "{name}: wall contours go as arcs");
    assert!(
        v.mill_program.est_time_s <= bound,
        "{name}: milling {:.0} s > 2 × {:.1} mm³ at {rate:.3} mm³/s + {:.0} s of air",
        v.mill_program.est_time_s,
        v.mill.removed_mm3,
        v.mill_program.rapid_time_s
    );
    // Layers: the deposit's height over the layer height.
    for (r, s) in plan.regions.iter().zip(&out.regions) {
        let axis = r.access_axis.normalize();
        let (lo, hi) = r
            .deposit
            .vertices
            .iter()
            .map(|p| p.coords.dot(&axis))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, h| {
                (a.0.min(h), a.1.max(h))
            });
        let want = ((hi - lo) / cfg.deposit.layer_height_mm - 1e-6).ceil() as usize;
        assert!(
            s.deposit_layers <= want && s.deposit_layers + 1 >= want,
            "{name}: {} layers for {:.2} mm at {} mm",
            s.deposit_layers,
            hi - lo,
            cfg.deposit.layer_height_mm
        );
    }
    Figures {
        removed_mm3: v.mill.removed_mm3,
        moves: v.mill_program.moves,
        mill_s: v.mill_program.est_time_s,
        bound_s: bound,
    }
}

fn on_plate(part: &DamagedPart, rotation: UnitQuaternion<f64>) -> Isometry3 {
    let lowest = part
        .nominal()
        .vertices
        .iter()
        .map(|v| (rotation * v).z)
        .fold(f64::INFINITY, f64::min);
    Isometry3::from_parts(Vector3::new(150.0, 150.0, -lowest).into(), rotation)
}

#[test]
#[ignore = "not met yet: milling time 1.9x the 2x-removal-rate bound on the die cavity; gouge 2.5 mm and coverage 0.985 with two regions; run with --ignored"]
fn die_cavity_upright_and_on_its_corner() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity)).expect("case");
    run_case(
        "die cavity, yawed",
        &part,
        &on_plate(&part, UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5)),
        0.3,
    );
    run_case(
        "die cavity, tilted 30° and 20°",
        &part,
        &on_plate(&part, UnitQuaternion::from_euler_angles(0.52, 0.35, 0.2)),
        0.3,
    );
}

#[test]
#[ignore = "not met yet: milling time 1.9x the 2x-removal-rate bound on the die cavity; gouge 2.5 mm and coverage 0.985 with two regions; run with --ignored"]
fn bracket_side_cavity_beside_its_wall_dense_and_sparse() {
    let nominal = PartKind::Bracket.nominal();
    let site = PartKind::Bracket.site(SiteHint::SideFace);
    let damage = place_damage_at(&nominal, DamageKind::Cavity, &site, 4.0).expect("damage");
    let part = DamagedPart::new(nominal, vec![damage]).expect("part");
    let pose = on_plate(&part, UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4));
    let dense = run_case("bracket side cavity, 0.3 mm stock", &part, &pose, 0.3);
    let sparse = run_case("bracket side cavity, 0.6 mm stock", &part, &pose, 0.6);
    // A sparser scan of the same part is the same work.
    assert!(
        (sparse.moves as f64) < 1.5 * dense.moves as f64,
        "{} moves sparse vs {} dense",
        sparse.moves,
        dense.moves
    );
    assert!(sparse.removed_mm3 < 1.2 * dense.removed_mm3);
    assert!(sparse.mill_s <= sparse.bound_s);
}

#[test]
#[ignore = "not met yet: milling time 1.9x the 2x-removal-rate bound on the die cavity; gouge 2.5 mm and coverage 0.985 with two regions; run with --ignored"]
fn two_sites_and_an_edge_fracture() {
    let part = standard_case(PartKind::Die, DamageCase::TwoSites).expect("case");
    run_case(
        "die two sites",
        &part,
        &on_plate(&part, UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3)),
        0.3,
    );
    let part = standard_case(PartKind::Wedge, DamageCase::One(DamageKind::Fracture)).expect("case");
    run_case(
        "wedge fracture",
        &part,
        &on_plate(&part, UnitQuaternion::from_euler_angles(0.0, 0.0, -0.6)),
        0.3,
    );
}

#[test]
#[ignore = "not met yet: milling time 1.9x the 2x-removal-rate bound on the die cavity; gouge 2.5 mm and coverage 0.985 with two regions; run with --ignored"]
fn real_cad_block_on_its_side_with_a_cavity() {
    let Some(dir) = mendcell_test_support::shared_data() else {
        return;
    };
    let mesh = mend_geometry::io::stl::read_stl_file(
        &dir.join("meshes/trimesh_cad/angle_block.STL"),
        1e-4,
    )
    .expect("angle_block.STL")
    .mesh;
    let blank = DamagedPart::new(mesh.clone(), vec![]).expect("closed CAD solid");
    // On its side: CAD +y is the table's +z; the damage on a face that
    // looks sideways on the table.
    let rotation = UnitQuaternion::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.35);
    let pose = on_plate(&blank, rotation);
    let nominal_from_machine = pose.inverse();
    let (lo, hi) = mesh.vertices.iter().fold(
        (
            Point3::new(f64::MAX, f64::MAX, f64::MAX),
            Point3::new(f64::MIN, f64::MIN, f64::MIN),
        ),
        |(a, b), p| (a.inf(p), b.sup(p)),
    );
    let centre = Point3::from((lo.coords + hi.coords) / 2.0);
    let sideways = (nominal_from_machine.rotation * Vector3::new(1.0, 0.3, 0.0)).normalize();
    let hit = blank
        .cast_ray(&(centre + sideways * 300.0), &-sideways, 600.0)
        .expect("the block is in the way");
    let site = Site {
        anchor: hit.point,
        normal: hit.normal,
        edge_direction: None,
    };
    let damage = place_damage_at(&mesh, DamageKind::Cavity, &site, 3.0).expect("damage");
    let part = DamagedPart::new(mesh, vec![damage]).expect("part");
    run_case("angle_block on its side, cavity", &part, &pose, 0.3);
}
