//! Cleaning a merged scan (thesis §3.3.1): crop to the working volume, drop
//! the black fixture by colour, remove reflection outliers, keep the part by
//! flood fill, and thin to a voxel grid.

use std::collections::HashMap;

use rayon::prelude::*;

use super::{PointCloud, PointIndex};
use crate::math::{Point3, Vector3};

/// The working volume: above the fixture plate and inside the table's reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkVolume {
    /// Points at or below this height (mm, F0) are the plate or below it.
    pub min_z_mm: f64,
    /// Points above this height are not on the part.
    pub max_z_mm: f64,
    /// Centre of the table (the yaw axis) in F0.
    pub table_centre: Point3,
    /// Points farther than this from the yaw axis (horizontally) are outside reach.
    pub reach_radius_mm: f64,
}

/// Flags the points inside the working volume.
pub fn crop(cloud: &PointCloud, volume: &WorkVolume) -> Vec<bool> {
    cloud
        .points
        .par_iter()
        .map(|p| {
            let dx = p.x - volume.table_centre.x;
            let dy = p.y - volume.table_centre.y;
            p.z > volume.min_z_mm
                && p.z <= volume.max_z_mm
                && dx * dx + dy * dy <= volume.reach_radius_mm.powi(2)
        })
        .collect()
}

/// Brightness of an 8-bit RGB colour as its Euclidean norm scaled to 0..1.
pub fn rgb_norm(c: [u8; 3]) -> f64 {
    let [r, g, b] = c.map(f64::from);
    (r * r + g * g + b * b).sqrt() / (255.0 * 3f64.sqrt())
}

/// Flags points bright enough to be the (white-painted) part; the chucks and
/// plate are black. A cloud without colour keeps every point.
pub fn bright_enough(cloud: &PointCloud, min_rgb_norm: f64) -> Vec<bool> {
    match &cloud.colors {
        Some(colors) => colors
            .par_iter()
            .map(|&c| rgb_norm(c) >= min_rgb_norm)
            .collect(),
        None => vec![true; cloud.len()],
    }
}

/// Flags points with at least `min_neighbours` others within `radius_mm`:
/// reflections are isolated, the surface is dense.
pub fn dense_enough(
    points: &[Point3],
    index: &PointIndex,
    radius_mm: f64,
    min_neighbours: usize,
) -> Vec<bool> {
    points
        .par_iter()
        .map(|p| index.count_within(p, radius_mm) > min_neighbours)
        .collect()
}

/// Flood fill over the neighbourhood graph (edges between points closer than
/// `radius_mm`) from `seed`: flags the connected component.
pub fn flood_fill(points: &[Point3], index: &PointIndex, seed: usize, radius_mm: f64) -> Vec<bool> {
    let mut reached = vec![false; points.len()];
    if seed >= points.len() {
        return reached;
    }
    let mut stack = vec![seed];
    reached[seed] = true;
    while let Some(i) = stack.pop() {
        for j in index.within(&points[i], radius_mm) {
            if !reached[j] {
                reached[j] = true;
                stack.push(j);
            }
        }
    }
    reached
}

/// Keeps the part: the largest connected component found by flood fill from
/// seeds whose neighbour count is typical of the scanner density (thesis
/// §3.3.1 picks one such seed; trying a few guards against a seed on a
/// stray patch of the fixture).
pub fn largest_component(points: &[Point3], index: &PointIndex, radius_mm: f64) -> Vec<bool> {
    let n = points.len();
    if n == 0 {
        return Vec::new();
    }
    // Neighbour counts on a sample give the typical density.
    let stride = (n / 2000).max(1);
    let sample: Vec<usize> = (0..n).step_by(stride).collect();
    let counts: Vec<usize> = sample
        .par_iter()
        .map(|&i| index.count_within(&points[i], radius_mm))
        .collect();
    let mut sorted = counts.clone();
    sorted.sort_unstable();
    let typical = sorted[sorted.len() / 2];
    let mut candidates: Vec<(usize, usize)> = sample
        .iter()
        .zip(&counts)
        .map(|(&i, &c)| (c.abs_diff(typical), i))
        .collect();
    candidates.sort_unstable();

    let mut best: Vec<bool> = vec![false; n];
    let mut best_size = 0;
    let mut covered = vec![false; n];
    for &(_, seed) in candidates.iter().take(8) {
        if covered[seed] {
            continue;
        }
        let component = flood_fill(points, index, seed, radius_mm);
        let size = component.iter().filter(|&&b| b).count();
        for (c, &r) in covered.iter_mut().zip(&component) {
            *c |= r;
        }
        if size > best_size {
            best_size = size;
            best = component;
        }
        if best_size * 2 > n {
            break; // A majority component cannot be beaten.
        }
    }
    best
}

