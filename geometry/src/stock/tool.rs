//! The shapes that change the stock and the extent of one swept shape along
//! one dexel column.
//!
//! A cutter (flat end mill, ball, bull nose) is a solid of revolution about
//! its axis: the Minkowski sum of a disk of radius `R − r_c`, an axial segment
//! and a ball of radius `r_c`. Swept along a straight move at a fixed axis it
//! stays convex (a Minkowski sum of convex sets), so a dexel line meets it in
//! one interval: the whole cut of one move on one column is one interval
//! (the swept-volume formulation of dexel milling simulation, van Hook,
//! "Real-time shaded NC milling display", SIGGRAPH 1986; Müller, Surmann
//! and Kreis on tri-dexel/dexel NC simulation).
//!
//! Two ways to find that interval: a closed form when the axis is the dexel
//! direction (a 3-axis job in the stock's frame, the common case), and an
//! exact GJK ray cast on the swept shape's support function otherwise (a
//! region machined with the table turned).

use parry3d_f64::query::gjk::{cast_local_ray, VoronoiSimplex};
use parry3d_f64::query::Ray;
use parry3d_f64::shape::SupportMap;

use super::StockError;
use crate::math::{Point3, Vector3};

/// A milling cutter's cutting part (the holder is ignored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cutter {
    pub diameter_mm: f64,
    /// 0 for a flat end mill, half the diameter for a ball, between for a
    /// bull nose (torus) cutter.
    pub corner_radius_mm: f64,
    /// Tip to the end of the flutes, mm: material is removed up to there.
    pub flute_length_mm: f64,
}

impl Cutter {
    pub fn flat(diameter_mm: f64, flute_length_mm: f64) -> Cutter {
        Cutter {
            diameter_mm,
            corner_radius_mm: 0.0,
            flute_length_mm,
        }
    }

    pub fn ball(diameter_mm: f64, flute_length_mm: f64) -> Cutter {
        Cutter {
            diameter_mm,
            corner_radius_mm: diameter_mm / 2.0,
            flute_length_mm,
        }
    }

    pub fn bull_nose(diameter_mm: f64, corner_radius_mm: f64, flute_length_mm: f64) -> Cutter {
        Cutter {
            diameter_mm,
            corner_radius_mm,
            flute_length_mm,
        }
    }

    pub fn validate(&self) -> Result<(), StockError> {
        let r = self.diameter_mm / 2.0;
        if !(self.diameter_mm.is_finite() && self.diameter_mm > 0.0) {
            return Err(StockError::InvalidTool {
                name: "diameter_mm",
                value: self.diameter_mm,
                expected: "a positive cutter diameter in mm",
            });
        }
        if !(self.corner_radius_mm.is_finite()
            && self.corner_radius_mm >= 0.0
            && self.corner_radius_mm <= r + 1e-12)
        {
            return Err(StockError::InvalidTool {
                name: "corner_radius_mm",
                value: self.corner_radius_mm,
                expected: "0 (flat) up to half the diameter (ball) in mm",
            });
        }
        if !(self.flute_length_mm.is_finite()
            && self.flute_length_mm >= self.corner_radius_mm
            && self.flute_length_mm > 0.0)
        {
            return Err(StockError::InvalidTool {
                name: "flute_length_mm",
                value: self.flute_length_mm,
                expected: "a flute length in mm at least the corner radius",
            });
        }
        Ok(())
    }

    pub(crate) fn shape(&self) -> Shape {
        let r = self.diameter_mm / 2.0;
        Shape {
            radius: r,
            corner: self.corner_radius_mm.min(r),
            length: self.flute_length_mm,
            tip_offset: 0.0,
        }
    }
}

/// A PTA bead: the torch's arc-on moves lay metal of this cross-section on
/// the surface `standoff_mm` below the torch tip (the twin's model,
/// `toolpath/verify.rs`: bead from torch − standoff to that + layer height).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bead {
    pub width_mm: f64,
    pub layer_height_mm: f64,
    pub standoff_mm: f64,
}

