//! Nearest-neighbour queries over a fixed set of points (kiddo's immutable
//! k-d tree). One wrapper so every algorithm asks the same questions the same
//! way, and a kiddo API change is one edit.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::math::Point3;

/// A k-d tree over points; results are indices into the slice it was built from.
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f64, 3>>,
    len: usize,
}

impl PointIndex {
    /// Builds the index. Non-finite points must not be passed (the readers
    /// reject them); an empty slice gives an index that finds nothing.
    pub fn new(points: &[Point3]) -> PointIndex {
        let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = if coords.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(&coords).ok()
        };
        PointIndex {
            tree,
            len: points.len(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.tree.is_none()
    }

    /// The nearest point: (index, distance in mm).
    pub fn nearest(&self, p: &Point3) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let hit = tree
            .query(&[p.x, p.y, p.z])
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        Some((hit.item as usize, hit.distance.sqrt()))
    }

    /// The `k` nearest points, closest first: (index, distance in mm).
    pub fn nearest_k(&self, p: &Point3, k: usize) -> Vec<(usize, f64)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(&[p.x, p.y, p.z])
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance.sqrt()))
            .collect()
    }

    /// Indices of all points within `radius_mm`, in no particular order.
    pub fn within(&self, p: &Point3, radius_mm: f64) -> Vec<usize> {
        let Some(tree) = self.tree.as_ref() else {
            return Vec::new();
        };
        tree.query(&[p.x, p.y, p.z])
            .within::<SquaredEuclidean<f64>>(radius_mm * radius_mm)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .collect()
    }

    /// How many points lie within `radius_mm`.
    pub fn count_within(&self, p: &Point3, radius_mm: f64) -> usize {
        self.within(p, radius_mm).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_agree_with_brute_force() {
        let points: Vec<Point3> = (0..500)
            .map(|i| {
                let t = i as f64;
                Point3::new((t * 0.37).sin() * 10.0, (t * 0.11).cos() * 7.0, t * 0.01)
            })
            .collect();
        let index = PointIndex::new(&points);
        let q = Point3::new(1.0, 2.0, 2.5);
        let mut brute: Vec<(usize, f64)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (p - q).norm()))
            .collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert_eq!(index.nearest(&q).unwrap().0, brute[0].0);
        let k: Vec<usize> = index.nearest_k(&q, 7).into_iter().map(|r| r.0).collect();
        assert_eq!(k, brute[..7].iter().map(|r| r.0).collect::<Vec<_>>());
        let mut within = index.within(&q, 3.0);
        within.sort();
        let mut expected: Vec<usize> = brute.iter().filter(|r| r.1 <= 3.0).map(|r| r.0).collect();
        expected.sort();
        assert_eq!(within, expected);
        assert!(PointIndex::new(&[]).nearest(&q).is_none());
    }
}
