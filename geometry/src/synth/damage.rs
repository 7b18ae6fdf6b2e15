//! Damage of the four kinds in the thesis, as removal solids: the damaged
//! part is the nominal minus the union of the solids. All in Fn, mm.

use parry3d_f64::query::{PointQuery, Ray, RayCast};
use parry3d_f64::shape::{FeatureId, TriMesh as ParryMesh, TriMeshFlags, Triangle};
use rayon::prelude::*;

use super::parts::Site;
use super::SynthError;
use crate::math::{Aabb, Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

/// The damage kinds of the thesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DamageKind {
    /// A worn, rounded-off edge.
    Attrition,
    /// A shallow scuff skimming a face.
    Abrasion,
    /// A pit below a face.
    Cavity,
    /// A corner or edge broken off along a plane.
    Fracture,
}

impl DamageKind {
    pub const ALL: [DamageKind; 4] = [
        DamageKind::Attrition,
        DamageKind::Abrasion,
        DamageKind::Cavity,
        DamageKind::Fracture,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DamageKind::Attrition => "attrition",
            DamageKind::Abrasion => "abrasion",
            DamageKind::Cavity => "cavity",
            DamageKind::Fracture => "fracture",
        }
    }
}

/// A convex solid of removed material, in Fn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RemovalSolid {
    Sphere {
        centre: Point3,
        radius_mm: f64,
    },
    /// Axis-aligned in its own frame, with `semi_axes_mm` along x, y, z.
    Ellipsoid {
        nominal_from_local: Isometry3,
        semi_axes_mm: Vector3,
    },
    /// All points within `radius_mm` of the segment `a`–`b`.
    Capsule {
        a: Point3,
        b: Point3,
        radius_mm: f64,
    },
    /// The ball ∩ the half-space `(x - plane_point) · plane_normal ≥ 0`.
    CutBall {
        centre: Point3,
        radius_mm: f64,
        plane_point: Point3,
        plane_normal: Vector3,
    },
}

/// Where a ray is inside a convex solid: entry and exit parameters and the
/// solid's outward normals there.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Span {
    t_in: f64,
    t_out: f64,
    n_in: Vector3,
    n_out: Vector3,
}

/// Ray–sphere interval; `d` is a unit direction.
fn sphere_span(o: &Point3, d: &Vector3, c: &Point3, r: f64) -> Option<Span> {
    let oc = o - c;
    let b = oc.dot(d);
    let disc = b * b - (oc.norm_squared() - r * r);
    if disc <= 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let (t_in, t_out) = (-b - s, -b + s);
    Some(Span {
        t_in,
        t_out,
        n_in: (oc + d * t_in) / r,
        n_out: (oc + d * t_out) / r,
    })
}

impl RemovalSolid {
    /// Strictly inside.
    pub fn contains(&self, p: &Point3) -> bool {
        match *self {
            RemovalSolid::Sphere { centre, radius_mm } => (p - centre).norm() < radius_mm,
            RemovalSolid::Ellipsoid {
                nominal_from_local,
                semi_axes_mm,
            } => {
                let q = nominal_from_local.inverse_transform_point(p);
                q.coords.component_div(&semi_axes_mm).norm_squared() < 1.0
            }
            RemovalSolid::Capsule { a, b, radius_mm } => distance_to_segment(p, &a, &b) < radius_mm,
            RemovalSolid::CutBall {
                centre,
                radius_mm,
                plane_point,
                plane_normal,
            } => (p - centre).norm() < radius_mm && (p - plane_point).dot(&plane_normal) > 0.0,
        }
    }

