//! Few moves for a dense path: the planners sample every pass at the
//! planning grid (0.1 mm) so that each tip position is the exact
//! drop-cutter height; posted as is, a pass is one block per sample and a
//! program runs to hundreds of thousands of blocks whose time is spent in
//! the controller's block overhead and exact stops, not in the cut. Here a
//! run of samples becomes one straight move while every sample it skips
//! lies within a chord tolerance of it, and one circular move (G2/G3 in the
//! XY plane) where a level run lies on a circle — the tolerance-band
//! polyline fitting of CAM post-processors (Yeh & Hsu, "Adaptive-feedrate
//! interpolation for parametric curves", CAD 2002, §2; arcs as in
//! Meek & Walton, "Approximating smooth planar curves by arc splines",
//! J. Comput. Appl. Math. 1995).
//!
//! A fitted move may never pass under the lowest height the tool is
//! allowed at (the drop-cutter height over the prepared part): when the
//! caller gives that `floor`, each move is checked against it between the
//! samples it replaces and shortened until it holds.

use crate::math::Point3;

/// Shortest move a program may contain, mm: 1 µm, ten times the post's
/// 0.1 µm word resolution. Shorter blocks are below what the cell's axes
/// resolve; a controller executes them as stops.
pub(crate) const MIN_SEGMENT_MM: f64 = 0.001;

/// Longest run of samples one move is tried over (bounds the fitting cost).
const MAX_RUN: usize = 600;

/// One fitted move, ending at `end`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Seg {
    Line(Point3),
    /// Level arc in the XY plane about `center` (its z unused).
    Arc {
        end: Point3,
        center: Point3,
        ccw: bool,
    },
}

impl Seg {
    pub fn end(&self) -> Point3 {
        match self {
            Seg::Line(p) => *p,
            Seg::Arc { end, .. } => *end,
        }
    }
}

/// Tolerances of a fit, mm.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tol {
    /// Largest distance of a skipped sample from the move replacing it.
    pub chord: f64,
    /// How far a move may pass under the floor (at the samples it skips
    /// and between them).
    pub below_floor: f64,
    pub arcs: bool,
}

/// Drops samples closer than [`MIN_SEGMENT_MM`] to the previous kept one
/// (the last sample is kept and replaces a too-close predecessor).
pub(crate) fn drop_short(pts: &[Point3]) -> Vec<Point3> {
    let mut out: Vec<Point3> = Vec::with_capacity(pts.len());
    for (k, p) in pts.iter().enumerate() {
        let close = out.last().is_some_and(|q| (p - q).norm() < MIN_SEGMENT_MM);
        if !close {
            out.push(*p);
        } else if k + 1 == pts.len() && out.len() > 1 {
            let n = out.len();
            out[n - 1] = *p;
        }
    }
    out
}

/// The moves from `pts[0]` through the rest of `pts`.
pub(crate) fn fit(pts: &[Point3], tol: Tol, floor: Option<&dyn Fn(f64, f64) -> f64>) -> Vec<Seg> {
    let pts = drop_short(pts);
    let n = pts.len();
    let mut out = Vec::new();
    let mut i = 0;
    while i + 1 < n {
        let mut j = longest_line(&pts, i, tol.chord);
        let arc = if tol.arcs {
            longest_arc(&pts, i, tol.chord)
        } else {
            None
        };
        let mut emitted = false;
        if let Some((k, center, ccw)) = arc {
            if k > j {
                // Shrink until it clears the floor (or give up on the arc).
                let mut k = k;
                while k >= i + 3 {
                    let c = circle(pts[i], pts[(i + k) / 2], pts[k]).map(|(c, _)| c);
                    let c = c.unwrap_or(center);
                    if floor.is_none_or(|f| arc_clears(&pts, i, k, c, tol.below_floor, f)) {
                        out.push(Seg::Arc {
                            end: pts[k],
                            center: Point3::new(c.0, c.1, pts[i].z),
                            ccw,
                        });
                        i = k;
                        emitted = true;
                        break;
                    }
                    k = i + (k - i) / 2;
                }
            }
        }
        if emitted {
            continue;
        }
        if let Some(f) = floor {
            while j > i + 1 && !line_clears(&pts, i, j, tol.below_floor, f) {
                j = i + (j - i) / 2;
            }
        }
        out.push(Seg::Line(pts[j]));
        i = j;
    }
    out
}

fn seg_distance(a: &Point3, b: &Point3, p: &Point3) -> (f64, Point3) {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = a + ab * t;
    ((p - q).norm(), q)
}