impl Bead {
    pub fn validate(&self) -> Result<(), StockError> {
        for (name, value, expected) in [
            (
                "bead width_mm",
                self.width_mm,
                "a positive bead width in mm",
            ),
            (
                "bead layer_height_mm",
                self.layer_height_mm,
                "a positive layer height in mm",
            ),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(StockError::InvalidTool {
                    name,
                    value,
                    expected,
                });
            }
        }
        if !(self.standoff_mm.is_finite() && self.standoff_mm >= 0.0) {
            return Err(StockError::InvalidTool {
                name: "bead standoff_mm",
                value: self.standoff_mm,
                expected: "a torch standoff ≥ 0 mm",
            });
        }
        Ok(())
    }

    /// A flat cylinder of the bead's width and height, its bottom the
    /// standoff below the torch: swept along a move its cross-section is
    /// width × layer height.
    pub(crate) fn shape(&self) -> Shape {
        Shape {
            radius: self.width_mm / 2.0,
            corner: 0.0,
            length: self.layer_height_mm,
            tip_offset: -self.standoff_mm,
        }
    }
}

/// A solid of revolution about `axis`: radius `radius`, rounded by `corner`
/// at its lower end, `length` long from its tip, the tip `tip_offset` along
/// the axis from the programmed point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Shape {
    pub radius: f64,
    pub corner: f64,
    pub length: f64,
    pub tip_offset: f64,
}

impl Shape {
    /// Height of the lower surface above the tip at distance `r` from the
    /// axis (r ≤ radius).
    fn profile(&self, r: f64) -> f64 {
        let flat = self.radius - self.corner;
        if r <= flat {
            0.0
        } else {
            let x = r - flat;
            self.corner - (self.corner * self.corner - x * x).max(0.0).sqrt()
        }
    }
}

/// One straight move of a shape at a fixed axis, tips from `p0` to `p1`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sweep {
    pub p0: Point3,
    pub p1: Point3,
    /// Unit, from the tip towards the shank.
    pub axis: Vector3,
    pub shape: Shape,
    /// The axis is the dexel direction (+z) to 1e-9.
    pub vertical: bool,
}

impl Sweep {
    pub fn new(from: Point3, to: Point3, axis: Vector3, shape: Shape) -> Sweep {
        let off = axis * shape.tip_offset;
        Sweep {
            p0: from + off,
            p1: to + off,
            axis,
            shape,
            vertical: (axis - Vector3::z()).norm() < 1e-9,
        }
    }

