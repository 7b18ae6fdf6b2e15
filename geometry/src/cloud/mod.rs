//! Point clouds: positions with optional per-point attributes, and the
//! cleaning steps of thesis §3.3 (crop, colour filter, outliers, flood fill),
//! normals (§3.8.2) and sampling.

pub mod filter;
pub mod index;
pub mod normals;
pub mod sampling;

pub use index::PointIndex;

use crate::math::{Aabb, Point3, Vector3};

/// A point cloud in one frame (the name of the variable holding it says which).
///
/// Attribute vectors, when present, have exactly one entry per point; every
/// constructor and reader keeps that invariant and [`PointCloud::validate`]
/// checks it for clouds built by hand.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Positions in millimetres.
    pub points: Vec<Point3>,
    /// Unit surface normals, pointing out of the part.
    pub normals: Option<Vec<Vector3>>,
    /// Colour as 8-bit RGB.
    pub colors: Option<Vec<[u8; 3]>>,
    /// 8-bit alpha, kept only when the source had it.
    pub alpha: Option<Vec<u8>>,
    /// Scanner confidence or quality per point (larger is better).
    pub confidence: Option<Vec<f32>>,
}

/// A cloud whose attribute vectors disagree with its point count.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("point cloud has {points} points but {attribute} has {len} entries")]
pub struct AttributeLengthMismatch {
    pub attribute: &'static str,
    pub points: usize,
    pub len: usize,
}

impl PointCloud {
    pub fn from_points(points: Vec<Point3>) -> Self {
        PointCloud {
            points,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn bounding_box(&self) -> Option<Aabb> {
        Aabb::from_points(&self.points)
    }

    /// Checks that every attribute has one entry per point.
    pub fn validate(&self) -> Result<(), AttributeLengthMismatch> {
        let n = self.points.len();
        let check = |attribute: &'static str, len: Option<usize>| match len {
            Some(len) if len != n => Err(AttributeLengthMismatch {
                attribute,
                points: n,
                len,
            }),
            _ => Ok(()),
        };
        check("normals", self.normals.as_ref().map(Vec::len))?;
        check("colors", self.colors.as_ref().map(Vec::len))?;
        check("alpha", self.alpha.as_ref().map(Vec::len))?;
        check("confidence", self.confidence.as_ref().map(Vec::len))?;
        Ok(())
    }

    /// The points at `indices`, with their attributes, in that order.
    pub fn select(&self, indices: &[usize]) -> PointCloud {
        fn pick<T: Copy>(v: &Option<Vec<T>>, indices: &[usize]) -> Option<Vec<T>> {
            v.as_ref().map(|v| indices.iter().map(|&i| v[i]).collect())
        }
        PointCloud {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            normals: pick(&self.normals, indices),
            colors: pick(&self.colors, indices),
            alpha: pick(&self.alpha, indices),
            confidence: pick(&self.confidence, indices),
        }
    }

    /// The points whose flag is set.
    pub fn filter_by(&self, keep: &[bool]) -> PointCloud {
        let indices: Vec<usize> = keep
            .iter()
            .enumerate()
            .filter(|(_, &k)| k)
            .map(|(i, _)| i)
            .collect();
        self.select(&indices)
    }

    /// Appends `other` (attributes kept only when both clouds have them).
    pub fn extend(&mut self, other: &PointCloud) {
        fn join<T: Copy>(a: &mut Option<Vec<T>>, b: &Option<Vec<T>>, was_empty: bool) {
            match (a.as_mut(), b) {
                (Some(a), Some(b)) => a.extend_from_slice(b),
                (None, Some(b)) if was_empty => *a = Some(b.clone()),
                _ => *a = None,
            }
        }
        let was_empty = self.points.is_empty();
        join(&mut self.normals, &other.normals, was_empty);
        join(&mut self.colors, &other.colors, was_empty);
        join(&mut self.alpha, &other.alpha, was_empty);
        join(&mut self.confidence, &other.confidence, was_empty);
        self.points.extend_from_slice(&other.points);
    }

    /// Applies a rigid transform to points and normals.
    pub fn transform(&mut self, target_from_source: &crate::math::Isometry3) {
        for p in &mut self.points {
            *p = target_from_source * *p;
        }
        if let Some(normals) = &mut self.normals {
            for n in normals {
                *n = target_from_source.rotation * *n;
            }
        }
    }

    /// Bytes held by the decoded arrays (used to check reader memory bounds).
    pub fn decoded_bytes(&self) -> usize {
        use std::mem::size_of;
        self.points.len() * size_of::<Point3>()
            + self
                .normals
                .as_ref()
                .map_or(0, |v| v.len() * size_of::<Vector3>())
            + self.colors.as_ref().map_or(0, |v| v.len() * 3)
            + self.alpha.as_ref().map_or(0, Vec::len)
            + self.confidence.as_ref().map_or(0, |v| v.len() * 4)
    }
}
