//! The repair strategy on generated ground truth (issue 4 bars): parts from
//! `synth` with damage of all four kinds, two sites, and a side-face defect
//! on a tall part. Damaged points are the truth (noiseless hits of rays from
//! several directions on the damaged surface), except in the one end-to-end
//! test, which scans, aligns and extracts first.
//!
//! Economy is measured against an ideal cut computed here, independently of
//! the library, on a fine grid: the exact union of the same tool's cones
//! (same floor, wall angle and margin) over every voxel of the true missing
//! volume, along the better of the plan's axis and the true outward normal;
//! and against the thesis's single convex envelope of the cones along the
//! machine z (§3.6.4).

use manifold_rust::linalg::Vec3;
use manifold_rust::manifold::Manifold;
use manifold_rust::types::MeshGL64;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::mesh::TriMesh;
use mend_geometry::pipeline::{scan_to_damage, RepairConfig};
use mend_geometry::registration::merge::{merge_views, MergeConfig, View};
use mend_geometry::strategy::{self, CutShape, RegionInput, RepairPlan, StrategyConfig};
use mend_geometry::synth::scan::part_pose_on_plate;
use mend_geometry::synth::{
    default_scan_plan, default_scene, place_damage_at, simulate_views, standard_case, Damage,
    DamageCase, DamageKind, DamagedPart, PartKind, ScannerModel, SiteHint,
};
use nalgebra::UnitQuaternion;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::{TriMesh as ParryMesh, TriMeshFlags};

/// Where the part sits on the table (F0): on the plate, yawed 28.6°.
fn pose() -> Isometry3 {
    Isometry3::new(Vector3::new(150.0, 150.0, 0.0), Vector3::new(0.0, 0.0, 0.5))
}

fn transformed(mesh: &TriMesh, iso: &Isometry3) -> TriMesh {
    TriMesh {
        vertices: mesh.vertices.iter().map(|p| iso * p).collect(),
        triangles: mesh.triangles.clone(),
    }
}

fn oriented_shape(mesh: &TriMesh) -> ParryMesh {
    ParryMesh::with_flags(
        mesh.vertices.clone(),
        mesh.triangles.clone(),
        TriMeshFlags::ORIENTED,
    )
    .expect("closed mesh")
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
    for d in damages {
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
                    if !hit.damaged {
                        continue;
                    }
                    // The damage whose removal boundary the hit is on.
                    let owner = (0..damages.len())
                        .min_by(|&x, &y| {
                            boundary(&damages[x], &hit.point)
                                .total_cmp(&boundary(&damages[y], &hit.point))
                        })
                        .unwrap_or(0);
                    per[owner].push(hit.point);
                }
            }
        }
    }
    per
}

fn boundary(d: &Damage, p: &Point3) -> f64 {
    d.solids
        .iter()
        .map(|s| s.boundary_distance(p))
        .fold(f64::INFINITY, f64::min)
}

