//! Damage extraction (thesis §3.5): distances between the scan and the
//! aligned nominal both ways, a logistic classification of the missing depth,
//! region growing with hysteresis, gap filling of the missing surface, and
//! connected regions with their depth and missing volume.
//!
//! Improvements over the thesis: the per-point depth is averaged over a
//! small neighbourhood before it is classified (σ = 0.3 mm scanner noise
//! drops to ~0.05 mm over ~30 neighbours), a steep change of surface normal
//! seeds damage even where it is still shallow (cavity and fracture walls),
//! and a region's rim is recovered by growing from confident seeds into
//! neighbours that are only slightly below the nominal or tilted from it,
//! the tilt judged by the point's own normal or, as steadily as the depth,
//! by the median over its neighbourhood.

pub mod deviation;

use std::collections::VecDeque;

use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::{TriMesh as ParryMesh, TriMeshFlags};
use rayon::prelude::*;

use crate::cloud::{PointCloud, PointIndex};
use crate::math::{Aabb, Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

/// The nominal as an exact surface: signed distances by projection onto the
/// mesh (parry3d, pseudo-normal sign test), not to the nearest sample, so
/// edges and sparse sampling cause no error.
pub struct NominalSurface {
    shape: ParryMesh,
}

/// The nominal mesh cannot be used as a surface.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the nominal mesh cannot be used for distances ({0}); it must be closed and consistently oriented — repair the STL")]
pub struct NominalSurfaceError(String);

impl NominalSurface {
    pub fn new(mesh: &TriMesh) -> Result<NominalSurface, NominalSurfaceError> {
        let shape = ParryMesh::with_flags(
            mesh.vertices.clone(),
            mesh.triangles.clone(),
            TriMeshFlags::ORIENTED,
        )
        .map_err(|e| NominalSurfaceError(format!("{e:?}")))?;
        Ok(NominalSurface { shape })
    }

    /// Signed distance of a point in the nominal frame (negative inside the
    /// material) and its projection on the surface.
    pub fn signed_distance(&self, point_in_nominal: &Point3) -> (f64, Point3) {
        let proj = self.shape.project_local_point(point_in_nominal, false);
        let d = (proj.point - point_in_nominal).norm();
        let inside = proj.is_inside || self.shape.contains_local_point(point_in_nominal);
        (if inside { -d } else { d }, proj.point)
    }
}

/// Damage settings (config.toml `[damage]`); operator parameters of the
/// logistic classification keep the thesis's form p = 1 / (1 + e^(−(d − d0)/s)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DamageConfig {
    /// d0: smoothed depth below the nominal at which a point is 50% damaged (mm).
    pub depth_threshold_mm: f64,
    /// s: width of the logistic step (mm).
    pub logistic_width_mm: f64,
    /// Classified damaged when p ≥ this.
    pub probability_threshold: f64,
    /// Radius over which depths are averaged (mm).
    pub smoothing_radius_mm: f64,
    /// A scan normal this far from the nominal's (degrees) also seeds damage…
    pub normal_deviation_deg: f64,
    /// …when the smoothed depth is at least this (mm).
    pub normal_seed_depth_mm: f64,
    /// Regions grow into neighbours whose normal, or the median over their
    /// smoothing neighbourhood, is this far from the nominal's (degrees:
    /// cavity and fracture walls near the rim, the flanks of an abrasion)…
    pub grow_normal_deviation_deg: f64,
    /// …or whose smoothed depth exceeds this (mm: the shallow rim of abrasion).
    pub grow_depth_mm: f64,
    /// Regions with fewer points, or shallower than this, are noise.
    pub min_region_points: usize,
    pub min_region_depth_mm: f64,
    /// Points farther than this from the nominal are not part of it (mm).
    pub max_distance_mm: f64,
}

impl Default for DamageConfig {
    fn default() -> Self {
        DamageConfig {
            depth_threshold_mm: 0.25,
            logistic_width_mm: 0.04,
            probability_threshold: 0.5,
            smoothing_radius_mm: 1.0,
            normal_deviation_deg: 25.0,
            normal_seed_depth_mm: 0.12,
            grow_normal_deviation_deg: 7.0,
            grow_depth_mm: 0.25,
            min_region_points: 25,
            min_region_depth_mm: 0.35,
            max_distance_mm: 15.0,
        }
    }
}