    /// Distance from `p` to the solid's boundary: exact for spheres, capsules
    /// and cut balls, first-order (exact on the surface) for ellipsoids.
    pub fn boundary_distance(&self, p: &Point3) -> f64 {
        match *self {
            RemovalSolid::Sphere { centre, radius_mm } => ((p - centre).norm() - radius_mm).abs(),
            RemovalSolid::Ellipsoid {
                nominal_from_local,
                semi_axes_mm,
            } => {
                let q = nominal_from_local.inverse_transform_point(p);
                let scaled = q.coords.component_div(&semi_axes_mm);
                let grad = scaled.component_div(&semi_axes_mm);
                let f = scaled.norm_squared() - 1.0;
                // f / |∇f| with ∇f = 2 q / s²: one Newton step to the surface.
                match grad.norm() {
                    g if g > 0.0 => (f / (2.0 * g)).abs(),
                    _ => semi_axes_mm.min(),
                }
            }
            RemovalSolid::Capsule { a, b, radius_mm } => {
                (distance_to_segment(p, &a, &b) - radius_mm).abs()
            }
            RemovalSolid::CutBall {
                centre,
                radius_mm,
                plane_point,
                plane_normal,
            } => {
                let ball = (p - centre).norm() - radius_mm;
                let plane = (p - plane_point).dot(&plane_normal);
                // max of the two signed distances: exact inside, a lower
                // bound outside, zero on the boundary.
                ball.max(-plane).abs()
            }
        }
    }

    /// A box containing the solid.
    pub fn bounding_box(&self) -> Aabb {
        let around = |c: Point3, r: f64| Aabb {
            min: c - Vector3::repeat(r),
            max: c + Vector3::repeat(r),
        };
        match *self {
            RemovalSolid::Sphere { centre, radius_mm } => around(centre, radius_mm),
            RemovalSolid::Ellipsoid {
                nominal_from_local,
                semi_axes_mm,
            } => around(
                Point3::from(nominal_from_local.translation.vector),
                semi_axes_mm.max(),
            ),
            RemovalSolid::Capsule { a, b, radius_mm } => Aabb {
                min: a.inf(&b) - Vector3::repeat(radius_mm),
                max: a.sup(&b) + Vector3::repeat(radius_mm),
            },
            RemovalSolid::CutBall {
                centre, radius_mm, ..
            } => around(centre, radius_mm),
        }
    }

