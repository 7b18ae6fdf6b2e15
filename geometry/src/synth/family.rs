//! A seeded family of scan-to-damage cases on parts the pipeline was not
//! tuned on: any part (the synthetic shapes or real meshes the caller
//! loaded), damage of the four kinds of the thesis (attrition, abrasion,
//! cavity, fracture) at one to three sites anywhere the scanner can see
//! (top, side and inclined faces, convex edges, corners, thin walls, beside
//! tall walls), 0.5–5 mm deep, the part clamped in any orientation (upright,
//! on a side, upside down; any yaw; tilted up to 10° on shims), depth noise
//! σ 0.2–0.5 mm, and 1032 × 772 or 2064 × 1544 frames. Each case carries its
//! truth: the damaged part, the removal solids, the true missing volume, the
//! true `machine_from_nominal`, which nominal surface points are damaged,
//! and whether the part is symmetric (then any equivalent pose is right).
//!
//! # How to use
//!
//! ```no_run
//! use mend_geometry::synth::family::{builtin_parts, family_case, FamilyPart};
//! use mend_geometry::pipeline::{scan_to_damage, RepairConfig};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // Real meshes are read by the caller (geometry does no file I/O here),
//! // e.g. with `io::read_any_file`, and passed in as closed solids:
//! let mut parts = builtin_parts();
//! # let nut_mesh = parts[0].mesh.clone();
//! parts.push(FamilyPart::new("nut", nut_mesh, true)?);
//! for index in 0..8 {
//!     let case = family_case(7, index, &parts)?;
//!     let scan = case.merged_scan()?; // simulated views, merged in F0
//!     let result = scan_to_damage(case.nominal(), &scan.cloud, &RepairConfig::default(), &mut |_| {})?;
//!     let score = case.score(&scan, &result);
//!     println!("{} {:?} missed bars: {:?}", case.name, score, score.missed_bars());
//! }
//! # Ok(()) }
//! ```
//!
//! The same `(seed, index, parts)` always gives the same case, bytes and
//! all. `case.machine_from_nominal()` is the true pose; `case.sites` the
//! damage with its kind, place and depth; `case.missing_volume_mm3` the true
//! volume of removed material; `case.nominal_point_damaged(p)` tells whether
//! a nominal surface point (Fn) is gone.

use std::collections::HashMap;

use nalgebra::{Unit, UnitQuaternion};
use parry3d_f64::query::{Ray, RayCast};
use parry3d_f64::shape::TriMesh as ParryMesh;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::damage::{Damage, DamageKind, DamagedPart, RemovalSolid};
use super::parts::PartKind;
use super::scan::{mix, scanner_looking_at, PosedScene, ScanScene, ScannerModel};
use super::{simulate_views, PointTruth, SynthError};
use crate::cloud::sampling::sample_uniform;
use crate::cloud::PointCloud;
use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;
use crate::pipeline::ScanToDamage;
use crate::registration::merge::{merge_views, MergeConfig, View};

/// A part the family may draw: a closed, outward-oriented mesh in its own
/// CAD frame (mm), and whether it looks the same under some rotation
/// (revolved, n-fold), in which case any equivalent pose counts as right.
#[derive(Debug, Clone)]
pub struct FamilyPart {
    pub name: String,
    pub mesh: TriMesh,
    pub symmetric: bool,
}

impl FamilyPart {
    /// Refuses a mesh that is not a closed solid or does not fit the plate.
    pub fn new(name: &str, mesh: TriMesh, symmetric: bool) -> Result<FamilyPart, SynthError> {
        // Building a DamagedPart checks closedness and orientation.
        let part = DamagedPart::new(mesh, vec![])?;
        let size = part
            .nominal()
            .bounding_box()
            .map(|b| (b.max - b.min).max())
            .unwrap_or(0.0);
        if !(5.0..=160.0).contains(&size) {
            return Err(SynthError::InvalidParameter {
                name: "family part size_mm",
                value: size,
                expected: "a part 5–160 mm across (scale the mesh to mm first)",
            });
        }
        Ok(FamilyPart {
            name: name.to_string(),
            mesh: part.nominal().clone(),
            symmetric,
        })
    }
}

/// Makes a real mesh (already in mm or in any unit) into a family part:
/// small holes closed by a fan about each hole's centroid (scans and
/// reconstructions such as the Stanford bunny have a few), turned outward
/// if it was inward, and scaled by a power of ten (and at last linearly)
/// so it is 20–120 mm across. Refuses a mesh it cannot close.
pub fn prepare_real_part(
    name: &str,
    mut mesh: TriMesh,
    symmetric: bool,
) -> Result<FamilyPart, SynthError> {
    close_small_holes(&mut mesh)?;
    if mesh.signed_volume() < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
    }
    let size = mesh
        .bounding_box()
        .map(|b| (b.max - b.min).max())
        .unwrap_or(0.0);
    if !(size.is_finite() && size > 0.0) {
        return Err(SynthError::NotASolid {
            reason: format!("{name} has no extent"),
        });
    }
    let mut scale = 1.0;
    while size * scale < 20.0 {
        scale *= 10.0;
    }
    if size * scale > 120.0 {
        scale *= 120.0 / (size * scale);
    }
    if scale != 1.0 {
        for v in &mut mesh.vertices {
            *v = Point3::from(v.coords * scale);
        }
    }
    FamilyPart::new(name, mesh, symmetric)
}