/// Removed voxels (centres in F0) of `damage` on a `cell` grid in the frame
/// of `axis`, and the ideal cut's volume along `axis`: the union of the
/// tool's cones over those voxels, intersected with the nominal, by voxel
/// counting.
#[allow(clippy::too_many_arguments)]
fn ideal_cut(
    part: &DamagedPart,
    damage: &Damage,
    machine_from_nominal: &Isometry3,
    nominal_shape: &ParryMesh,
    nominal_machine: &TriMesh,
    axis: &Vector3,
    cut: &CutShape,
    cell: f64,
) -> (f64, Vec<Point3>) {
    let rotation = UnitQuaternion::rotation_between(&Vector3::z(), axis).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let machine_from_tool = Isometry3::from_parts(nalgebra::Translation3::identity(), rotation);
    let tool_from_machine = machine_from_tool.inverse();
    let nominal_from_machine = machine_from_nominal.inverse();
    // The damage's box in the tool frame.
    let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let mut hi = Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for s in &damage.solids {
        let b = s.bounding_box();
        for k in 0..8 {
            let c = Point3::new(
                if k & 1 == 0 { b.min.x } else { b.max.x },
                if k & 2 == 0 { b.min.y } else { b.max.y },
                if k & 4 == 0 { b.min.z } else { b.max.z },
            );
            let t = tool_from_machine * (machine_from_nominal * c);
            lo = lo.inf(&t);
            hi = hi.sup(&t);
        }
    }
    let index = |v: f64, o: f64| ((v - o) / cell).floor() as i64;
    let (nx, ny, nz) = (
        index(hi.x, lo.x) + 1,
        index(hi.y, lo.y) + 1,
        index(hi.z, lo.z) + 1,
    );
    let mut removed = Vec::new();
    let mut seeds: Vec<(f64, f64, f64)> = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            let (x, y) = (
                lo.x + (i as f64 + 0.5) * cell,
                lo.y + (j as f64 + 0.5) * cell,
            );
            let mut lowest: Option<f64> = None;
            for k in 0..nz {
                let z = lo.z + (k as f64 + 0.5) * cell;
                let m = machine_from_tool * Point3::new(x, y, z);
                let n = nominal_from_machine * m;
                if damage.solids.iter().any(|s| s.contains(&n)) && part.inside_nominal(&n) {
                    removed.push(m);
                    lowest.get_or_insert(z);
                }
            }
            if let Some(z) = lowest {
                seeds.push((x, y, z - cut.margin_mm));
            }
        }
    }
    let cap = nominal_machine
        .vertices
        .iter()
        .map(|p| (tool_from_machine * p).z)
        .fold(f64::NEG_INFINITY, f64::max);
    let slope = cut.slope();
    let r = cut.floor_radius_mm;
    let reach = seeds
        .iter()
        .map(|s| r + (cap - s.2).max(0.0) / slope)
        .fold(0.0, f64::max);
    let (sx0, sx1) = seeds
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, s| {
            (a.0.min(s.0), a.1.max(s.0))
        });
    let (sy0, sy1) = seeds
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, s| {
            (a.0.min(s.1), a.1.max(s.1))
        });
    let mut volume = 0.0;
    let mut x = sx0 - reach;
    while x <= sx1 + reach {
        let mut y = sy0 - reach;
        while y <= sy1 + reach {
            let floor = seeds
                .iter()
                .map(|s| {
                    s.2 + (((x - s.0).powi(2) + (y - s.1).powi(2)).sqrt() - r).max(0.0) * slope
                })
                .fold(f64::INFINITY, f64::min);
            let mut z = floor + cell * 0.5;
            while z < cap {
                let m = machine_from_tool * Point3::new(x, y, z);
                if nominal_shape.contains_local_point(&m) {
                    volume += cell * cell * cell;
                }
                z += cell;
            }
            y += cell;
        }
        x += cell;
    }
    (volume, removed)
}

fn manifold_of(mesh: &TriMesh) -> Manifold {
    let gl = MeshGL64 {
        num_prop: 3,
        vert_properties: mesh.vertices.iter().flat_map(|p| [p.x, p.y, p.z]).collect(),
        tri_verts: mesh
            .triangles
            .iter()
            .flat_map(|t| t.map(u64::from))
            .collect(),
        ..MeshGL64::default()
    };
    Manifold::from_mesh_gl64(&gl)
}

/// The thesis's envelope (§3.6.4): one convex hull of the tool's truncated
/// cones (flat floor of the mill's radius, walls at exactly the wall angle)
/// over every damaged point, along the machine z; its volume in the nominal.
/// The cones are 48-gons inscribed in their circles, so this is a hair
/// (≤ 0.2 % in radius) smaller than the thesis's envelope.
fn thesis_envelope_volume(points: &[Point3], nominal_machine: &TriMesh, cut: &CutShape) -> f64 {
    let slope = cut.slope();
    let cap = nominal_machine
        .vertices
        .iter()
        .map(|p| p.z)
        .fold(f64::NEG_INFINITY, f64::max)
        + 1.0;
    let seeds: Vec<Vec3> = points
        .iter()
        .map(|p| Vec3::new(p.x, p.y, p.z - cut.margin_mm))
        .collect();
    // conv(∪ (p + K)) = conv(P) ⊕ K: only the hull's vertices need cones.
    let hull = Manifold::hull(&seeds).get_mesh_gl64(-1);
    let mut cone_points = Vec::new();
    for v in hull.vert_properties.chunks_exact(3) {
        let top = cut.floor_radius_mm + (cap - v[2]).max(0.0) / slope;
        for k in 0..48 {
            let a = std::f64::consts::TAU * k as f64 / 48.0;
            let (c, s) = (a.cos(), a.sin());
            cone_points.push(Vec3::new(
                v[0] + c * cut.floor_radius_mm,
                v[1] + s * cut.floor_radius_mm,
                v[2],
            ));
            cone_points.push(Vec3::new(v[0] + c * top, v[1] + s * top, cap));
        }
    }
    manifold_of(nominal_machine)
        .intersection(&Manifold::hull(&cone_points))
        .volume()
}