    /// The parameter interval where the ray `o + t d` (unit `d`) is inside.
    fn span(&self, o: &Point3, d: &Vector3) -> Option<Span> {
        match *self {
            RemovalSolid::Sphere { centre, radius_mm } => sphere_span(o, d, &centre, radius_mm),
            RemovalSolid::Ellipsoid {
                nominal_from_local,
                semi_axes_mm,
            } => {
                // Scale to the unit sphere; the ray parameter is unchanged.
                let ol = nominal_from_local.inverse_transform_point(o);
                let dl = nominal_from_local.inverse_transform_vector(d);
                let os = ol.coords.component_div(&semi_axes_mm);
                let ds = dl.component_div(&semi_axes_mm);
                let a = ds.norm_squared();
                let b = os.dot(&ds);
                let disc = b * b - a * (os.norm_squared() - 1.0);
                if disc <= 0.0 || a <= 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let (t_in, t_out) = ((-b - s) / a, (-b + s) / a);
                let normal = |t: f64| {
                    let q = ol.coords + dl * t;
                    let g = q.component_div(&semi_axes_mm.component_mul(&semi_axes_mm));
                    (nominal_from_local.rotation * g).normalize()
                };
                Some(Span {
                    t_in,
                    t_out,
                    n_in: normal(t_in),
                    n_out: normal(t_out),
                })
            }
            RemovalSolid::Capsule { a, b, radius_mm } => {
                // A capsule is convex: its interval is the hull of the
                // intervals of its end balls and its (axially bounded) cylinder.
                let mut best: Option<Span> = None;
                let mut merge = |s: Span| {
                    best = Some(match best {
                        None => s,
                        Some(m) => Span {
                            t_in: m.t_in.min(s.t_in),
                            n_in: if s.t_in < m.t_in { s.n_in } else { m.n_in },
                            t_out: m.t_out.max(s.t_out),
                            n_out: if s.t_out > m.t_out { s.n_out } else { m.n_out },
                        },
                    });
                };
                if let Some(s) = sphere_span(o, d, &a, radius_mm) {
                    merge(s);
                }
                if let Some(s) = sphere_span(o, d, &b, radius_mm) {
                    merge(s);
                }
                let axis = b - a;
                let len = axis.norm();
                if len > 0.0 {
                    let u = axis / len;
                    let w = o - a;
                    let wp = w - u * w.dot(&u);
                    let dp = d - u * d.dot(&u);
                    let qa = dp.norm_squared();
                    let qb = wp.dot(&dp);
                    let disc = qb * qb - qa * (wp.norm_squared() - radius_mm * radius_mm);
                    if qa > 0.0 && disc > 0.0 {
                        let s = disc.sqrt();
                        let (t0, t1) = ((-qb - s) / qa, (-qb + s) / qa);
                        let axial = |t: f64| (w + d * t).dot(&u);
                        let radial = |t: f64| (wp + dp * t) / radius_mm;
                        // Only the cylinder's own surface counts; where the
                        // slab is binding the end balls reach further.
                        let in_slab = |t: f64| (0.0..=len).contains(&axial(t));
                        if in_slab(t0) || in_slab(t1) {
                            merge(Span {
                                t_in: if in_slab(t0) { t0 } else { f64::INFINITY },
                                n_in: radial(t0),
                                t_out: if in_slab(t1) { t1 } else { f64::NEG_INFINITY },
                                n_out: radial(t1),
                            });
                        }
                    }
                }
                best
            }
            RemovalSolid::CutBall {
                centre,
                radius_mm,
                plane_point,
                plane_normal,
            } => {
                let mut s = sphere_span(o, d, &centre, radius_mm)?;
                let s0 = (o - plane_point).dot(&plane_normal);
                let dn = d.dot(&plane_normal);
                // The region's outward normal on the cut plane is -n.
                if dn > 0.0 {
                    let t = -s0 / dn;
                    if t > s.t_in {
                        s.t_in = t;
                        s.n_in = -plane_normal;
                    }
                } else if dn < 0.0 {
                    let t = -s0 / dn;
                    if t < s.t_out {
                        s.t_out = t;
                        s.n_out = -plane_normal;
                    }
                } else if s0 <= 0.0 {
                    return None;
                }
                (s.t_in < s.t_out).then_some(s)
            }
        }
    }
}

fn distance_to_segment(p: &Point3, a: &Point3, b: &Point3) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let s = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * s)).norm()
}

/// One damage site: what it is, where, and the material it removed.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    pub kind: DamageKind,
    /// The point on the nominal surface it was placed at (Fn, mm).
    pub anchor: Point3,
    /// Outward direction at the anchor (unit).
    pub normal: Vector3,
    /// The size it was asked for (see [`place_damage`]).
    pub size_mm: f64,
    pub solids: Vec<RemovalSolid>,
}

/// A unit vector perpendicular to `n`.
fn any_perpendicular(n: &Vector3) -> Vector3 {
    let helper = if n.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    n.cross(&helper).normalize()
}

/// The direction of the edge through `anchor`: the cross product of the two
/// most different face normals of the triangles touching it; `None` when the
/// anchor lies on one flat face only.
pub fn edge_direction_at(nominal: &TriMesh, anchor: &Point3, tolerance_mm: f64) -> Option<Vector3> {
    let normals: Vec<Vector3> = (0..nominal.triangles.len())
        .filter(|&t| {
            let [a, b, c] = nominal.corners(t);
            Triangle::new(a, b, c).distance_to_local_point(anchor, true) <= tolerance_mm
        })
        .map(|t| nominal.triangle_normal(t))
        .filter(|n| n.norm() > 0.5)
        .collect();
    let mut best: Option<(f64, Vector3)> = None;
    for (i, a) in normals.iter().enumerate() {
        for b in &normals[i + 1..] {
            let dot = a.dot(b);
            if dot < 0.99 && best.is_none_or(|(d, _)| dot < d) {
                best = Some((dot, a.cross(b)));
            }
        }
    }
    best.and_then(|(_, v)| v.try_normalize(1e-12))
}