/// Closes every boundary loop of `mesh` with a fan of triangles about the
/// loop's centroid, oriented like the triangles beside it.
pub fn close_small_holes(mesh: &mut TriMesh) -> Result<(), SynthError> {
    let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
    for tri in &mesh.triangles {
        for k in 0..3 {
            *directed.entry((tri[k], tri[(k + 1) % 3])).or_default() += 1;
        }
    }
    // A boundary edge a→b has no b→a; its fill triangle runs b→a.
    let mut next: HashMap<u32, u32> = HashMap::new();
    let mut keys: Vec<(u32, u32)> = directed.keys().copied().collect();
    keys.sort_unstable();
    for (a, b) in keys {
        if !directed.contains_key(&(b, a)) && next.insert(b, a).is_some() {
            return Err(SynthError::NotASolid {
                reason: format!("vertex {b} is on two holes (non-manifold boundary)"),
            });
        }
    }
    let mut starts: Vec<u32> = next.keys().copied().collect();
    starts.sort_unstable();
    let mut done = std::collections::HashSet::new();
    for start in starts {
        if done.contains(&start) {
            continue;
        }
        let mut ring = vec![start];
        let mut v = start;
        loop {
            done.insert(v);
            let Some(&w) = next.get(&v) else {
                return Err(SynthError::NotASolid {
                    reason: format!("the hole through vertex {start} does not close"),
                });
            };
            if w == start {
                break;
            }
            if ring.len() > 100_000 || done.contains(&w) {
                return Err(SynthError::NotASolid {
                    reason: format!("the hole through vertex {start} does not close"),
                });
            }
            ring.push(w);
            v = w;
        }
        let centre = ring.iter().fold(Vector3::zeros(), |acc, &i| {
            acc + mesh.vertices[i as usize].coords
        }) / ring.len() as f64;
        let c = mesh.vertices.len() as u32;
        mesh.vertices.push(Point3::from(centre));
        for k in 0..ring.len() {
            mesh.triangles
                .push([ring[k], ring[(k + 1) % ring.len()], c]);
        }
    }
    Ok(())
}

/// The generator's own shapes: the die (4-fold) and the revolved part
/// (axial) are symmetric, the bracket and the wedge are not.
pub fn builtin_parts() -> Vec<FamilyPart> {
    PartKind::ALL
        .iter()
        .map(|&k| FamilyPart {
            name: k.name().to_string(),
            mesh: k.nominal(),
            symmetric: matches!(k, PartKind::Die | PartKind::Revolved),
        })
        .collect()
}

/// Where on the part a site is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SiteClass {
    /// A face within 20° of facing up (in the clamping).
    TopFace,
    /// A face 20–70° off vertical.
    InclinedFace,
    /// A face more than 70° off vertical.
    SideFace,
    /// A face with the opposite surface closer than 8 mm behind it.
    ThinWall,
    /// A face with another surface rising within 12 mm beside it.
    BesideWall,
    /// On a convex edge.
    Edge,
    /// On a vertex where three or more convex edges meet.
    Corner,
}

impl SiteClass {
    pub fn name(self) -> &'static str {
        match self {
            SiteClass::TopFace => "top-face",
            SiteClass::InclinedFace => "inclined-face",
            SiteClass::SideFace => "side-face",
            SiteClass::ThinWall => "thin-wall",
            SiteClass::BesideWall => "beside-wall",
            SiteClass::Edge => "edge",
            SiteClass::Corner => "corner",
        }
    }
}

/// One damage site of a case.
#[derive(Debug, Clone, PartialEq)]
pub struct FamilySite {
    pub damage: Damage,
    pub class: SiteClass,
    /// Deepest removal below the nominal surface, along its normal (mm).
    pub depth_mm: f64,
    /// A groove (a long capsule along a face) rather than a scuff.
    pub groove: bool,
    /// True missing volume of this site (mm³).
    pub missing_volume_mm3: f64,
}

/// How the part is clamped: `rest` turns the CAD frame onto the plate
/// (upright, a side down, upside down), then yaw about the table axis and a
/// tilt on shims.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clamping {
    pub rest: &'static str,
    pub yaw_deg: f64,
    pub tilt_deg: f64,
}

/// One case of the family, with its truth.
#[derive(Debug, Clone)]
pub struct FamilyCase {
    /// `s<seed>-<index> <part> <clamping> <sites>`.
    pub name: String,
    pub seed: u64,
    pub index: usize,
    pub part_name: String,
    pub symmetric: bool,
    pub clamping: Clamping,
    /// The damaged part on the table, its true pose, the table and scanner.
    pub scene: ScanScene,
    pub scanner: ScannerModel,
    /// Table angles (a, b) of the views, degrees.
    pub plan: Vec<(f64, f64)>,
    pub sites: Vec<FamilySite>,
    /// Total true missing volume (mm³).
    pub missing_volume_mm3: f64,
    /// Seed of the scanner's noise.
    pub scan_seed: u64,
}