/// One point per occupied voxel of edge `voxel_mm`: the centroid of its
/// points, with averaged normal and colour (a uniform density for ICP).
pub fn voxel_downsample(cloud: &PointCloud, voxel_mm: f64) -> PointCloud {
    if cloud.is_empty() || voxel_mm.is_nan() || voxel_mm <= 0.0 {
        return cloud.clone();
    }
    let inv = 1.0 / voxel_mm;
    let key = |p: &Point3| {
        [
            (p.x * inv).floor() as i64,
            (p.y * inv).floor() as i64,
            (p.z * inv).floor() as i64,
        ]
    };
    let mut slot: HashMap<[i64; 3], usize> = HashMap::new();
    let mut sums: Vec<(Vector3, Vector3, [f64; 3], f64, usize)> = Vec::new();
    for (i, p) in cloud.points.iter().enumerate() {
        let next = sums.len();
        let s = *slot.entry(key(p)).or_insert(next);
        if s == next {
            sums.push((Vector3::zeros(), Vector3::zeros(), [0.0; 3], 0.0, 0));
        }
        let entry = &mut sums[s];
        entry.0 += p.coords;
        if let Some(n) = &cloud.normals {
            entry.1 += n[i];
        }
        if let Some(c) = &cloud.colors {
            for (sum, &channel) in entry.2.iter_mut().zip(&c[i]) {
                *sum += f64::from(channel);
            }
        }
        if let Some(q) = &cloud.confidence {
            entry.3 += f64::from(q[i]);
        }
        entry.4 += 1;
    }
    let mut out = PointCloud {
        points: Vec::with_capacity(sums.len()),
        normals: cloud
            .normals
            .as_ref()
            .map(|_| Vec::with_capacity(sums.len())),
        colors: cloud
            .colors
            .as_ref()
            .map(|_| Vec::with_capacity(sums.len())),
        alpha: None,
        confidence: cloud
            .confidence
            .as_ref()
            .map(|_| Vec::with_capacity(sums.len())),
    };
    for (p, n, c, q, count) in sums {
        let k = count as f64;
        out.points.push(Point3::from(p / k));
        if let Some(normals) = &mut out.normals {
            normals.push(n.try_normalize(1e-12).unwrap_or_else(Vector3::z));
        }
        if let Some(colors) = &mut out.colors {
            colors.push(c.map(|v| (v / k).round().clamp(0.0, 255.0) as u8));
        }
        if let Some(conf) = &mut out.confidence {
            conf.push((q / k) as f32);
        }
    }
    out
}

/// Median distance from a point to its nearest neighbour, on a sample: the
/// scan's point spacing in mm.
pub fn point_spacing(points: &[Point3], index: &PointIndex) -> Option<f64> {
    if points.len() < 2 {
        return None;
    }
    let stride = (points.len() / 2000).max(1);
    let mut d: Vec<f64> = (0..points.len())
        .step_by(stride)
        .collect::<Vec<_>>()
        .par_iter()
        .filter_map(|&i| index.nearest_k(&points[i], 2).get(1).map(|r| r.1))
        .collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, step: f64, z: f64) -> Vec<Point3> {
        (0..n * n)
            .map(|i| Point3::new((i % n) as f64 * step, (i / n) as f64 * step, z))
            .collect()
    }

    #[test]
    fn outliers_and_detached_patches_are_removed() {
        let mut points = grid(40, 0.5, 5.0);
        let part = points.len();
        points.push(Point3::new(5.0, 5.0, 40.0)); // a reflection
        points.extend(grid(5, 0.5, -30.0)); // a detached patch
        let index = PointIndex::new(&points);
        let dense = dense_enough(&points, &index, 1.1, 3);
        assert!(!dense[part], "the isolated reflection goes");
        assert!(dense[..part].iter().all(|&d| d));
        let keep = largest_component(&points, &index, 0.8);
        assert_eq!(keep.iter().filter(|&&k| k).count(), part);
        assert!(keep[..part].iter().all(|&k| k));
        assert!((point_spacing(&points, &index).unwrap() - 0.5).abs() < 1e-9);
    }

    #[test]
    fn crop_and_colour_keep_the_white_part_above_the_plate() {
        let cloud = PointCloud {
            points: vec![
                Point3::new(0.0, 0.0, 5.0),
                Point3::new(0.0, 0.0, 0.1),
                Point3::new(400.0, 0.0, 5.0),
                Point3::new(1.0, 1.0, 5.0),
            ],
            colors: Some(vec![
                [230, 230, 225],
                [230, 230, 230],
                [230, 230, 230],
                [20, 20, 25],
            ]),
            ..Default::default()
        };
        let volume = WorkVolume {
            min_z_mm: 0.2,
            max_z_mm: 500.0,
            table_centre: Point3::origin(),
            reach_radius_mm: 200.0,
        };
        assert_eq!(crop(&cloud, &volume), vec![true, false, false, true]);
        assert_eq!(bright_enough(&cloud, 0.35), vec![true, true, true, false]);
    }

    #[test]
    fn voxel_grid_averages_each_cell() {
        let cloud = PointCloud {
            points: vec![
                Point3::new(0.1, 0.1, 0.1),
                Point3::new(0.3, 0.3, 0.3),
                Point3::new(1.5, 0.0, 0.0),
            ],
            normals: Some(vec![Vector3::z(), Vector3::z(), Vector3::x()]),
            ..Default::default()
        };
        let out = voxel_downsample(&cloud, 1.0);
        assert_eq!(out.len(), 2);
        assert!((out.points[0] - Point3::new(0.2, 0.2, 0.2)).norm() < 1e-12);
        assert_eq!(out.normals.unwrap()[1], Vector3::x());
    }
}