/// Which of the thesis's damage kinds a region looks like, from its shape
/// against the nominal: across a convex edge it is attrition (worn round)
/// or, deep or with the nominal surface gone over a wide stretch, a
/// fracture; on one face it is a cavity when deep for its footprint, else
/// abrasion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RegionKind {
    Attrition,
    Abrasion,
    Cavity,
    Fracture,
}

impl RegionKind {
    pub fn name(self) -> &'static str {
        match self {
            RegionKind::Attrition => "attrition",
            RegionKind::Abrasion => "abrasion",
            RegionKind::Cavity => "cavity",
            RegionKind::Fracture => "fracture",
        }
    }
}

/// One connected damage site.
#[derive(Debug, Clone, PartialEq)]
pub struct DamageRegion {
    pub id: u32,
    /// Indices of its scan points.
    pub scan_points: Vec<usize>,
    /// Indices of the nominal samples over it (the missing surface).
    pub nominal_points: Vec<usize>,
    pub bbox: Aabb,
    /// Deepest smoothed depth below the nominal (mm).
    pub max_depth_mm: f64,
    /// Estimated missing volume (mm³): ∫ depth dA over the nominal.
    pub volume_mm3: f64,
    /// Area of the damaged scan surface (mm²).
    pub area_mm2: f64,
    /// Mean outward normal of the nominal over the region.
    pub mean_nominal_normal: Vector3,
    /// The kind it looks like (see [`RegionKind`]).
    pub kind: RegionKind,
}

/// Everything extraction found.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    /// Signed distance of each scan point to the nominal (mm; negative = below
    /// the nominal surface, material missing).
    pub signed_distance_mm: Vec<f64>,
    /// Smoothed depth below the nominal (mm, positive = missing).
    pub smoothed_depth_mm: Vec<f64>,
    /// Region of each scan point, if damaged.
    pub region_of: Vec<Option<u32>>,
    pub regions: Vec<DamageRegion>,
    /// Scan density (points per mm²) and that of the damaged set after gap
    /// filling (thesis Table 4.4 compares the two).
    pub scan_density_per_mm2: f64,
    pub damage_density_per_mm2: f64,
}

impl Damage {
    pub fn damaged_count(&self) -> usize {
        self.region_of.iter().filter(|r| r.is_some()).count()
    }
}