/// The simulated, merged scan of a case and each point's truth.
#[derive(Debug, Clone)]
pub struct FamilyScan {
    /// Every view merged into F0 (table at home), mm.
    pub cloud: PointCloud,
    /// What each merged point really is.
    pub truth: Vec<PointTruth>,
    /// The view each merged point came from.
    pub view_of: Vec<usize>,
}

/// How a case came out against its truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FamilyScore {
    /// Mean distance of the aligned nominal's samples to the truly placed
    /// nominal surface (mm).
    pub surface_error_mm: f64,
    /// Angle of the rotation error (degrees; only meaningful without symmetry).
    pub rotation_error_deg: f64,
    pub symmetric: bool,
    /// Of the truly damaged clean points (true depth ≥ the band), the share
    /// in a region.
    pub recall: f64,
    /// Of the points in regions, the share truly damaged.
    pub precision: f64,
    pub damaged_points: usize,
    pub false_points: usize,
    pub regions: usize,
    /// Regions with most of their points on intact surface.
    pub false_regions: usize,
    /// Sites with no region holding any of their points.
    pub missed_sites: usize,
    pub found_volume_mm3: f64,
    pub true_volume_mm3: f64,
}

/// The bars of the scan-to-damage issue, per case.
pub mod bars {
    pub const SURFACE_ERROR_MM: f64 = 0.015;
    pub const ROTATION_ERROR_DEG: f64 = 0.05;
    pub const RECALL: f64 = 0.99;
    pub const PRECISION: f64 = 0.95;
    pub const VOLUME_TOLERANCE: f64 = 0.15;
    /// Damaged points whose true surface lies within this of the nominal are
    /// on the rim, below any measurable depth, and left out of recall.
    pub const RIM_BAND_MM: f64 = 0.05;
}

/// Over the bar, or not a number (a NaN misses every bar).
fn above(value: f64, bar: f64) -> bool {
    value.is_nan() || value > bar
}

/// Under the bar, or not a number.
fn below(value: f64, bar: f64) -> bool {
    value.is_nan() || value < bar
}

impl FamilyScore {
    /// The bars this case misses, in words (empty: all met).
    pub fn missed_bars(&self) -> Vec<String> {
        let mut out = Vec::new();
        if above(self.surface_error_mm, bars::SURFACE_ERROR_MM) {
            out.push(format!(
                "surface error {:.4} mm > {}",
                self.surface_error_mm,
                bars::SURFACE_ERROR_MM
            ));
        }
        if !self.symmetric && above(self.rotation_error_deg, bars::ROTATION_ERROR_DEG) {
            out.push(format!(
                "rotation error {:.3}° > {}",
                self.rotation_error_deg,
                bars::ROTATION_ERROR_DEG
            ));
        }
        if self.true_volume_mm3 > 0.0 {
            if below(self.recall, bars::RECALL) {
                out.push(format!("recall {:.3} < {}", self.recall, bars::RECALL));
            }
            if below(self.precision, bars::PRECISION) {
                out.push(format!(
                    "precision {:.3} < {}",
                    self.precision,
                    bars::PRECISION
                ));
            }
            let ratio = self.found_volume_mm3 / self.true_volume_mm3;
            if !((1.0 - bars::VOLUME_TOLERANCE)..=(1.0 + bars::VOLUME_TOLERANCE)).contains(&ratio) {
                out.push(format!(
                    "missing volume found {:.0} of {:.0} mm³",
                    self.found_volume_mm3, self.true_volume_mm3
                ));
            }
        }
        if self.false_regions > 0 {
            out.push(format!("{} false region(s)", self.false_regions));
        }
        if self.missed_sites > 0 {
            out.push(format!("{} site(s) with no region", self.missed_sites));
        }
        out
    }
}

/// The family's scan plan: six views round the yaw axis with the table
/// pitched −20° towards the scanner (every face but the clamped one seen).
fn family_plan() -> Vec<(f64, f64)> {
    (0..6).map(|i| (60.0 * i as f64, -20.0)).collect()
}

/// Rest orientations: CAD frame → plate frame before yaw and tilt.
fn rest_rotation(which: usize) -> (&'static str, UnitQuaternion<f64>) {
    use std::f64::consts::{FRAC_PI_2, PI};
    match which % 6 {
        0 => ("upright", UnitQuaternion::identity()),
        1 => (
            "on its +x side",
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2),
        ),
        2 => (
            "upside down",
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
        ),
        3 => (
            "on its -y side",
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -FRAC_PI_2),
        ),
        4 => (
            "on its -x side",
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -FRAC_PI_2),
        ),
        _ => (
            "on its +y side",
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
        ),
    }
}

/// A candidate place for damage (Fn).
#[derive(Debug, Clone, Copy)]
struct Candidate {
    anchor: Point3,
    normal: Vector3,
    /// Along the edge, for edges and corners.
    edge: Option<Vector3>,
    class: SiteClass,
    /// Material behind the face (mm), for capping the depth.
    thickness_mm: f64,
}

