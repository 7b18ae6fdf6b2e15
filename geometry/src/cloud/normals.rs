//! Normals for scans that have none (thesis §3.8.2): the smallest principal
//! axis of the k nearest neighbours, oriented consistently by propagating
//! along a minimum spanning tree of the neighbour graph (Hoppe et al. 1992,
//! "Surface reconstruction from unorganized points", §3.3), weighted by
//! 1 − |n_i · n_j| so the tree crosses flat regions first.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{Matrix3, SymmetricEigen};
use rayon::prelude::*;

use super::PointIndex;
use crate::math::{Point3, Vector3};

/// Unoriented PCA normal of each point from its `k` nearest neighbours.
pub fn pca_normals(points: &[Point3], index: &PointIndex, k: usize) -> Vec<Vector3> {
    points
        .par_iter()
        .map(|p| {
            let neighbours = index.nearest_k(p, k.max(3));
            if neighbours.len() < 3 {
                return Vector3::z();
            }
            let centroid = neighbours
                .iter()
                .fold(Vector3::zeros(), |acc, &(i, _)| acc + points[i].coords)
                / neighbours.len() as f64;
            let mut cov = Matrix3::zeros();
            for &(i, _) in &neighbours {
                let d = points[i].coords - centroid;
                cov += d * d.transpose();
            }
            let eigen = SymmetricEigen::new(cov);
            let (min_i, _) =
                eigen
                    .eigenvalues
                    .iter()
                    .enumerate()
                    .fold(
                        (0, f64::INFINITY),
                        |best, (i, &v)| if v < best.1 { (i, v) } else { best },
                    );
            let n: Vector3 = eigen.eigenvectors.column(min_i).into_owned();
            n.try_normalize(1e-12).unwrap_or_else(Vector3::z)
        })
        .collect()
}

/// Orients `normals` consistently: each connected part of the k-NN graph is
/// seeded at its highest point with the normal pointing up (+z: the top of a
/// part on the table faces the scanner), then propagated along the MST.
pub fn orient_by_mst(points: &[Point3], index: &PointIndex, normals: &mut [Vector3], k: usize) {
    let n = points.len();
    let neighbours: Vec<Vec<usize>> = points
        .par_iter()
        .map(|p| {
            index
                .nearest_k(p, k.max(2))
                .into_iter()
                .map(|r| r.0)
                .collect()
        })
        .collect();
    let mut done = vec![false; n];
    // Seeds in order of height, highest first.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| points[b].z.total_cmp(&points[a].z));
    for &seed in &order {
        if done[seed] {
            continue;
        }
        if normals[seed].z < 0.0 {
            normals[seed] = -normals[seed];
        }
        done[seed] = true;
        // Prim's algorithm on the symmetric-ish k-NN graph; weights scaled to
        // integers for a total order.
        let mut heap = BinaryHeap::new();
        let push = |heap: &mut BinaryHeap<_>, from: usize, normals: &[Vector3], done: &[bool]| {
            for &to in &neighbours[from] {
                if !done[to] {
                    let w = 1.0 - normals[from].dot(&normals[to]).abs();
                    heap.push(Reverse(((w * 1e9) as u64, from, to)));
                }
            }
        };
        push(&mut heap, seed, normals, &done);
        while let Some(Reverse((_, from, to))) = heap.pop() {
            if done[to] {
                continue;
            }
            if normals[from].dot(&normals[to]) < 0.0 {
                normals[to] = -normals[to];
            }
            done[to] = true;
            push(&mut heap, to, normals, &done);
        }
    }
}

/// Estimates and orients normals for a cloud that has none.
pub fn estimate_normals(points: &[Point3], index: &PointIndex, k: usize) -> Vec<Vector3> {
    let mut normals = pca_normals(points, index, k);
    orient_by_mst(points, index, &mut normals, k);
    normals
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_normals_point_outward_after_orientation() {
        // Fibonacci sphere, radius 20 mm.
        let n = 3000;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let points: Vec<Point3> = (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let t = golden * i as f64;
                Point3::new(20.0 * r * t.cos(), 20.0 * r * t.sin(), 20.0 * y)
            })
            .collect();
        let index = PointIndex::new(&points);
        let normals = estimate_normals(&points, &index, 12);
        let outward = points
            .iter()
            .zip(&normals)
            .filter(|(p, n)| p.coords.normalize().dot(n) > 0.95)
            .count();
        assert_eq!(
            outward, n,
            "every normal outward and within 18 degrees of the radius"
        );
    }
}