/// Places damage of `kind` at `anchor` (on the nominal surface, Fn) with the
/// outward `normal` there. `size_mm` is the cavity radius, the abrasion's
/// footprint radius, the attrition's wear radius about the edge, or the
/// fracture's depth below the edge. Attrition and fracture run along the
/// edge through the anchor, found from the mesh.
pub fn place_damage(
    nominal: &TriMesh,
    kind: DamageKind,
    anchor: Point3,
    normal: Vector3,
    size_mm: f64,
) -> Result<Damage, SynthError> {
    let edge = match kind {
        DamageKind::Attrition | DamageKind::Fracture => edge_direction_at(nominal, &anchor, 1e-3),
        _ => None,
    };
    place_damage_along(kind, anchor, normal, edge, size_mm)
}

/// [`place_damage`] at a [`Site`] (whose edge direction, if any, is used).
pub fn place_damage_at(
    nominal: &TriMesh,
    kind: DamageKind,
    site: &Site,
    size_mm: f64,
) -> Result<Damage, SynthError> {
    match site.edge_direction {
        Some(edge) => place_damage_along(kind, site.anchor, site.normal, Some(edge), size_mm),
        None => place_damage(nominal, kind, site.anchor, site.normal, size_mm),
    }
}

fn place_damage_along(
    kind: DamageKind,
    anchor: Point3,
    normal: Vector3,
    edge: Option<Vector3>,
    size_mm: f64,
) -> Result<Damage, SynthError> {
    if !(size_mm.is_finite() && size_mm > 0.0 && size_mm <= 100.0) {
        return Err(SynthError::InvalidParameter {
            name: "damage size_mm",
            value: size_mm,
            expected: "a size between 0 and 100 mm",
        });
    }
    if !anchor.coords.iter().all(|v| v.is_finite()) {
        return Err(SynthError::InvalidParameter {
            name: "damage anchor",
            value: anchor.coords.norm(),
            expected: "finite coordinates on the part's surface",
        });
    }
    let Some(n) = normal
        .try_normalize(1e-12)
        .filter(|n| n.iter().all(|v| v.is_finite()))
    else {
        return Err(SynthError::InvalidParameter {
            name: "damage normal",
            value: normal.norm(),
            expected: "a non-zero outward direction",
        });
    };
    // The edge must be across the normal; fall back to any such direction.
    let along = edge
        .map(|e| e - n * e.dot(&n))
        .and_then(|e| e.try_normalize(1e-6))
        .unwrap_or_else(|| any_perpendicular(&n));
    let solid = match kind {
        DamageKind::Cavity => RemovalSolid::Sphere {
            // Slightly below the face, so the pit is deeper than a hemisphere.
            centre: anchor - n * (0.25 * size_mm),
            radius_mm: size_mm,
        },
        DamageKind::Abrasion => {
            // A flat oblate ellipsoid dipping `depth` into the face over a
            // footprint of radius `size_mm`.
            let depth = (0.1 * size_mm).clamp(0.5, 1.5);
            let c = 4.0 * depth;
            let h = c - depth;
            let a = size_mm / (1.0 - (h / c).powi(2)).sqrt();
            let rotation = nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &n)
                .unwrap_or_else(|| {
                    nalgebra::UnitQuaternion::from_axis_angle(
                        &Vector3::x_axis(),
                        std::f64::consts::PI,
                    )
                });
            RemovalSolid::Ellipsoid {
                nominal_from_local: Isometry3::from_parts((anchor + n * h).coords.into(), rotation),
                semi_axes_mm: Vector3::new(a, a, c),
            }
        }
        DamageKind::Attrition => RemovalSolid::Capsule {
            a: anchor - along * (2.0 * size_mm),
            b: anchor + along * (2.0 * size_mm),
            radius_mm: size_mm,
        },
        DamageKind::Fracture => {
            // Tilt the break a little about the edge so it is not the bisector.
            let tilt = nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(along),
                12f64.to_radians(),
            );
            RemovalSolid::CutBall {
                centre: anchor,
                radius_mm: 2.5 * size_mm,
                plane_point: anchor - n * size_mm,
                plane_normal: tilt * n,
            }
        }
    };
    Ok(Damage {
        kind,
        anchor,
        normal: n,
        size_mm,
        solids: vec![solid],
    })
}