struct Outcome {
    plan: RepairPlan,
    deposit_mm3: f64,
}

/// Plans `part` placed at `pose()` from its truth points and checks every bar.
/// `economy`: also hold the plan to the ideal cut and the thesis envelope
/// (not for a plan whose orientations are restricted on purpose).
fn check_case(name: &str, part: &DamagedPart, config: &StrategyConfig, economy: bool) -> Outcome {
    let machine_from_nominal = pose();
    let nominal_machine = transformed(part.nominal(), &machine_from_nominal);
    let truth = truth_points(part);
    let regions: Vec<RegionInput> = truth
        .iter()
        .enumerate()
        .map(|(k, pts)| RegionInput {
            id: k as u32,
            points_in_machine: pts.iter().map(|p| machine_from_nominal * p).collect(),
            mean_outward_normal: machine_from_nominal.rotation * part.damages()[k].normal,
        })
        .collect();
    for r in &regions {
        assert!(
            r.points_in_machine.len() > 100,
            "{name}: too few truth points"
        );
    }
    let plan = strategy::plan(&nominal_machine, &regions, config).expect("plan");
    let cut = plan.cut;

    // Coverage, reach, walls.
    for r in &plan.regions {
        let c = &r.checks;
        assert_eq!(
            c.points_in_envelope, c.points,
            "{name} region {}: coverage {c:?}",
            r.id
        );
        assert!(
            c.points_in_deposit as f64 >= 0.99 * c.points as f64,
            "{name} region {}: {c:?}",
            r.id
        );
        assert!(c.reach_samples > 20, "{name}: {c:?}");
        assert_eq!(c.shadowed, 0, "{name} region {}: {c:?}", r.id);
        assert_eq!(c.undercut_faces, 0, "{name}: {c:?}");
        assert!(c.min_wall_deg >= cut.torch_wall_deg - 1e-6, "{name}: {c:?}");
        assert!(c.ok, "{name}: {c:?}");
        assert!((r.access_axis.norm() - 1.0).abs() < 1e-9);
        assert!(r.deposit.topology().is_watertight(), "{name}");
    }
    // Volumes: balance, closure.
    let v = plan.volumes;
    assert!(
        plan.checks.volume_balance_error <= 1e-4,
        "{name}: {:?}",
        plan.checks
    );
    let measured = plan.prepared.signed_volume() + plan.deposit.signed_volume();
    assert!(
        (measured - part.nominal().signed_volume()).abs() <= 1e-4 * v.nominal_mm3,
        "{name}: meshes hold {measured} mm³ of {}",
        v.nominal_mm3
    );
    assert!(plan.prepared.topology().is_watertight(), "{name}");
    assert!(plan.deposit.topology().is_watertight(), "{name}");
    assert!(plan.checks.all_ok, "{name}: {:?}", plan.checks);
    let per_region: f64 = plan.regions.iter().map(|r| r.removed_mm3).sum();
    assert!(
        (per_region - v.deposit_mm3).abs() <= 1e-3 * v.deposit_mm3.max(1.0),
        "{name}"
    );

    // Economy against the ideal cut and the thesis envelope; and the true
    // missing volume must be inside the deposit.
    let nominal_shape = oriented_shape(&nominal_machine);
    let deposit_shape = oriented_shape(&plan.deposit);
    let mut ideal_total = 0.0;
    let mut removed_voxels = Vec::new();
    for (k, d) in part.damages().iter().enumerate() {
        let region = plan
            .regions
            .iter()
            .find(|r| r.merged_ids.contains(&(k as u32)))
            .expect("every region planned");
        let mut axes = vec![region.access_axis];
        let normal = machine_from_nominal.rotation * d.normal;
        if normal.z >= -1e-9 {
            axes.push(normal);
        }
        let mut best = f64::INFINITY;
        for axis in &axes {
            let (volume, voxels) = ideal_cut(
                part,
                d,
                &machine_from_nominal,
                &nominal_shape,
                &nominal_machine,
                axis,
                &cut,
                0.2,
            );
            best = best.min(volume);
            if axis == &axes[0] {
                removed_voxels.extend(voxels);
            }
        }
        ideal_total += best;
    }
    let missing = part.missing_volume_mm3(0.1).expect("missing volume");
    let inside = removed_voxels
        .iter()
        .filter(|p| deposit_shape.contains_local_point(p))
        .count();
    let captured = inside as f64 / removed_voxels.len().max(1) as f64;
    let all_points: Vec<Point3> = truth
        .iter()
        .flatten()
        .map(|p| machine_from_nominal * p)
        .collect();
    // The thesis's method with the same tool: exact θ cones.
    let thesis_exact = thesis_envelope_volume(&all_points, &nominal_machine, &cut);
    println!(
        "{name}: A = {:.1} mm³, missing {:.1} mm³, A/missing = {:.2}, ideal cut {:.1} mm³ (A/ideal {:.2}), \
         thesis convex envelope with exact {:.0}° cones {:.1} mm³ (A/thesis {:.3}), \
         missing volume inside A {:.1}%, steepest cut face {:.6}° from the axis, table {:?}",
        v.deposit_mm3,
        missing,
        v.deposit_mm3 / missing,
        ideal_total,
        v.deposit_mm3 / ideal_total,
        cut.wall_deg,
        thesis_exact,
        v.deposit_mm3 / thesis_exact,
        captured * 100.0,
        plan.regions
            .iter()
            .map(|r| r.checks.min_wall_deg)
            .fold(90.0, f64::min),
        plan.regions
            .iter()
            .map(|r| (r.id, r.a_deg.round(), r.b_deg.round()))
            .collect::<Vec<_>>()
    );
    assert!(
        captured >= 0.99,
        "{name}: only {:.2}% of the missing volume is in A",
        captured * 100.0
    );
    assert!(
        v.deposit_mm3 >= missing * 0.99,
        "{name}: A smaller than the missing volume"
    );
    if !economy {
        return Outcome {
            deposit_mm3: v.deposit_mm3,
            plan,
        };
    }
    assert!(
        v.deposit_mm3 <= 1.5 * ideal_total,
        "{name}: A = {} mm³ > 1.5 × ideal {ideal_total}",
        v.deposit_mm3
    );
    assert!(
        v.deposit_mm3 <= thesis_exact * (1.0 + 1e-6),
        "{name}: A = {} mm³ > thesis envelope {thesis_exact} (exact {}° cones)",
        v.deposit_mm3,
        cut.wall_deg
    );
    Outcome {
        deposit_mm3: v.deposit_mm3,
        plan,
    }
}