/// Convex sharp edges (dihedral > 35°) of a closed mesh, as
/// (a, b, outward bisector) and, per vertex, how many such edges meet there.
fn convex_edges(mesh: &TriMesh) -> (Vec<(usize, usize, Vector3)>, Vec<usize>) {
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(t);
        }
    }
    let mut keys: Vec<(u32, u32)> = by_edge.keys().copied().collect();
    keys.sort_unstable();
    let mut edges = Vec::new();
    let mut degree = vec![0usize; mesh.vertices.len()];
    for key in keys {
        let tris = &by_edge[&key];
        if tris.len() != 2 {
            continue;
        }
        let (n1, n2) = (mesh.triangle_normal(tris[0]), mesh.triangle_normal(tris[1]));
        if n1.norm() < 0.5 || n2.norm() < 0.5 || n1.dot(&n2) > 35f64.to_radians().cos() {
            continue;
        }
        // Convex when the second triangle's far vertex is behind the first's plane.
        let far = mesh.triangles[tris[1]]
            .iter()
            .find(|&&v| v != key.0 && v != key.1)
            .copied();
        let Some(far) = far else { continue };
        let a = mesh.vertices[key.0 as usize];
        if (mesh.vertices[far as usize] - a).dot(&n1) >= -1e-9 {
            continue;
        }
        let Some(bisector) = (n1 + n2).try_normalize(1e-9) else {
            continue;
        };
        degree[key.0 as usize] += 1;
        degree[key.1 as usize] += 1;
        edges.push((key.0 as usize, key.1 as usize, bisector));
    }
    (edges, degree)
}

/// Cast against the undamaged nominal: the first boundary along the ray.
fn first_boundary(shape: &ParryMesh, from: &Point3, dir: &Vector3, max_t: f64) -> Option<f64> {
    shape.cast_local_ray(&Ray::new(*from, *dir), max_t, false)
}

fn any_perpendicular(n: &Vector3) -> Vector3 {
    let helper = if n.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    n.cross(&helper).normalize()
}

/// Candidate sites on `mesh` with the part posed by `machine_from_nominal`.
fn candidates(
    mesh: &TriMesh,
    shape: &ParryMesh,
    machine_from_nominal: &Isometry3,
    seed: u64,
) -> Vec<Candidate> {
    let mut out = Vec::new();
    let samples = sample_uniform(mesh, 2500, seed);
    let normals = samples.normals.clone().unwrap_or_default();
    for (p, n) in samples.points.iter().zip(&normals) {
        let Some(n) = n.try_normalize(1e-9) else {
            continue;
        };
        let up = (machine_from_nominal.rotation * n).z.clamp(-1.0, 1.0);
        let off_vertical = up.acos().to_degrees();
        let thickness = first_boundary(shape, &(p - n * 1e-4), &-n, 60.0).unwrap_or(60.0);
        let t1 = any_perpendicular(&n);
        let t2 = n.cross(&t1);
        let beside = (0..8).any(|k| {
            let a = k as f64 * std::f64::consts::FRAC_PI_4;
            let d = t1 * a.cos() + t2 * a.sin();
            first_boundary(shape, &(p + n * 0.5), &d, 12.0).is_some()
        });
        let class = if thickness < 8.0 {
            SiteClass::ThinWall
        } else if beside {
            SiteClass::BesideWall
        } else if off_vertical < 20.0 {
            SiteClass::TopFace
        } else if off_vertical < 70.0 {
            SiteClass::InclinedFace
        } else {
            SiteClass::SideFace
        };
        out.push(Candidate {
            anchor: *p,
            normal: n,
            edge: None,
            class,
            thickness_mm: thickness,
        });
    }
    let (edges, degree) = convex_edges(mesh);
    if !edges.is_empty() {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, 0xED6E));
        let lengths: Vec<f64> = edges
            .iter()
            .map(|&(a, b, _)| (mesh.vertices[b] - mesh.vertices[a]).norm())
            .collect();
        let total: f64 = lengths.iter().sum();
        for _ in 0..800 {
            let mut pick = rng.random::<f64>() * total;
            let mut e = 0;
            while e + 1 < edges.len() && pick > lengths[e] {
                pick -= lengths[e];
                e += 1;
            }
            let (a, b, bisector) = edges[e];
            let (pa, pb) = (mesh.vertices[a], mesh.vertices[b]);
            let along = (pb - pa).normalize();
            // Keep off the ends, where another edge may turn.
            let s = 0.15 + 0.7 * rng.random::<f64>();
            let anchor = pa + (pb - pa) * s;
            let thickness = first_boundary(shape, &(anchor - bisector * 1e-4), &-bisector, 60.0)
                .unwrap_or(60.0);
            out.push(Candidate {
                anchor,
                normal: bisector,
                edge: Some(along),
                class: SiteClass::Edge,
                thickness_mm: thickness,
            });
        }
        // Corners: vertices where three or more convex edges meet.
        for (v, &d) in degree.iter().enumerate() {
            if d < 3 {
                continue;
            }
            let incident: Vec<&(usize, usize, Vector3)> =
                edges.iter().filter(|e| e.0 == v || e.1 == v).collect();
            let sum: Vector3 = incident.iter().map(|e| e.2).sum();
            let Some(normal) = sum.try_normalize(1e-9) else {
                continue;
            };
            let e = incident[0];
            let other = if e.0 == v { e.1 } else { e.0 };
            let anchor = mesh.vertices[v];
            let thickness =
                first_boundary(shape, &(anchor - normal * 1e-4), &-normal, 60.0).unwrap_or(60.0);
            out.push(Candidate {
                anchor,
                normal,
                edge: Some((mesh.vertices[other] - anchor).normalize()),
                class: SiteClass::Corner,
                thickness_mm: thickness,
            });
        }
    }
    out
}