/// A ray's first hit on the damaged part's surface (Fn).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the ray, mm.
    pub t: f64,
    pub point: Point3,
    /// Outward normal of the damaged part there (unit).
    pub normal: Vector3,
    /// The hit is on a removal-solid boundary (a damaged surface).
    pub damaged: bool,
}

/// A nominal part and the damage done to it.
#[derive(Clone)]
pub struct DamagedPart {
    nominal: TriMesh,
    damages: Vec<Damage>,
    shape: ParryMesh,
}

impl std::fmt::Debug for DamagedPart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DamagedPart")
            .field("triangles", &self.nominal.triangles.len())
            .field("damages", &self.damages)
            .finish()
    }
}

/// Events beyond this many along one ray mean a broken mesh; stop there.
const MAX_RAY_EVENTS: usize = 256;
/// How far past a surface crossing the next cast starts, mm.
const RAY_STEP_MM: f64 = 1e-7;

impl DamagedPart {
    /// `nominal` must be closed and outward-oriented (see [`TriMesh::topology`]).
    pub fn new(nominal: TriMesh, damages: Vec<Damage>) -> Result<DamagedPart, SynthError> {
        let topo = nominal.topology();
        if !topo.is_watertight() || !nominal.max_index_ok() {
            return Err(SynthError::NotASolid {
                reason: format!("{topo:?}"),
            });
        }
        let volume = nominal.signed_volume();
        if volume.is_nan() || volume <= 0.0 {
            return Err(SynthError::NotASolid {
                reason: format!("enclosed volume {volume} mm³ (inward-facing triangles?)"),
            });
        }
        // Pseudo-normals make point containment exact for a closed mesh.
        let shape = ParryMesh::with_flags(
            nominal.vertices.clone(),
            nominal.triangles.clone(),
            TriMeshFlags::ORIENTED,
        )
        .map_err(|e| SynthError::NotASolid {
            reason: e.to_string(),
        })?;
        Ok(DamagedPart {
            nominal,
            damages,
            shape,
        })
    }

    pub fn nominal(&self) -> &TriMesh {
        &self.nominal
    }

    pub fn damages(&self) -> &[Damage] {
        &self.damages
    }

    fn solids(&self) -> impl Iterator<Item = &RemovalSolid> {
        self.damages.iter().flat_map(|d| d.solids.iter())
    }

    pub fn inside_nominal(&self, p: &Point3) -> bool {
        self.shape.contains_local_point(p)
    }

    /// Inside the nominal and inside some removal solid: material that is gone.
    pub fn removed(&self, p: &Point3) -> bool {
        self.solids().any(|s| s.contains(p)) && self.inside_nominal(p)
    }

    /// Unsigned distance to the nominal surface, mm.
    pub fn distance_to_nominal_surface(&self, p: &Point3) -> f64 {
        let proj = self.shape.project_local_point(p, false);
        (proj.point - p).norm()
    }

    /// Distance to the nearest removal-solid boundary (`None` without damage).
    pub fn distance_to_removal_boundary(&self, p: &Point3) -> Option<f64> {
        self.solids()
            .map(|s| s.boundary_distance(p))
            .min_by(f64::total_cmp)
    }

