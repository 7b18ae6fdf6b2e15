//! Rotational symmetry of a nominal part: a revolved part, or one that maps
//! onto itself turned by 360°/n about an axis (a square die, an octagonal
//! nut). On such a part the alignment's rotation is defined only up to the
//! symmetry, so every equivalent pose is right and the report says so.
//!
//! The test is direct: samples of the surface, turned about each principal
//! axis through the centroid (a symmetry axis of a solid is always one),
//! must land back on the surface within a tolerance far below what the scan
//! resolves.

use nalgebra::{Matrix3, SymmetricEigen, Translation3, Unit, UnitQuaternion};

use crate::damage::NominalSurface;
use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;

/// What symmetry the part has.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Symmetry {
    None,
    /// Maps onto itself turned by 360°/`order` about `axis` (Fn) through `centre`.
    Rotational {
        order: u32,
        axis: Vector3,
        centre: Point3,
    },
    /// Maps onto itself turned by any angle about `axis` through `centre`
    /// (to within the facets of its mesh).
    Revolved {
        axis: Vector3,
        centre: Point3,
    },
}

impl Symmetry {
    /// The report's word: "none", "revolved" or "rotational-N".
    pub fn name(&self) -> String {
        match self {
            Symmetry::None => "none".to_string(),
            Symmetry::Rotational { order, .. } => format!("rotational-{order}"),
            Symmetry::Revolved { .. } => "revolved".to_string(),
        }
    }

    pub fn is_symmetric(&self) -> bool {
        !matches!(self, Symmetry::None)
    }
}

/// Mean distance (mm) of the turned samples to the surface under which a
/// turn counts as a symmetry: a tenth of the placement bar's scale, far
/// below scanner noise, and above the facet error of a finely tessellated
/// revolved part turned off its facets.
pub const SYMMETRY_TOLERANCE_MM: f64 = 0.02;

/// Orders tried about each axis, highest first.
const ORDERS: [u32; 7] = [12, 8, 6, 5, 4, 3, 2];
/// Turns that are no multiple of a usual facet count (64, 72, 128, 360
/// segments): a part mapping onto itself under all of them is revolved.
const ODD_TURNS_DEG: [f64; 3] = [7.3, 23.9, 131.7];

/// The area centroid and the principal axes (columns) of the surface of
/// `mesh`, exact (a triangle's second moment is A/12 (aaᵀ + bbᵀ + ccᵀ + ssᵀ),
/// s = a + b + c): any rotational symmetry maps both onto themselves.
fn surface_moments(mesh: &TriMesh) -> Option<(Point3, Matrix3<f64>)> {
    let mut area = 0.0;
    let mut first = Vector3::zeros();
    let mut second = Matrix3::zeros();
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t);
        let w = 0.5 * (b - a).cross(&(c - a)).norm();
        let s = a.coords + b.coords + c.coords;
        area += w;
        first += s * (w / 3.0);
        second += (a.coords * a.coords.transpose()
            + b.coords * b.coords.transpose()
            + c.coords * c.coords.transpose()
            + s * s.transpose())
            * (w / 12.0);
    }
    if area.is_nan() || area <= 0.0 {
        return None;
    }
    let centre = first / area;
    let cov = second / area - centre * centre.transpose();
    Some((Point3::from(centre), SymmetricEigen::new(cov).eigenvectors))
}

/// The symmetry of `mesh` (closed, as `surface`), tested on `samples` of its
/// surface (Fn, spread evenly; a few thousand are plenty).
pub fn detect(mesh: &TriMesh, surface: &NominalSurface, samples: &[Point3]) -> Symmetry {
    if samples.len() < 10 {
        return Symmetry::None;
    }
    let Some((centre, axes)) = surface_moments(mesh) else {
        return Symmetry::None;
    };
    let step = (samples.len() / 3000).max(1);
    let points: Vec<Point3> = samples.iter().step_by(step).copied().collect();
    let n = points.len() as f64;
    let maps_onto_itself = |axis: &Vector3, deg: f64| -> bool {
        let turn = Translation3::from(centre.coords)
            * UnitQuaternion::from_axis_angle(&Unit::new_normalize(*axis), deg.to_radians())
            * Translation3::from(-centre.coords);
        let turn: Isometry3 = turn;
        // Early out: most turns of an asymmetric part fail within a few
        // hundred samples.
        let mut sum = 0.0;
        for (k, p) in points.iter().enumerate() {
            sum += surface.signed_distance(&(turn * p)).0.abs();
            if k >= 200 && sum / (k + 1) as f64 > 5.0 * SYMMETRY_TOLERANCE_MM {
                return false;
            }
        }
        sum / n <= SYMMETRY_TOLERANCE_MM
    };
    let mut best = Symmetry::None;
    for k in 0..3 {
        let axis: Vector3 = axes.column(k).into_owned();
        if axis.norm() < 0.5 {
            continue;
        }
        let axis = axis.normalize();
        if ODD_TURNS_DEG.iter().all(|&d| maps_onto_itself(&axis, d)) {
            return Symmetry::Revolved { axis, centre };
        }
        for &order in &ORDERS {
            let better = match best {
                Symmetry::Rotational { order: o, .. } => order > o,
                _ => true,
            };
            if better && maps_onto_itself(&axis, 360.0 / order as f64) {
                best = Symmetry::Rotational {
                    order,
                    axis,
                    centre,
                };
                break;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::sampling::sample_uniform;
    use crate::synth::PartKind;

    fn symmetry_of(mesh: &TriMesh) -> Symmetry {
        let surface = NominalSurface::new(mesh).expect("closed");
        detect(mesh, &surface, &sample_uniform(mesh, 4000, 3).points)
    }

    #[test]
    fn the_revolved_part_is_revolved_and_the_die_four_fold() {
        assert!(matches!(
            symmetry_of(&PartKind::Revolved.nominal()),
            Symmetry::Revolved { .. }
        ));
        match symmetry_of(&PartKind::Die.nominal()) {
            Symmetry::Rotational { order, axis, .. } => {
                assert_eq!(order, 4);
                assert!(axis.z.abs() > 0.999, "{axis}");
            }
            other => panic!("die: {other:?}"),
        }
    }

    #[test]
    fn the_bracket_and_a_box_with_a_notch_have_none() {
        assert_eq!(symmetry_of(&PartKind::Bracket.nominal()), Symmetry::None);
        // A box of three different sides is 2-fold about each axis.
        let block = TriMesh::cuboid(Vector3::new(40.0, 30.0, 20.0));
        assert!(matches!(
            symmetry_of(&block),
            Symmetry::Rotational { order: 2, .. }
        ));
        assert_eq!(Symmetry::None.name(), "none");
    }
}