    /// The axis-aligned box around the swept shape.
    pub fn bounds(&self) -> (Point3, Point3) {
        let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut hi = -lo;
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = 1.0;
            hi[k] = self.local_support_point(&e)[k];
            lo[k] = self.local_support_point(&-e)[k];
        }
        (lo, hi)
    }

    /// The interval of z where the swept shape meets the vertical line
    /// through (x, y), if it does.
    pub fn column(&self, x: f64, y: f64, simplex: &mut VoronoiSimplex) -> Option<(f64, f64)> {
        if self.vertical {
            self.column_vertical(x, y)
        } else {
            self.column_gjk(x, y, simplex)
        }
    }

    /// Closed form for an axis along +z: the tool at parameter s covers
    /// [z(s) + profile(r(s)), z(s) + length] where r(s) ≤ radius; r(s) is
    /// convex in s and the profile convex and increasing, so the lower end
    /// is a convex function of s (one minimum) and the upper end linear.
    fn column_vertical(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let s = &self.shape;
        let (ax, ay) = (self.p0.x - x, self.p0.y - y);
        let (dx, dy) = (self.p1.x - self.p0.x, self.p1.y - self.p0.y);
        let dd = dx * dx + dy * dy;
        let r2 = s.radius * s.radius;
        let (s_lo, s_hi, s_near) = if dd < 1e-18 {
            if ax * ax + ay * ay > r2 {
                return None;
            }
            (0.0, 1.0, 0.0)
        } else {
            let s_star = -(ax * dx + ay * dy) / dd;
            let (cx, cy) = (ax + s_star * dx, ay + s_star * dy);
            let rmin2 = cx * cx + cy * cy;
            if rmin2 > r2 {
                return None;
            }
            let half = ((r2 - rmin2) / dd).sqrt();
            let lo = (s_star - half).max(0.0);
            let hi = (s_star + half).min(1.0);
            if lo > hi {
                return None;
            }
            (lo, hi, s_star.clamp(lo, hi))
        };
        let z = |t: f64| self.p0.z + t * (self.p1.z - self.p0.z);
        let r = |t: f64| {
            let (px, py) = (ax + t * dx, ay + t * dy);
            (px * px + py * py).sqrt().min(s.radius)
        };
        let bottom_at = |t: f64| z(t) + s.profile(r(t));
        let top = z(s_lo).max(z(s_hi)) + s.length;
        let bottom = if s.corner == 0.0 {
            z(s_lo).min(z(s_hi))
        } else if (self.p1.z - self.p0.z).abs() < 1e-12 {
            bottom_at(s_near)
        } else {
            golden_min(bottom_at, s_lo, s_hi)
                .min(bottom_at(s_lo))
                .min(bottom_at(s_hi))
        };
        Some((bottom, top))
    }

    /// The exact interval by two GJK ray casts on the swept shape's support
    /// function (one from below, one from above).
    fn column_gjk(&self, x: f64, y: f64, simplex: &mut VoronoiSimplex) -> Option<(f64, f64)> {
        let (lo, hi) = self.bounds();
        if x < lo.x || x > hi.x || y < lo.y || y > hi.y {
            return None;
        }
        let span = hi.z - lo.z + 2.0;
        let up = Ray::new(Point3::new(x, y, lo.z - 1.0), Vector3::z());
        let start = self.local_support_point(&-Vector3::z());
        simplex.reset(parry3d_f64::query::gjk::CSOPoint::single_point(
            start - up.origin.coords,
        ));
        let (t_up, _) = cast_local_ray(self, simplex, &up, span)?;
        let down = Ray::new(Point3::new(x, y, hi.z + 1.0), -Vector3::z());
        let start = self.local_support_point(&Vector3::z());
        simplex.reset(parry3d_f64::query::gjk::CSOPoint::single_point(
            start - down.origin.coords,
        ));
        let (t_down, _) = cast_local_ray(self, simplex, &down, span)?;
        let (z0, z1) = (lo.z - 1.0 + t_up, hi.z + 1.0 - t_down);
        (z0 <= z1).then_some((z0, z1))
    }
}

impl SupportMap for Sweep {
    fn local_support_point(&self, dir: &Vector3) -> Point3 {
        let s = &self.shape;
        let u = self.axis;
        let mut p = if dir.dot(&(self.p1 - self.p0)) > 0.0 {
            self.p1
        } else {
            self.p0
        };
        let radial = dir - u * dir.dot(&u);
        let rn = radial.norm();
        if rn > 1e-12 {
            p += radial * ((s.radius - s.corner) / rn);
        }
        // The axial core runs from the corner centre up; its top end is
        // rounded by the corner radius here (the flute end only).
        let axial = if dir.dot(&u) > 0.0 {
            (s.length - s.corner).max(s.corner)
        } else {
            s.corner
        };
        p += u * axial;
        let dn = dir.norm();
        if dn > 1e-12 && s.corner > 0.0 {
            p += dir * (s.corner / dn);
        }
        p
    }
}

/// The minimum of a convex function on [a, b] by golden-section search.
fn golden_min(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> f64 {
    const INV_PHI: f64 = 0.618_033_988_749_894_8;
    let mut c = b - INV_PHI * (b - a);
    let mut d = a + INV_PHI * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..48 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - INV_PHI * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + INV_PHI * (b - a);
            fd = f(d);
        }
    }
    fc.min(fd)
}