    /// The first hit of the ray `origin + t dir` (t in mm, `dir` normalised
    /// here) with the damaged part, for 0 ≤ t ≤ `max_t`.
    pub fn cast_ray(&self, origin: &Point3, dir: &Vector3, max_t: f64) -> Option<Hit> {
        let d = dir.try_normalize(1e-300)?;
        if !origin.coords.iter().chain(d.iter()).all(|v| v.is_finite()) {
            return None;
        }
        let n_tri = self.shape.indices().len() as u32;
        let mut spans: Option<Vec<Span>> = None;
        let mut t_from = 0.0;
        let mut open: Option<(f64, Option<Vector3>)> = None;
        let mut first_event = true;
        for _ in 0..MAX_RAY_EVENTS {
            if t_from > max_t {
                return None;
            }
            let ray = Ray::new(origin + d * t_from, d);
            let Some(inter) = self
                .shape
                .cast_local_ray_and_get_normal(&ray, max_t - t_from, false)
            else {
                // Leaving the range while inside counts as the end of an
                // interval at max_t.
                let (a, na) = open?;
                return self.first_in_interval(origin, &d, a, na, max_t, max_t, &mut spans);
            };
            let t = t_from + inter.time_of_impact;
            let tri = match inter.feature {
                FeatureId::Face(i) => i % n_tri,
                _ => 0,
            };
            let normal = self.shape.triangle(tri).normal().map(|n| n.into_inner());
            let entering = normal.is_some_and(|n| n.dot(&d) < 0.0);
            if entering {
                if open.is_none() {
                    open = Some((t, normal));
                }
            } else {
                match open.take() {
                    Some((a, na)) => {
                        if let Some(hit) =
                            self.first_in_interval(origin, &d, a, na, t, max_t, &mut spans)
                        {
                            return Some(hit);
                        }
                    }
                    // The origin is inside the nominal: no surface at t = 0,
                    // but a removal solid may end inside this stretch.
                    None if first_event => {
                        if let Some(hit) =
                            self.first_in_interval(origin, &d, 0.0, None, t, max_t, &mut spans)
                        {
                            return Some(hit);
                        }
                    }
                    None => {}
                }
            }
            first_event = false;
            t_from = t + RAY_STEP_MM;
        }
        None
    }

    /// The first point of the nominal stretch [a, b] not inside a removal
    /// solid, as a hit (unless it is the origin itself, `na == None`).
    #[allow(clippy::too_many_arguments)]
    fn first_in_interval(
        &self,
        origin: &Point3,
        d: &Vector3,
        a: f64,
        na: Option<Vector3>,
        b: f64,
        max_t: f64,
        spans: &mut Option<Vec<Span>>,
    ) -> Option<Hit> {
        let spans = spans.get_or_insert_with(|| {
            let mut v: Vec<Span> = self.solids().filter_map(|s| s.span(origin, d)).collect();
            v.sort_by(|x, y| x.t_in.total_cmp(&y.t_in));
            v
        });
        let (mut cur, mut normal, mut damaged) = (a, na, false);
        for s in spans.iter() {
            if s.t_out <= cur {
                continue;
            }
            if s.t_in > cur {
                break;
            }
            // The damaged surface here faces into the removed solid.
            cur = s.t_out;
            normal = Some(-s.n_out);
            damaged = true;
        }
        if cur >= b || cur > max_t {
            return None;
        }
        let normal = normal?;
        Some(Hit {
            t: cur,
            point: origin + d * cur,
            normal,
            damaged,
        })
    }