/// The anchor is seen, within 60° of its normal, in at least one view.
fn visible(scene: &ScanScene, plan: &[(f64, f64)], anchor: &Point3, normal: &Vector3) -> bool {
    plan.iter().any(|&(a, b)| {
        let posed = PosedScene::new(scene, a, b);
        let target = posed.nominal_from_scanner.inverse() * (anchor + normal * 0.02);
        let Some(dir) = target.coords.try_normalize(1e-9) else {
            return false;
        };
        let facing = -(posed.nominal_from_scanner.rotation * dir).dot(normal);
        if facing < 60f64.to_radians().cos() {
            return false;
        }
        posed
            .cast(&dir, 5000.0)
            .is_some_and(|hit| (hit.point_in_scanner - target).norm() < 0.3)
    })
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// The removal solid of `kind` at `c`, `depth_mm` deep along the normal.
fn solid_for(
    kind: DamageKind,
    c: &Candidate,
    depth_mm: f64,
    groove: bool,
    rng: &mut ChaCha8Rng,
) -> RemovalSolid {
    let n = c.normal;
    let d = depth_mm;
    let along = c
        .edge
        .map(|e| e - n * e.dot(&n))
        .and_then(|e| e.try_normalize(1e-6))
        .unwrap_or_else(|| {
            let t = any_perpendicular(&n);
            let a = uniform(rng, 0.0, std::f64::consts::TAU);
            UnitQuaternion::from_axis_angle(&Unit::new_normalize(n), a) * t
        });
    match kind {
        DamageKind::Cavity => {
            // A spherical pit of radius r whose floor is d below the face.
            let r = uniform(rng, (1.2 * d).max(2.0), (1.2 * d).max(2.0) + 3.0);
            RemovalSolid::Sphere {
                centre: c.anchor + n * (r - d),
                radius_mm: r,
            }
        }
        DamageKind::Abrasion if groove => {
            let r = uniform(rng, d.max(1.5), d.max(1.5) + 1.5);
            let half = uniform(rng, 4.0, 10.0);
            let axis = c.anchor + n * (r - d);
            RemovalSolid::Capsule {
                a: axis - along * half,
                b: axis + along * half,
                radius_mm: r,
            }
        }
        DamageKind::Abrasion => {
            // A flat oblate ellipsoid dipping d into the face over a
            // footprint of radius `foot`.
            let foot = uniform(rng, 4.0, 9.0);
            let cz = 4.0 * d;
            let h = cz - d;
            let a = foot / (1.0 - (h / cz).powi(2)).sqrt();
            let rotation =
                UnitQuaternion::rotation_between(&Vector3::z(), &n).unwrap_or_else(|| {
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                });
            RemovalSolid::Ellipsoid {
                nominal_from_local: Isometry3::from_parts(
                    (c.anchor + n * h).coords.into(),
                    rotation,
                ),
                semi_axes_mm: Vector3::new(a, a, cz),
            }
        }
        DamageKind::Attrition => {
            // Worn round: all within d of the edge line is gone.
            let half = uniform(rng, (3.0 * d).max(4.0), (3.0 * d).max(4.0) + 6.0);
            RemovalSolid::Capsule {
                a: c.anchor - along * half,
                b: c.anchor + along * half,
                radius_mm: d,
            }
        }
        DamageKind::Fracture => {
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let tilt = UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(along),
                sign * uniform(rng, 5.0, 20.0).to_radians(),
            );
            RemovalSolid::CutBall {
                centre: c.anchor,
                radius_mm: 2.5 * d,
                plane_point: c.anchor - n * d,
                plane_normal: tilt * n,
            }
        }
    }
}

fn solid_radius(s: &RemovalSolid) -> f64 {
    let b = s.bounding_box();
    0.5 * (b.max - b.min).norm()
}

