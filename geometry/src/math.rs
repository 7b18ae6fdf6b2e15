//! The one place that names the scalar, point and transform types every other
//! module uses (the parry / nalgebra habit), so a change of precision is one edit.

/// Coordinates are f64 inside mendcell: scanner frames are f32, but merged scans
/// in the machine frame and CAD coordinates far from the origin (PDAL's
/// z = 1234567890.12345) lose millimetres in f32.
pub type Real = f64;
pub type Point3 = nalgebra::Point3<Real>;
pub type Vector3 = nalgebra::Vector3<Real>;
pub type Isometry3 = nalgebra::Isometry3<Real>;
pub type Matrix4 = nalgebra::Matrix4<Real>;

/// Axis-aligned bounding box in millimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: Point3,
    pub max: Point3,
}

impl Aabb {
    /// The box around `points`, or `None` for an empty slice.
    pub fn from_points(points: &[Point3]) -> Option<Aabb> {
        let first = points.first()?;
        let mut aabb = Aabb {
            min: *first,
            max: *first,
        };
        for p in &points[1..] {
            aabb.min = aabb.min.inf(p);
            aabb.max = aabb.max.sup(p);
        }
        Some(aabb)
    }

    pub fn extent(&self) -> Vector3 {
        self.max - self.min
    }
}