    /// Volume of nominal ∩ ∪ solids in mm³, counted on a grid of `cell_mm`
    /// cubes (cell centres sampled).
    pub fn missing_volume_mm3(&self, cell_mm: f64) -> Result<f64, SynthError> {
        if !(cell_mm.is_finite() && cell_mm > 0.0) {
            return Err(SynthError::InvalidParameter {
                name: "cell_mm",
                value: cell_mm,
                expected: "a positive grid cell size (0.1–0.5 mm is typical)",
            });
        }
        let Some(nominal_box) = self.nominal.bounding_box() else {
            return Ok(0.0);
        };
        let mut boxes = self.solids().map(RemovalSolid::bounding_box);
        let Some(first) = boxes.next() else {
            return Ok(0.0);
        };
        let all = boxes.fold(first, |acc, b| Aabb {
            min: acc.min.inf(&b.min),
            max: acc.max.sup(&b.max),
        });
        let min = all.min.sup(&nominal_box.min);
        let max = all.max.inf(&nominal_box.max);
        let extent = max - min;
        if extent.iter().any(|&e| e <= 0.0) {
            return Ok(0.0);
        }
        let counts = extent.map(|e| (e / cell_mm).ceil().max(1.0));
        let cells = counts.x * counts.y * counts.z;
        const MAX_CELLS: f64 = 2e8;
        if cells > MAX_CELLS {
            return Err(SynthError::GridTooFine {
                cells: cells as u64,
                suggest_mm: (extent.x * extent.y * extent.z / MAX_CELLS).cbrt(),
            });
        }
        let (nx, ny, nz) = (counts.x as usize, counts.y as usize, counts.z as usize);
        let inside: usize = (0..nz)
            .into_par_iter()
            .map(|k| {
                let mut n = 0;
                for j in 0..ny {
                    for i in 0..nx {
                        let p = min
                            + Vector3::new(
                                (i as f64 + 0.5) * cell_mm,
                                (j as f64 + 0.5) * cell_mm,
                                (k as f64 + 0.5) * cell_mm,
                            );
                        if self.removed(&p) {
                            n += 1;
                        }
                    }
                }
                n
            })
            .sum();
        Ok(inside as f64 * cell_mm.powi(3))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::parts::{die, PartKind, SiteHint};
    use std::f64::consts::PI;

    fn die40() -> TriMesh {
        die(40.0).expect("valid die")
    }

    #[test]
    fn sphere_cavity_centred_on_a_face_removes_half_a_sphere() {
        let r = 5.0;
        let damage = Damage {
            kind: DamageKind::Cavity,
            anchor: Point3::new(0.0, 0.0, 40.0),
            normal: Vector3::z(),
            size_mm: r,
            solids: vec![RemovalSolid::Sphere {
                centre: Point3::new(0.0, 0.0, 40.0),
                radius_mm: r,
            }],
        };
        let part = DamagedPart::new(die40(), vec![damage]).expect("solid");
        let v = part.missing_volume_mm3(0.2).expect("grid");
        let half = 2.0 / 3.0 * PI * r.powi(3);
        assert!((v - half).abs() / half < 0.02, "{v} vs {half}");
    }

    #[test]
    fn placed_cavity_removes_the_spherical_segment_below_the_face() {
        let nominal = die40();
        let site = PartKind::Die.site(SiteHint::TopFace);
        let d = place_damage(&nominal, DamageKind::Cavity, site.anchor, site.normal, 4.0)
            .expect("valid damage");
        let part = DamagedPart::new(nominal, vec![d]).expect("solid");
        let r: f64 = 4.0;
        // The cap above the face has height r - r/4.
        let h = r - 0.25 * r;
        let expected = 4.0 / 3.0 * PI * r.powi(3) - PI * h * h * (3.0 * r - h) / 3.0;
        let v = part.missing_volume_mm3(0.15).expect("grid");
        assert!((v - expected).abs() / expected < 0.02, "{v} vs {expected}");
    }

    #[test]
    fn ray_into_a_cavity_hits_its_floor_and_is_marked_damaged() {
        let nominal = die40();
        let site = PartKind::Die.site(SiteHint::TopFace);
        let d = place_damage(&nominal, DamageKind::Cavity, site.anchor, site.normal, 4.0)
            .expect("valid damage");
        let part = DamagedPart::new(nominal, vec![d]).expect("solid");
        let above = site.anchor + Vector3::new(0.0, 0.0, 100.0);
        let hit = part
            .cast_ray(&above, &-Vector3::z(), 1000.0)
            .expect("the ray hits the part");
        assert!(hit.damaged);
        assert!((hit.point.z - (40.0 - 5.0)).abs() < 1e-9, "{hit:?}");
        assert!((hit.normal - Vector3::z()).norm() < 1e-9);
        // Beside the cavity the ray hits the intact top face.
        let beside = above + Vector3::new(-10.0, 0.0, 0.0);
        let hit = part.cast_ray(&beside, &-Vector3::z(), 1000.0).expect("hit");
        assert!(!hit.damaged && (hit.point.z - 40.0).abs() < 1e-9);
        assert!((hit.normal - Vector3::z()).norm() < 1e-9);
        // Out of range and missing rays give nothing.
        assert!(part.cast_ray(&beside, &-Vector3::z(), 50.0).is_none());
        assert!(part.cast_ray(&beside, &Vector3::z(), 1000.0).is_none());
    }

    #[test]
    fn every_kind_removes_material_near_its_site_only() {
        for part_kind in PartKind::ALL {
            let nominal = part_kind.nominal();
            for (kind, hint, size) in [
                (DamageKind::Cavity, SiteHint::TopFace, 4.0),
                (DamageKind::Abrasion, SiteHint::SideFace, 8.0),
                (DamageKind::Attrition, SiteHint::TopEdge, 2.0),
                (DamageKind::Fracture, SiteHint::SideEdge, 3.0),
            ] {
                let site = part_kind.site(hint);
                let d = place_damage_at(&nominal, kind, &site, size).expect("valid");
                let part = DamagedPart::new(nominal.clone(), vec![d]).expect("solid");
                let v = part.missing_volume_mm3(0.2).expect("grid");
                let label = format!("{} on {}", kind.name(), part_kind.name());
                assert!(v > 1.0, "{label}: {v} mm³");
                assert!(v < 2000.0, "{label}: {v} mm³");
                // The anchor itself is gone (it is on the surface: step in).
                let inside = site.anchor - site.normal * 0.3;
                assert!(part.removed(&inside), "{label}");
                assert!(
                    !part.removed(&(site.anchor + site.normal * 20.0)),
                    "{label}"
                );
            }
        }
    }

    #[test]
    fn edge_direction_is_found_from_the_mesh() {
        let nominal = die40();
        let site = PartKind::Die.site(SiteHint::SideEdge);
        let e = edge_direction_at(&nominal, &site.anchor, 1e-6).expect("an edge");
        assert!(e.cross(&Vector3::z()).norm() < 1e-9, "{e}");
        let face = PartKind::Die.site(SiteHint::TopFace);
        assert!(edge_direction_at(&nominal, &face.anchor, 1e-6).is_none());
        // place_damage finds the same edge for attrition.
        let d = place_damage(
            &nominal,
            DamageKind::Attrition,
            site.anchor,
            site.normal,
            2.0,
        )
        .expect("valid");
        let RemovalSolid::Capsule { a, b, .. } = d.solids[0] else {
            panic!("attrition is a capsule: {d:?}");
        };
        assert!((b - a).normalize().cross(&Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn bad_damage_parameters_are_refused() {
        let nominal = die40();
        let p = Point3::new(0.0, 0.0, 40.0);
        for size in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(place_damage(&nominal, DamageKind::Cavity, p, Vector3::z(), size).is_err());
        }
        assert!(place_damage(&nominal, DamageKind::Cavity, p, Vector3::zeros(), 2.0).is_err());
        let mut open = nominal.clone();
        open.triangles.pop();
        assert!(matches!(
            DamagedPart::new(open, vec![]),
            Err(SynthError::NotASolid { .. })
        ));
        let part = DamagedPart::new(nominal, vec![]).expect("solid");
        assert!(part.missing_volume_mm3(0.0).is_err());
        assert_eq!(part.missing_volume_mm3(0.5).expect("grid"), 0.0);
    }
}