/// The pose of `mesh` clamped as `rotation` over the yaw axis (shifted by
/// `offset`), lowest vertex on the plate.
fn clamp_pose(
    mesh: &TriMesh,
    table: &TableKinematics,
    rotation: UnitQuaternion<f64>,
    offset: [f64; 2],
) -> Isometry3 {
    let turned: Vec<Point3> = mesh.vertices.iter().map(|v| rotation * v).collect();
    let (mut lo, mut hi) = (
        Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY),
        Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for p in &turned {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let c = table.yaw_axis_point;
    let centre = nalgebra::center(&lo, &hi);
    let translation = Vector3::new(
        c.x + offset[0] - centre.x,
        c.y + offset[1] - centre.y,
        c.z - lo.z,
    );
    Isometry3::from_parts(translation.into(), rotation)
}

/// Case `index` of the family seeded `seed`, drawn over `parts` (see the
/// module notes). Every fourth case (index 3, 7, …) is undamaged; the
/// others' first site cycles through the four kinds, so any eight
/// consecutive cases hold every kind and a part not clamped upright.
pub fn family_case(
    seed: u64,
    index: usize,
    parts: &[FamilyPart],
) -> Result<FamilyCase, SynthError> {
    if parts.is_empty() {
        return Err(SynthError::InvalidParameter {
            name: "family parts",
            value: 0.0,
            expected: "at least one part (synth::family::builtin_parts())",
        });
    }
    let case_seed = mix(seed, 0xFA_0000 + index as u64);
    let mut rng = ChaCha8Rng::seed_from_u64(case_seed);
    let part = &parts[(index + rng.random_range(0..parts.len())) % parts.len()];
    let mesh = part.mesh.clone();
    let shape = ParryMesh::new(mesh.vertices.clone(), mesh.triangles.clone()).map_err(|e| {
        SynthError::NotASolid {
            reason: e.to_string(),
        }
    })?;

    // Clamping: upright on index 0 mod 3, otherwise a random side or upside
    // down; any yaw; a tilt up to 10° about a random horizontal axis.
    let (rest, rest_q) = if index.is_multiple_of(3) {
        rest_rotation(0)
    } else {
        rest_rotation(1 + rng.random_range(0..5usize))
    };
    let yaw_deg = uniform(&mut rng, 0.0, 360.0);
    let tilt_deg = uniform(&mut rng, -10.0, 10.0);
    let tilt_axis_deg = uniform(&mut rng, 0.0, 180.0).to_radians();
    let tilt_axis =
        Unit::new_normalize(Vector3::new(tilt_axis_deg.cos(), tilt_axis_deg.sin(), 0.0));
    let rotation = UnitQuaternion::from_axis_angle(&tilt_axis, tilt_deg.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
        * rest_q;
    let table = TableKinematics::default();
    let offset = [uniform(&mut rng, -5.0, 5.0), uniform(&mut rng, -5.0, 5.0)];
    let machine_from_nominal = clamp_pose(&mesh, &table, rotation, offset);
    let height = mesh
        .vertices
        .iter()
        .map(|v| (machine_from_nominal * v).z)
        .fold(0.0f64, f64::max);
    let target = table.yaw_axis_point + Vector3::new(0.0, 0.0, (0.4 * height).clamp(10.0, 40.0));
    let plan = family_plan();
    let sigma = uniform(&mut rng, 0.2, 0.5);
    let full = rng.random::<f64>() < 0.25;
    let scanner = ScannerModel {
        depth_sigma_mm: sigma,
        ..if full {
            ScannerModel::full_frames()
        } else {
            ScannerModel::default()
        }
    };
    let undamaged_scene = ScanScene {
        part: DamagedPart::new(mesh.clone(), vec![])?,
        machine_from_nominal,
        table,
        machine_from_scanner: scanner_looking_at(&target, 500.0, 35.0),
        plate_half_size_mm: 150.0,
        stock: None,
    };

    // Sites: seen by the scanner, off the plate, apart from each other.
    let all = candidates(&mesh, &shape, &machine_from_nominal, case_seed);
    let n_sites = if index % 4 == 3 {
        0
    } else {
        1 + rng.random_range(0..3usize)
    };
    let mut sites: Vec<FamilySite> = Vec::new();
    for s in 0..n_sites {
        let kind = if s == 0 {
            DamageKind::ALL[(index - index / 4) % 4]
        } else {
            DamageKind::ALL[rng.random_range(0..4usize)]
        };
        let wants_edge = matches!(kind, DamageKind::Attrition | DamageKind::Fracture);
        let fits: Vec<&Candidate> = all
            .iter()
            .filter(|c| c.edge.is_some() == wants_edge)
            .collect();
        // Choose the class first, so rare places (corners, thin walls) come
        // up as often as common ones.
        let mut classes: Vec<SiteClass> = fits.iter().map(|c| c.class).collect();
        classes.sort_by_key(|c| *c as u8);
        classes.dedup();
        let mut placed = None;
        for _attempt in 0..60 {
            if classes.is_empty() {
                break;
            }
            let class = classes[rng.random_range(0..classes.len())];
            let of_class: Vec<&&Candidate> = fits.iter().filter(|c| c.class == class).collect();
            let c = **of_class[rng.random_range(0..of_class.len())];
            let max_depth: f64 = match kind {
                DamageKind::Abrasion => 2.0f64,
                DamageKind::Attrition => 3.0,
                _ => 5.0,
            }
            .min(0.5 * c.thickness_mm);
            let min_depth = if kind == DamageKind::Fracture {
                1.0
            } else {
                0.5
            };
            if max_depth < min_depth {
                continue;
            }
            let depth = uniform(&mut rng, min_depth, max_depth);
            let groove = kind == DamageKind::Abrasion && rng.random::<bool>();
            let solid = solid_for(kind, &c, depth, groove, &mut rng);
            let radius = solid_radius(&solid);
            let anchor_m = machine_from_nominal * c.anchor;
            let normal_m = machine_from_nominal.rotation * c.normal;
            let clear_of_plate = anchor_m.z > depth + 2.0 && normal_m.z > -0.3;
            let apart = sites.iter().all(|o| {
                (o.damage.anchor - c.anchor).norm()
                    > radius + o.damage.solids.iter().map(solid_radius).fold(0.0, f64::max) + 3.0
            });
            if !(clear_of_plate && apart) {
                continue;
            }
            if !visible(&undamaged_scene, &plan, &c.anchor, &c.normal) {
                continue;
            }
            let damage = Damage {
                kind,
                anchor: c.anchor,
                normal: c.normal,
                size_mm: depth,
                solids: vec![solid],
            };
            let alone = DamagedPart::new(mesh.clone(), vec![damage.clone()])?;
            let cell = (2.0 * radius / 120.0).clamp(0.03, 0.3);
            let volume = alone.missing_volume_mm3(cell)?;
            if volume <= 0.5 {
                continue;
            }
            placed = Some(FamilySite {
                damage,
                class: c.class,
                depth_mm: depth,
                groove,
                missing_volume_mm3: volume,
            });
            break;
        }
        if let Some(site) = placed {
            sites.push(site);
        }
    }
    if n_sites > 0 && sites.is_empty() {
        return Err(SynthError::InvalidParameter {
            name: "family part",
            value: index as f64,
            expected:
                "a part with some visible surface for damage (this one has none the scanner sees)",
        });
    }
    let missing_volume_mm3 = sites.iter().map(|s| s.missing_volume_mm3).sum();
    let damaged = DamagedPart::new(mesh, sites.iter().map(|s| s.damage.clone()).collect())?;
    let site_names: Vec<String> = sites
        .iter()
        .map(|s| {
            format!(
                "{}{}@{}:{:.1}",
                s.damage.kind.name(),
                if s.groove { "-groove" } else { "" },
                s.class.name(),
                s.depth_mm
            )
        })
        .collect();
    let name = format!(
        "s{seed}-{index:02} {} {} {}",
        part.name,
        rest.replace(' ', "-"),
        if site_names.is_empty() {
            "undamaged".to_string()
        } else {
            site_names.join("+")
        }
    );
    Ok(FamilyCase {
        name,
        seed,
        index,
        part_name: part.name.clone(),
        symmetric: part.symmetric,
        clamping: Clamping {
            rest,
            yaw_deg,
            tilt_deg,
        },
        scene: ScanScene {
            part: damaged,
            ..undamaged_scene
        },
        scanner,
        plan,
        sites,
        missing_volume_mm3,
        scan_seed: mix(case_seed, 0x5CA2),
    })
}

impl FamilyCase {
    /// The true pose of the part on the table at home.
    pub fn machine_from_nominal(&self) -> Isometry3 {
        self.scene.machine_from_nominal
    }

    pub fn nominal(&self) -> &TriMesh {
        self.scene.part.nominal()
    }

    pub fn damaged_part(&self) -> &DamagedPart {
        &self.scene.part
    }

    /// Whether the nominal surface point `p` (Fn) lies in removed material.
    pub fn nominal_point_damaged(&self, p: &Point3) -> bool {
        self.sites
            .iter()
            .flat_map(|s| s.damage.solids.iter())
            .any(|s| s.contains(p))
    }

    /// Simulates every view and merges them into F0 with the scene's own
    /// (exact) calibration.
    pub fn merged_scan(&self) -> Result<FamilyScan, SynthError> {
        let sims = simulate_views(&self.scene, &self.scanner, &self.plan, self.scan_seed)?;
        let mut truth = Vec::new();
        let mut view_of = Vec::new();
        let views: Vec<View> = sims
            .into_iter()
            .enumerate()
            .map(|(v, mut s)| {
                view_of.extend(std::iter::repeat_n(v, s.truth.len()));
                truth.append(&mut s.truth);
                s.into_view()
            })
            .collect();
        let merged = merge_views(
            &views,
            &self.scene.table,
            &self.scene.machine_from_scanner,
            &MergeConfig::default(),
        );
        Ok(FamilyScan {
            cloud: merged.cloud,
            truth,
            view_of,
        })
    }

    /// Scores a pipeline result on this case's merged scan.
    pub fn score(&self, scan: &FamilyScan, result: &ScanToDamage) -> FamilyScore {
        let est = result.alignment.machine_from_nominal;
        let truth = self.scene.machine_from_nominal;
        let true_from_est = truth.inverse() * est;
        let samples = &result.nominal_samples.points;
        let surface_error_mm = samples
            .iter()
            .map(|p| {
                self.scene
                    .part
                    .distance_to_nominal_surface(&(true_from_est * p))
            })
            .sum::<f64>()
            / samples.len().max(1) as f64;
        let rotation_error_deg = (est * truth.inverse()).rotation.angle().to_degrees();

        let posed: Vec<PosedScene> = self
            .plan
            .iter()
            .map(|&(a, b)| PosedScene::new(&self.scene, a, b))
            .collect();
        // The noiseless surface behind a clean point: its ray's true hit.
        let true_depth = |ci: usize| -> f64 {
            let raw = result.clean_source[ci];
            let view = &posed[scan.view_of[raw]];
            let s = view.home_from_scanner.inverse() * result.clean_scan.points[ci];
            let Some(dir) = s.coords.try_normalize(1e-9) else {
                return 0.0;
            };
            match view.cast(&dir, 5000.0) {
                Some(hit) => self.scene.part.distance_to_nominal_surface(
                    &(view.nominal_from_scanner * hit.point_in_scanner),
                ),
                None => 0.0,
            }
        };
        let (mut tp, mut fnn, mut fp, mut truly) = (0usize, 0usize, 0usize, 0usize);
        let mut region_true = vec![0usize; result.damage.regions.len()];
        let mut region_all = vec![0usize; result.damage.regions.len()];
        let nominal_from_machine = truth.inverse();
        let mut site_found = vec![false; self.sites.len()];
        for (ci, &raw) in result.clean_source.iter().enumerate() {
            let region = result.damage.region_of[ci];
            let damaged = matches!(scan.truth[raw], PointTruth::Part { damaged: true });
            if let Some(r) = region {
                if let Some(pos) = result.damage.regions.iter().position(|g| g.id == r) {
                    region_all[pos] += 1;
                    if damaged {
                        region_true[pos] += 1;
                    }
                }
            }
            if damaged {
                truly += 1;
                if region.is_some() {
                    tp += 1;
                    let p = nominal_from_machine * result.clean_scan.points[ci];
                    for (k, site) in self.sites.iter().enumerate() {
                        if site
                            .damage
                            .solids
                            .iter()
                            .any(|s| s.boundary_distance(&p) < 1.5)
                        {
                            site_found[k] = true;
                        }
                    }
                } else if true_depth(ci) >= bars::RIM_BAND_MM {
                    fnn += 1;
                }
            } else if region.is_some() {
                fp += 1;
            }
        }
        let ratio = |a: usize, b: usize| if b == 0 { 1.0 } else { a as f64 / b as f64 };
        FamilyScore {
            surface_error_mm,
            rotation_error_deg,
            symmetric: self.symmetric,
            recall: ratio(tp, tp + fnn),
            precision: ratio(tp, tp + fp),
            damaged_points: truly,
            false_points: fp,
            regions: result.damage.regions.len(),
            false_regions: region_true
                .iter()
                .zip(&region_all)
                .filter(|(t, a)| 2 * **t < **a)
                .count(),
            missed_sites: site_found.iter().filter(|f| !**f).count(),
            found_volume_mm3: result.damage.regions.iter().map(|r| r.volume_mm3).sum(),
            true_volume_mm3: self.missing_volume_mm3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_case_and_kinds_cycle() {
        let parts = builtin_parts();
        let a = family_case(3, 5, &parts).expect("case");
        let b = family_case(3, 5, &parts).expect("case");
        assert_eq!(a.name, b.name);
        assert_eq!(a.sites, b.sites);
        assert_eq!(a.machine_from_nominal(), b.machine_from_nominal());
        let mut kinds = std::collections::HashSet::new();
        let mut not_upright = false;
        for i in 0..8 {
            let c = family_case(3, i, &parts).expect("case");
            if i % 4 == 3 {
                assert!(c.sites.is_empty(), "{}", c.name);
                assert_eq!(c.missing_volume_mm3, 0.0);
            } else {
                assert!(!c.sites.is_empty() && c.sites.len() <= 3, "{}", c.name);
                assert!(c.missing_volume_mm3 > 0.0, "{}", c.name);
            }
            for s in &c.sites {
                kinds.insert(s.damage.kind);
                assert!((0.5..=5.0).contains(&s.depth_mm), "{}", c.name);
                // The anchor's material is gone, and the truth says so.
                let inside = s.damage.anchor - s.damage.normal * 0.2;
                assert!(c.nominal_point_damaged(&inside), "{}", c.name);
            }
            let sigma = c.scanner.depth_sigma_mm;
            assert!((0.2..=0.5).contains(&sigma));
            not_upright |= c.clamping.rest != "upright";
        }
        assert_eq!(kinds.len(), 4, "{kinds:?}");
        assert!(not_upright);
    }

    #[test]
    fn a_different_seed_gives_a_different_case() {
        let parts = builtin_parts();
        let a = family_case(1, 0, &parts).expect("case");
        let b = family_case(2, 0, &parts).expect("case");
        assert_ne!(a.machine_from_nominal(), b.machine_from_nominal());
    }

    #[test]
    fn parts_that_are_not_solids_or_do_not_fit_are_refused() {
        let mut open = PartKind::Die.nominal();
        open.triangles.pop();
        assert!(FamilyPart::new("open", open, false).is_err());
        let huge = TriMesh::cuboid(Vector3::new(400.0, 10.0, 10.0));
        assert!(FamilyPart::new("huge", huge, false).is_err());
        assert!(family_case(1, 0, &[]).is_err());
        let ok = TriMesh::cuboid(Vector3::new(40.0, 30.0, 20.0));
        assert!(FamilyPart::new("block", ok, false).is_ok());
    }

    #[test]
    fn edges_of_a_box_are_convex_and_meet_at_corners() {
        let mesh = TriMesh::cuboid(Vector3::new(40.0, 30.0, 20.0));
        let (edges, degree) = convex_edges(&mesh);
        assert_eq!(edges.len(), 12);
        assert_eq!(degree.iter().filter(|&&d| d == 3).count(), 8);
    }
}