/// Extracts the damage from a cleaned scan (F0, with normals), the nominal
/// surface placed by `machine_from_nominal`, and samples of the nominal (in
/// its own frame Fn, with normals, at about the scan's spacing).
pub fn extract(
    scan: &PointCloud,
    surface: &NominalSurface,
    machine_from_nominal: &Isometry3,
    nominal_samples: &PointCloud,
    config: &DamageConfig,
) -> Damage {
    let n = scan.len();
    let mut nominal_in_machine = nominal_samples.clone();
    nominal_in_machine.transform(machine_from_nominal);
    let nominal_in_machine = &nominal_in_machine;
    let nominal_normals = nominal_in_machine.normals.as_deref().unwrap_or(&[]);
    let nominal_index = PointIndex::new(&nominal_in_machine.points);
    let scan_index = PointIndex::new(&scan.points);
    let nominal_from_machine = machine_from_nominal.inverse();

    // Scan → nominal: exact signed distance, and the projection in F0.
    let projected: Vec<(f64, Point3)> = scan
        .points
        .par_iter()
        .map(|p| {
            let (d, q) = surface.signed_distance(&(nominal_from_machine * p));
            (d, machine_from_nominal * q)
        })
        .collect();
    let signed: Vec<f64> = projected.iter().map(|r| r.0).collect();
    // The nominal sample nearest the projection (for its normal).
    let nearest: Vec<Option<(usize, f64)>> = projected
        .par_iter()
        .map(|(_, q)| nominal_index.nearest(q))
        .collect();
    let usable = |i: usize| signed[i].is_finite() && signed[i].abs() <= config.max_distance_mm;

    // Neighbourhood average of the depth (noise averaging, see module notes).
    let neighbourhoods: Vec<Vec<usize>> = scan
        .points
        .par_iter()
        .map(|p| scan_index.within(p, config.smoothing_radius_mm))
        .collect();
    let smoothed: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| {
            if !usable(i) {
                return 0.0;
            }
            let (sum, count) = neighbourhoods[i]
                .iter()
                .filter(|&&j| usable(j))
                .fold((0.0, 0usize), |(s, c), &j| (s - signed[j], c + 1));
            if count == 0 {
                0.0
            } else {
                sum / count as f64
            }
        })
        .collect();

    // Angle between scan and nominal normals (cosine; 1 where unknown).
    // At an edge the projection has two faces: take the better match among
    // the samples around it, so intact edges do not look damaged.
    let spacing = crate::cloud::filter::point_spacing(&scan.points, &scan_index).unwrap_or(0.5);
    let normal_cos: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| {
            let Some(sn) = scan.normals.as_ref().map(|v| v[i]) else {
                return 1.0;
            };
            nominal_index
                .within(&projected[i].1, 1.5 * spacing)
                .iter()
                .filter_map(|&j| nominal_normals.get(j).map(|nn| sn.dot(nn)))
                .fold(f64::NEG_INFINITY, f64::max)
                .max(if nearest[i].is_some() { -1.0 } else { 1.0 })
        })
        .collect();
    // The same cue over the neighbourhood: its median. One point's PCA
    // normal scatters by a few degrees (σ = 0.3 mm over ~0.5 mm of support),
    // so on the flank of a shallow abrasion, tilted 9–11° from the nominal,
    // single points read under the growth limit where the smoothed depth is
    // also just under its own (the angle-block abrasion lost 1% of its
    // surface that way, a ring 5.8–6.4 mm from its centre). The median is as
    // steady as the smoothed depth yet, unlike a mean, is not pulled up by a
    // minority of steep wall neighbours at a cavity's rim.
    let median_normal_cos: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut around: Vec<f64> = neighbourhoods[i]
                .iter()
                .filter(|&&j| usable(j))
                .map(|&j| normal_cos[j])
                .collect();
            if around.is_empty() {
                return normal_cos[i];
            }
            let middle = around.len() / 2;
            *around.select_nth_unstable_by(middle, f64::total_cmp).1
        })
        .collect();
    // Seeds: logistic classification of the smoothed depth, or a steep normal change.
    let cos_limit = config.normal_deviation_deg.to_radians().cos();
    let seed: Vec<bool> = (0..n)
        .into_par_iter()
        .map(|i| {
            if !usable(i) {
                return false;
            }
            let p = 1.0
                / (1.0
                    + (-(smoothed[i] - config.depth_threshold_mm) / config.logistic_width_mm)
                        .exp());
            p >= config.probability_threshold
                || (normal_cos[i] < cos_limit && smoothed[i] >= config.normal_seed_depth_mm)
        })
        .collect();

    // Grow with hysteresis into slightly-below neighbours.
    // Walls of a cavity are seen obliquely by few views and are sparser than
    // the median: link at least the smoothing radius so a site stays one region.
    let link = (2.0 * spacing).max(config.smoothing_radius_mm);
    let grow_cos = config.grow_normal_deviation_deg.to_radians().cos();
    let mut damaged = seed.clone();
    let mut queue: VecDeque<usize> = (0..n).filter(|&i| seed[i]).collect();
    while let Some(i) = queue.pop_front() {
        for j in scan_index.within(&scan.points[i], link) {
            if !damaged[j]
                && usable(j)
                && (normal_cos[j].min(median_normal_cos[j]) < grow_cos
                    || smoothed[j] > config.grow_depth_mm)
            {
                damaged[j] = true;
                queue.push_back(j);
            }
        }
    }

    // Connected components.
    let mut component = vec![u32::MAX; n];
    let mut components: Vec<Vec<usize>> = Vec::new();
    for start in 0..n {
        if !damaged[start] || component[start] != u32::MAX {
            continue;
        }
        let id = components.len() as u32;
        let mut members = vec![start];
        component[start] = id;
        let mut k = 0;
        while k < members.len() {
            let i = members[k];
            k += 1;
            for j in scan_index.within(&scan.points[i], link) {
                if damaged[j] && component[j] == u32::MAX {
                    component[j] = id;
                    members.push(j);
                }
            }
        }
        components.push(members);
    }
    // Keep real regions.
    let mut region_of: Vec<Option<u32>> = vec![None; n];
    let mut kept: Vec<Vec<usize>> = Vec::new();
    for members in components {
        let deepest = members
            .iter()
            .map(|&i| smoothed[i])
            .fold(f64::NEG_INFINITY, f64::max);
        if members.len() < config.min_region_points || deepest < config.min_region_depth_mm {
            continue;
        }
        let id = kept.len() as u32;
        for &i in &members {
            region_of[i] = Some(id);
        }
        kept.push(members);
    }
    // Per-point area of the scan surface from the local density.
    let area_of = |i: usize| -> f64 {
        let k = neighbourhoods[i].len().max(1) as f64;
        std::f64::consts::PI * config.smoothing_radius_mm.powi(2) / k
    };
    let scan_density = {
        let mut d: Vec<f64> = (0..n)
            .step_by((n / 2000).max(1))
            .map(|i| 1.0 / area_of(i))
            .collect();
        d.sort_by(f64::total_cmp);
        d.get(d.len() / 2).copied().unwrap_or(0.0)
    };

    // Nominal → scan: samples over a region with no scan point near them are
    // the missing surface (gap filling); they carry the scan's density.
    let gap = (3.0 * spacing).max(0.5);
    let uncovered: Vec<bool> = nominal_in_machine
        .points
        .par_iter()
        .map(|q| scan_index.nearest(q).is_none_or(|(_, d)| d > gap))
        .collect();

    let mut regions = Vec::with_capacity(kept.len());
    for (id, members) in kept.into_iter().enumerate() {
        let points: Vec<Point3> = members.iter().map(|&i| scan.points[i]).collect();
        let region_index = PointIndex::new(&points);
        let mut volume = 0.0;
        let mut area = 0.0;
        let mut normal_sum = Vector3::zeros();
        let mut max_depth: f64 = 0.0;
        for &i in &members {
            let a = area_of(i);
            area += a;
            max_depth = max_depth.max(smoothed[i]);
            if let Some((j, _)) = nearest[i] {
                if let Some(nn) = nominal_normals.get(j) {
                    normal_sum += nn;
                    // Projected area: the scan surface's footprint on the nominal.
                    let cos = scan.normals.as_ref().map_or(1.0, |sn| sn[i].dot(nn).abs());
                    volume += (-signed[i]).max(0.0) * a * cos;
                }
            }
        }
        let mean_normal = normal_sum.try_normalize(1e-12).unwrap_or_else(Vector3::z);
        // Uncovered nominal samples above the region's points.
        let reach = max_depth + gap;
        let nominal_points: Vec<usize> = (0..nominal_in_machine.len())
            .filter(|&j| uncovered[j])
            .filter(|&j| {
                let q = nominal_in_machine.points[j];
                let nq = nominal_normals.get(j).copied().unwrap_or_else(Vector3::z);
                region_index.nearest(&q).is_some_and(|(_, d)| d <= reach)
                    && region_index.within(&q, reach).iter().any(|&k| {
                        let v = points[k] - q;
                        let below = v.dot(&nq);
                        below < 0.0 && (v - below * nq).norm() <= gap
                    })
            })
            .collect();
        // Across an edge when the nominal's normal over it turns by more
        // than 25° from its mean somewhere.
        let edge_cos = 25f64.to_radians().cos();
        let spans_edge = members.iter().any(|&i| {
            nearest[i]
                .and_then(|(j, _)| nominal_normals.get(j))
                .is_some_and(|nn| nn.dot(&mean_normal) < edge_cos)
        });
        let footprint_radius = (area / std::f64::consts::PI).sqrt().max(1e-6);
        let kind = if spans_edge {
            if max_depth >= 1.5 || nominal_points.len() * 3 > members.len() {
                RegionKind::Fracture
            } else {
                RegionKind::Attrition
            }
        } else if max_depth / footprint_radius > 0.3 {
            RegionKind::Cavity
        } else {
            RegionKind::Abrasion
        };
        let mut all = points.clone();
        all.extend(nominal_points.iter().map(|&j| nominal_in_machine.points[j]));
        let Some(bbox) = Aabb::from_points(&all) else {
            continue;
        };
        regions.push(DamageRegion {
            id: id as u32,
            scan_points: members,
            nominal_points,
            bbox,
            max_depth_mm: max_depth,
            volume_mm3: volume,
            area_mm2: area,
            mean_nominal_normal: mean_normal,
            kind,
        });
    }
    // Density of the damaged set after gap filling: points over its area.
    let (points, area) = regions.iter().fold((0usize, 0.0), |(p, a), r| {
        let per_point = if r.scan_points.is_empty() {
            0.0
        } else {
            r.area_mm2 / r.scan_points.len() as f64
        };
        (
            p + r.scan_points.len() + r.nominal_points.len(),
            a + r.area_mm2 + r.nominal_points.len() as f64 * per_point,
        )
    });
    Damage {
        signed_distance_mm: signed,
        smoothed_depth_mm: smoothed,
        region_of,
        regions,
        scan_density_per_mm2: scan_density,
        damage_density_per_mm2: if area > 0.0 {
            points as f64 / area
        } else {
            0.0
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed box [0, size]² × [0, height], outward faces.
    fn slab(size: f64, height: f64) -> TriMesh {
        TriMesh::cuboid(Vector3::new(size, size, height))
    }

    #[test]
    fn the_flank_of_a_shallow_dish_is_grown_into_despite_noisy_normals() {
        use rand::{RngExt, SeedableRng};
        // A paraboloid dish 0.7 mm deep and 7 mm in radius in the top of a
        // slab (the shape and size of the synth abrasion): between r ≈ 5.6
        // and 6.6 mm it is 0.25–0.08 mm deep, under the depth limits, and
        // tilted 9–11°, over the 7° growth limit, but each point's normal
        // scatters by up to 4° as a PCA normal of a noisy scan does.
        let (size, height, depth, radius) = (40.0, 10.0, 0.7, 7.0);
        let nominal = slab(size, height);
        let surface = NominalSurface::new(&nominal).expect("closed slab");
        let samples = crate::cloud::sampling::sample_uniform(&nominal, 200_000, 3);
        let centre = (size / 2.0, size / 2.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (mut points, mut normals, mut true_depth) = (Vec::new(), Vec::new(), Vec::new());
        let spacing = 0.25;
        let steps = (24.0 / spacing) as usize;
        for i in 0..=steps {
            for j in 0..=steps {
                let (x, y) = (8.0 + i as f64 * spacing, 8.0 + j as f64 * spacing);
                let (dx, dy) = (x - centre.0, y - centre.1);
                let r2 = dx * dx + dy * dy;
                let d = (depth * (1.0 - r2 / (radius * radius))).max(0.0);
                // Gradient of the depth: the surface z = height − d tilts by it.
                let g = if d > 0.0 {
                    -2.0 * depth / (radius * radius)
                } else {
                    0.0
                };
                let normal = Vector3::new(g * dx, g * dy, 1.0).normalize();
                let tilt = 4f64.to_radians().tan();
                let scattered = (normal
                    + Vector3::new(
                        rng.random_range(-tilt..tilt),
                        rng.random_range(-tilt..tilt),
                        0.0,
                    ))
                .normalize();
                points.push(Point3::new(x, y, height - d));
                normals.push(scattered);
                true_depth.push(d);
            }
        }
        let scan = PointCloud {
            points,
            normals: Some(normals),
            ..Default::default()
        };
        let damage = extract(
            &scan,
            &surface,
            &Isometry3::identity(),
            &samples,
            &DamageConfig::default(),
        );
        assert_eq!(damage.regions.len(), 1, "one dish, one region");
        let missed = (0..scan.len())
            .filter(|&i| true_depth[i] >= 0.05 && damage.region_of[i].is_none())
            .count();
        let dished = true_depth.iter().filter(|&&d| d >= 0.05).count();
        assert_eq!(
            missed, 0,
            "{missed} of {dished} points ≥ 0.05 mm deep missed"
        );
        // The rim blurs by no more than the smoothing radius.
        let beyond = (0..scan.len())
            .filter(|&i| {
                let p = scan.points[i];
                let r = ((p.x - centre.0).powi(2) + (p.y - centre.1).powi(2)).sqrt();
                r > radius + DamageConfig::default().smoothing_radius_mm
                    && damage.region_of[i].is_some()
            })
            .count();
        assert_eq!(beyond, 0, "{beyond} points flagged beyond the rim");
    }

    #[test]
    fn signed_distance_is_negative_inside_the_material() {
        let part = crate::synth::PartKind::Die.nominal();
        let surface = NominalSurface::new(&part).unwrap();
        let top = part.vertices.iter().map(|v| v.z).fold(f64::MIN, f64::max);
        let (inside, _) = surface.signed_distance(&Point3::new(0.0, 0.0, top - 2.0));
        let (outside, _) = surface.signed_distance(&Point3::new(0.0, 0.0, top + 1.5));
        assert!((inside + 2.0).abs() < 1e-9, "{inside}");
        assert!((outside - 1.5).abs() < 1e-9, "{outside}");
    }
}
