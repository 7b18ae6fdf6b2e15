//! Sampling the nominal mesh to a point density that matches the scan:
//! Poisson-disk sample elimination (Yuksel 2015, "Sample Elimination for
//! Generating Poisson Disk Sample Sets", Eurographics), as Open3D's
//! `sample_points_poisson_disk` does: draw many uniform samples, then remove
//! the most crowded one until the target count remains.

use std::collections::BinaryHeap;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::{PointCloud, PointIndex};
use crate::math::Point3;
use crate::mesh::TriMesh;

/// `n` points uniformly distributed over the surface, with the face normal
/// of each (area-weighted triangle choice, uniform barycentric coordinates).
pub fn sample_uniform(mesh: &TriMesh, n: usize, seed: u64) -> PointCloud {
    let areas: Vec<f64> = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            (b - a).cross(&(c - a)).norm() / 2.0
        })
        .collect();
    let total: f64 = areas.iter().sum();
    let mut cloud = PointCloud {
        normals: Some(Vec::with_capacity(n)),
        ..Default::default()
    };
    if total.is_nan() || total <= 0.0 || n == 0 {
        return cloud;
    }
    let mut cumulative = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a;
        cumulative.push(acc);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    cloud.points.reserve(n);
    for _ in 0..n {
        let target = rng.random::<f64>() * total;
        let t = cumulative
            .partition_point(|&c| c < target)
            .min(areas.len() - 1);
        let [a, b, c] = mesh.corners(t);
        let (r1, r2): (f64, f64) = (rng.random(), rng.random());
        let s = r1.sqrt();
        let p = a.coords * (1.0 - s) + b.coords * (s * (1.0 - r2)) + c.coords * (s * r2);
        cloud.points.push(Point3::from(p));
        if let Some(normals) = &mut cloud.normals {
            normals.push(mesh.triangle_normal(t));
        }
    }
    cloud
}

/// `n` Poisson-disk distributed samples on the surface (Yuksel 2015 with
/// the paper's defaults: 5× candidates, α = 8, β = 0.65, γ = 1.5).
pub fn sample_poisson_disk(mesh: &TriMesh, n: usize, seed: u64) -> PointCloud {
    let candidates = sample_uniform(mesh, n.saturating_mul(5), seed);
    let m = candidates.len();
    if m <= n {
        return candidates;
    }
    let area = mesh.area();
    // Eq. (5) for a 2-D domain: the largest radius n disks can have.
    let r_max = (area / (2.0 * 3f64.sqrt() * n as f64)).sqrt();
    let r_min = r_max * (1.0 - (n as f64 / m as f64).powf(1.5)) * 0.65;
    let index = PointIndex::new(&candidates.points);
    let neighbours: Vec<Vec<(usize, f64)>> = candidates
        .points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            index
                .within(p, 2.0 * r_max)
                .into_iter()
                .filter(|&j| j != i)
                .map(|j| {
                    // Eq. (2): w = (1 - d̂ / 2r_max)^α with d̂ = max(d, r_min).
                    let d = (candidates.points[j] - p).norm().max(r_min);
                    (j, (1.0 - d / (2.0 * r_max)).powi(8))
                })
                .collect()
        })
        .collect();
    let mut weight: Vec<f64> = neighbours
        .iter()
        .map(|nb| nb.iter().map(|&(_, w)| w).sum())
        .collect();
    let mut alive = vec![true; m];
    // Max-heap with lazy updates: an entry is current when its weight matches.
    let mut heap: BinaryHeap<(u64, usize)> = weight
        .iter()
        .enumerate()
        .map(|(i, &w)| (w.to_bits(), i))
        .collect();
    let mut remaining = m;
    while remaining > n {
        let Some((bits, i)) = heap.pop() else { break };
        if !alive[i] || bits != weight[i].to_bits() {
            continue;
        }
        alive[i] = false;
        remaining -= 1;
        for &(j, w) in &neighbours[i] {
            if alive[j] {
                weight[j] = (weight[j] - w).max(0.0);
                heap.push((weight[j].to_bits(), j));
            }
        }
    }
    candidates.filter_by(&alive)
}

/// Poisson-disk samples spaced about `spacing_mm` apart (the scan's spacing).
pub fn sample_with_spacing(
    mesh: &TriMesh,
    spacing_mm: f64,
    max_points: usize,
    seed: u64,
) -> PointCloud {
    let n = if spacing_mm > 0.0 {
        (mesh.area() / (spacing_mm * spacing_mm)).ceil() as usize
    } else {
        max_points
    };
    sample_poisson_disk(mesh, n.clamp(1, max_points.max(1)), seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vector3;

    fn square(size: f64) -> TriMesh {
        let v = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(size, 0.0, 0.0),
            Point3::new(size, size, 0.0),
            Point3::new(0.0, size, 0.0),
        ];
        TriMesh {
            vertices: v,
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn poisson_disk_samples_are_spread_evenly() {
        let mesh = square(50.0);
        let n = 2500;
        let uniform = sample_uniform(&mesh, n, 1);
        let poisson = sample_poisson_disk(&mesh, n, 1);
        assert_eq!(poisson.len(), n);
        assert!(poisson
            .points
            .iter()
            .all(|p| p.x >= 0.0 && p.x <= 50.0 && p.z == 0.0));
        let min_gap = |c: &PointCloud| {
            let index = PointIndex::new(&c.points);
            let mut d: Vec<f64> = c
                .points
                .iter()
                .map(|p| index.nearest_k(p, 2)[1].1)
                .collect();
            d.sort_by(f64::total_cmp);
            (d[0], d[d.len() / 100])
        };
        let (u_min, u_p1) = min_gap(&uniform);
        let (p_min, p_p1) = min_gap(&poisson);
        // Uniform random samples clump; Poisson-disk ones keep a minimum gap
        // near the ideal r_max (≈ 1.07 mm for 2500 samples on 2500 mm²).
        assert!(p_p1 > 0.65, "1st percentile gap {p_p1}");
        assert!(
            p_min > 4.0 * u_min && p_p1 > 2.0 * u_p1,
            "poisson {p_min}/{p_p1} vs uniform {u_min}/{u_p1}"
        );
    }

    #[test]
    fn sampling_is_deterministic_and_carries_face_normals() {
        let mesh = square(10.0);
        let a = sample_poisson_disk(&mesh, 100, 7);
        let b = sample_poisson_disk(&mesh, 100, 7);
        assert_eq!(a, b);
        assert!(a
            .normals
            .unwrap()
            .iter()
            .all(|n| (n - Vector3::z()).norm() < 1e-12));
    }
}