#[test]
fn cavity_on_the_top_face() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity)).expect("case");
    let out = check_case("die cavity", &part, &StrategyConfig::default(), true);
    // A top-face cavity is cut from above.
    let axis = out.plan.regions[0].access_axis;
    assert!(axis.angle(&Vector3::z()) < 21f64.to_radians(), "{axis}");
}

#[test]
fn abrasion_on_a_side_face() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Abrasion)).expect("case");
    check_case("die abrasion", &part, &StrategyConfig::default(), true);
}

#[test]
fn attrition_of_a_top_edge() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Attrition)).expect("case");
    check_case("die attrition", &part, &StrategyConfig::default(), true);
}

#[test]
fn fracture_of_a_side_edge() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Fracture)).expect("case");
    check_case("die fracture", &part, &StrategyConfig::default(), true);
}

#[test]
fn two_sites_get_two_cuts() {
    let part = standard_case(PartKind::Die, DamageCase::TwoSites).expect("case");
    let out = check_case("die two sites", &part, &StrategyConfig::default(), true);
    assert_eq!(out.plan.regions.len(), 2, "two separate cuts");
    let (a, b) = (&out.plan.regions[0], &out.plan.regions[1]);
    assert!(a.access_axis.angle(&b.access_axis) > 20f64.to_radians());
}