/// Largest `j` such that every sample between `i` and `j` lies within
/// `chord` of the segment `i → j` (greedy: stops at the first failure).
fn longest_line(p: &[Point3], i: usize, chord: f64) -> usize {
    let mut best = i + 1;
    let last = (p.len() - 1).min(i + MAX_RUN);
    let mut j = i + 2;
    while j <= last {
        let ok = (i + 1..j).all(|m| seg_distance(&p[i], &p[j], &p[m]).0 <= chord);
        if !ok {
            break;
        }
        best = j;
        j += 1;
    }
    best
}

/// The straight move `i → j` stays above `floor − below` at each skipped
/// sample's foot on it and half-way between consecutive feet.
fn line_clears(
    p: &[Point3],
    i: usize,
    j: usize,
    below: f64,
    floor: &dyn Fn(f64, f64) -> f64,
) -> bool {
    let mut prev = p[i];
    for m in i + 1..=j {
        let q = if m == j {
            p[j]
        } else {
            seg_distance(&p[i], &p[j], &p[m]).1
        };
        let mid = Point3::from((prev.coords + q.coords) / 2.0);
        for c in [mid, q] {
            if c.z < floor(c.x, c.y) - below {
                return false;
            }
        }
        prev = q;
    }
    true
}

/// Centre and radius of the circle through three points (xy).
fn circle(a: Point3, b: Point3, c: Point3) -> Option<((f64, f64), f64)> {
    let (ax, ay, bx, by, cx, cy) = (a.x, a.y, b.x, b.y, c.x, c.y);
    let d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by));
    if d.abs() < 1e-12 {
        return None;
    }
    let (a2, b2, c2) = (ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy);
    let ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d;
    let uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d;
    Some(((ux, uy), (ax - ux).hypot(ay - uy)))
}

/// Signed angle from `a` to `b` about `c`, in (−π, π].
fn turn(c: (f64, f64), a: &Point3, b: &Point3) -> f64 {
    let (ux, uy) = (a.x - c.0, a.y - c.1);
    let (vx, vy) = (b.x - c.0, b.y - c.1);
    (ux * vy - uy * vx).atan2(ux * vx + uy * vy)
}

/// Whether samples `i..=k` lie on one level arc within `chord`, turning one
/// way by less than a full turn; returns the centre and the sense.
fn arc_fits(p: &[Point3], i: usize, k: usize, chord: f64) -> Option<((f64, f64), bool)> {
    let z = p[i].z;
    let (c, r) = circle(p[i], p[(i + k) / 2], p[k])?;
    if !(0.2..=500.0).contains(&r) {
        return None;
    }
    let mut total = 0.0;
    let mut sense = 0.0f64;
    for m in i..=k {
        let q = &p[m];
        if (q.z - z).abs() > 1e-7 || ((q.x - c.0).hypot(q.y - c.1) - r).abs() > chord {
            return None;
        }
        if m > i {
            let t = turn(c, &p[m - 1], q);
            if t.abs() > std::f64::consts::FRAC_PI_4 {
                return None;
            }
            if sense == 0.0 {
                sense = t.signum();
            } else if t * sense <= 0.0 {
                return None;
            }
            total += t;
            // The chord between samples bulges from the arc by its sagitta.
            let s = (p[m - 1] - q).norm();
            if s * s / (8.0 * r) > chord {
                return None;
            }
        }
    }
    if total.abs() > 1.9 * std::f64::consts::PI {
        return None;
    }
    Some((c, total > 0.0))
}

/// Longest arc from `i` (at least three spans), if any.
fn longest_arc(p: &[Point3], i: usize, chord: f64) -> Option<(usize, (f64, f64), bool)> {
    let last = (p.len() - 1).min(i + MAX_RUN);
    let mut best = None;
    let mut k = i + 3;
    while k <= last {
        match arc_fits(p, i, k, chord) {
            Some((c, ccw)) => best = Some((k, c, ccw)),
            None => break,
        }
        k += 1;
    }
    best
}

/// The arc from `i` to `k` about `c` stays above `floor − below` at every
/// sample's angle and half-way between them.
fn arc_clears(
    p: &[Point3],
    i: usize,
    k: usize,
    c: (f64, f64),
    below: f64,
    floor: &dyn Fn(f64, f64) -> f64,
) -> bool {
    let r = (p[i].x - c.0).hypot(p[i].y - c.1);
    let z = p[i].z;
    let a0 = (p[i].y - c.1).atan2(p[i].x - c.0);
    let mut angle = a0;
    for m in i + 1..=k {
        let t = turn(c, &p[m - 1], &p[m]);
        for f in [0.5, 1.0] {
            let a = angle + t * f;
            let (x, y) = (c.0 + r * a.cos(), c.1 + r * a.sin());
            if z < floor(x, y) - below {
                return false;
            }
        }
        angle += t;
    }
    true
}

/// Points along an arc move (for simulating it), at most `step` apart.
pub(crate) fn arc_points(start: &Point3, seg: &Seg, step: f64) -> Vec<Point3> {
    let Seg::Arc { end, center, ccw } = *seg else {
        return vec![seg.end()];
    };
    let (cx, cy) = (center.x, center.y);
    let r = (start.x - cx).hypot(start.y - cy);
    let a0 = (start.y - cy).atan2(start.x - cx);
    let mut sweep = (end.y - cy).atan2(end.x - cx) - a0;
    let tau = std::f64::consts::TAU;
    if ccw {
        while sweep <= 0.0 {
            sweep += tau;
        }
    } else {
        while sweep >= 0.0 {
            sweep -= tau;
        }
    }
    let n = ((sweep.abs() * r) / step.max(1e-3)).ceil().max(1.0) as usize;
    (1..=n)
        .map(|s| {
            let t = s as f64 / n as f64;
            if s == n {
                end
            } else {
                let a = a0 + sweep * t;
                Point3::new(
                    cx + r * a.cos(),
                    cy + r * a.sin(),
                    start.z + (end.z - start.z) * t,
                )
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tol() -> Tol {
        Tol {
            chord: 0.002,
            below_floor: 0.002,
            arcs: true,
        }
    }

    #[test]
    fn a_straight_run_is_one_move_and_a_circle_is_a_few_arcs() {
        let line: Vec<Point3> = (0..=100)
            .map(|k| Point3::new(k as f64 * 0.1, 2.0, 1.0 + k as f64 * 0.001))
            .collect();
        let segs = fit(&line, tol(), None);
        assert_eq!(segs, vec![Seg::Line(line[100])]);

        let ring: Vec<Point3> = (0..=360)
            .map(|k| {
                let a = (k as f64).to_radians();
                Point3::new(5.0 * a.cos(), 5.0 * a.sin(), -1.0)
            })
            .collect();
        let segs = fit(&ring, tol(), None);
        assert!(segs.len() <= 3, "{segs:?}");
        assert!(segs.iter().all(|s| matches!(s, Seg::Arc { ccw: true, .. })));
        // Flattened back, the arcs stay on the circle.
        let mut at = ring[0];
        for s in &segs {
            for p in arc_points(&at, s, 0.05) {
                assert!((p.x.hypot(p.y) - 5.0).abs() < 1e-6);
            }
            at = s.end();
        }
        assert!((at - ring[360]).norm() < 1e-9);
    }

    #[test]
    fn a_bend_and_a_floor_keep_their_samples() {
        // A V: the corner must stay.
        let v: Vec<Point3> = (0..=20)
            .map(|k| {
                let x = k as f64 * 0.1;
                Point3::new(x, (x - 1.0).abs(), 0.0)
            })
            .collect();
        let segs = fit(&v, tol(), None);
        assert_eq!(segs.len(), 2);
        assert_eq!(segs[0].end(), v[10]);
        // A bump in the floor under a run that is otherwise straight: the
        // move may not cut through it.
        let run: Vec<Point3> = (0..=20)
            .map(|k| Point3::new(k as f64 * 0.1, 0.0, 0.0))
            .collect();
        let bump = |x: f64, _y: f64| if (x - 1.05).abs() < 0.03 { 0.01 } else { 0.0 };
        let segs = fit(&run, tol(), Some(&bump));
        assert!(segs.len() > 1, "the floor check splits the move");
        let segs = fit(&run, tol(), None);
        assert_eq!(segs.len(), 1, "without a floor it is one move");
    }

    #[test]
    fn samples_closer_than_the_resolution_are_dropped() {
        let p = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.0004, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(1.0, 1.0, 0.0),
            Point3::new(1.0, 1.0005, 0.0),
        ];
        let kept = drop_short(&p);
        // The second goes; the last replaces the fourth, too close to it.
        assert_eq!(kept, vec![p[0], p[2], p[4]]);
        for w in kept.windows(2) {
            assert!((w[1] - w[0]).norm() >= MIN_SEGMENT_MM);
        }
    }
}