#[test]
fn a_side_face_defect_on_a_tall_part_is_cut_from_the_side() {
    let nominal = PartKind::Bracket.nominal();
    let site = PartKind::Bracket.site(SiteHint::SideFace);
    let damage = place_damage_at(&nominal, DamageKind::Cavity, &site, 4.0).expect("damage");
    let part = DamagedPart::new(nominal, vec![damage]).expect("part");
    let table = check_case(
        "bracket side cavity, table",
        &part,
        &StrategyConfig::default(),
        true,
    );
    let vertical_only = StrategyConfig {
        pitch_min_deg: 0.0,
        pitch_max_deg: 0.0,
        ..StrategyConfig::default()
    };
    let vertical = check_case(
        "bracket side cavity, vertical access",
        &part,
        &vertical_only,
        false,
    );
    println!(
        "side-face cavity: table {:.1} mm³ vs vertical {:.1} mm³ ({:.3})",
        table.deposit_mm3,
        vertical.deposit_mm3,
        table.deposit_mm3 / vertical.deposit_mm3
    );
    assert!(table.deposit_mm3 <= vertical.deposit_mm3 / 5.0);
    let r = &table.plan.regions[0];
    let normal = pose().rotation * site.normal;
    assert!(
        r.access_axis.angle(&normal) < 21f64.to_radians(),
        "{}",
        r.access_axis
    );
    assert!(
        r.b_deg.abs() > 60.0,
        "pitched: {r:?}",
        r = (r.a_deg, r.b_deg)
    );
}

#[test]
fn scanned_damage_end_to_end() {
    let damaged = standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity)).expect("case");
    let mut scene = default_scene(damaged);
    scene.machine_from_nominal =
        part_pose_on_plate(&scene.part, &scene.table, 25.0, 0.0, [4.0, -3.0]);
    let sims = simulate_views(&scene, &ScannerModel::default(), &default_scan_plan(), 11)
        .expect("simulate");
    let views: Vec<View> = sims
        .into_iter()
        .map(mend_geometry::synth::SimView::into_view)
        .collect();
    let merged = merge_views(
        &views,
        &scene.table,
        &scene.machine_from_scanner,
        &MergeConfig::default(),
    );
    let nominal = scene.part.nominal().clone();
    let result = scan_to_damage(
        &nominal,
        &merged.cloud,
        &RepairConfig::default(),
        &mut |_| {},
    )
    .expect("pipeline");
    let regions = strategy::regions_from_damage(&result.clean_scan, &result.damage);
    assert!(!regions.is_empty(), "the pipeline found the cavity");
    let nominal_machine = transformed(&nominal, &result.alignment.machine_from_nominal);
    let config = StrategyConfig {
        table: scene.table,
        ..StrategyConfig::default()
    };
    let plan = strategy::plan(&nominal_machine, &regions, &config).expect("plan");
    for r in &plan.regions {
        assert_eq!(
            r.checks.points_in_envelope, r.checks.points,
            "{:?}",
            r.checks
        );
        assert_eq!(r.checks.shadowed, 0);
    }
    assert!(plan.checks.all_ok, "{:?}", plan.checks);
    // The true missing volume (true pose) is inside the deposit.
    let truth_nominal = transformed(&nominal, &scene.machine_from_nominal);
    let shape = oriented_shape(&truth_nominal);
    let deposit = oriented_shape(&plan.deposit);
    let d = &scene.part.damages()[0];
    let (_, voxels) = ideal_cut(
        &scene.part,
        d,
        &scene.machine_from_nominal,
        &shape,
        &truth_nominal,
        &(scene.machine_from_nominal.rotation * d.normal),
        &plan.cut,
        0.2,
    );
    let inside = voxels
        .iter()
        .filter(|p| deposit.contains_local_point(p))
        .count();
    let captured = inside as f64 / voxels.len().max(1) as f64;
    let missing = scene.part.missing_volume_mm3(0.1).expect("missing");
    println!(
        "end to end: {} regions, A = {:.1} mm³, missing {:.1} mm³, A/missing {:.2}, missing inside A {:.1}%",
        plan.regions.len(),
        plan.volumes.deposit_mm3,
        missing,
        plan.volumes.deposit_mm3 / missing,
        captured * 100.0
    );
    // The rim of the cavity is below the scan's depth threshold: a few % escape.
    assert!(captured >= 0.93, "{captured}");
}
