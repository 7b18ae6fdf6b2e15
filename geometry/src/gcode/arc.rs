//! Arc geometry: centre from I/J/K or R, the radius check, sweep, length and
//! flattening into chords.

use std::f64::consts::TAU;

use super::error::GcodeErrorKind;
use super::{CanonicalMove, MoveKind, Plane, Position};
use crate::math::Point3;

/// Everything an arc block says, converted to mm and machine coordinates.
pub(crate) struct ArcRequest {
    pub code: &'static str,
    pub plane: Plane,
    pub clockwise: bool,
    pub start: Position,
    pub end: Position,
    /// The centre from I/J/K (already absolute, machine coordinates), or None.
    pub center_uv: Option<(f64, f64)>,
    /// R word, mm.
    pub radius: Option<f64>,
    pub turns: u32,
    pub tolerance_mm: f64,
}

/// The arc's `MoveKind`, or why it cannot be cut.
pub(crate) fn resolve(req: &ArcRequest) -> Result<MoveKind, GcodeErrorKind> {
    let (u, v, w) = req.plane.axes();
    let (su, sv) = (req.start.get(u), req.start.get(v));
    let (eu, ev) = (req.end.get(u), req.end.get(v));
    let (cu, cv) = match (req.center_uv, req.radius) {
        (Some(center), _) => {
            let r_start = (su - center.0).hypot(sv - center.1);
            let r_end = (eu - center.0).hypot(ev - center.1);
            if r_start < 1e-9 {
                return Err(GcodeErrorKind::ZeroRadiusArc { code: req.code });
            }
            let off_by_mm = (r_start - r_end).abs();
            if off_by_mm > req.tolerance_mm {
                return Err(GcodeErrorKind::ArcRadiusMismatch {
                    code: req.code,
                    off_by_mm,
                });
            }
            center
        }
        (None, Some(r)) => center_from_radius(req, r, (su, sv), (eu, ev))?,
        (None, None) => return Err(GcodeErrorKind::ArcWithoutCenter { code: req.code }),
    };
    let mut center = req.start;
    center.set(u, cu);
    center.set(v, cv);
    center.set(w, req.start.get(w));
    Ok(MoveKind::Arc {
        plane: req.plane,
        center: Point3::new(center.x, center.y, center.z),
        clockwise: req.clockwise,
        turns: req.turns,
    })
}

/// RS274/NGC 3.5.3.1 radius format: the centre lies on the chord's bisector;
/// a positive R takes the arc of at most 180°, a negative R the longer one.
fn center_from_radius(
    req: &ArcRequest,
    r: f64,
    (su, sv): (f64, f64),
    (eu, ev): (f64, f64),
) -> Result<(f64, f64), GcodeErrorKind> {
    if r.abs() < 1e-9 {
        return Err(GcodeErrorKind::ZeroR { code: req.code });
    }
    let (du, dv) = (eu - su, ev - sv);
    let chord = du.hypot(dv);
    if chord < 1e-9 {
        return Err(GcodeErrorKind::FullCircleWithR { code: req.code });
    }
    let half = chord / 2.0;
    let h2 = r * r - half * half;
    let h = if h2 >= 0.0 {
        h2.sqrt()
    } else if half - r.abs() <= req.tolerance_mm {
        0.0
    } else {
        return Err(GcodeErrorKind::ArcRadiusTooSmall {
            code: req.code,
            radius_mm: r.abs(),
            half_chord_mm: half,
        });
    };
    // Left normal of the chord: the minor counter-clockwise arc has its
    // centre to the left, the minor clockwise arc to the right.
    let (nu, nv) = (-dv / chord, du / chord);
    let side = if req.clockwise { -1.0 } else { 1.0 } * r.signum();
    Ok((su + du / 2.0 + side * h * nu, sv + dv / 2.0 + side * h * nv))
}

/// Geometry of an arc move in its plane.
pub(crate) struct ArcGeometry {
    pub plane: Plane,
    pub center_uv: (f64, f64),
    pub start_angle: f64,
    /// Signed, radians: negative clockwise.
    pub sweep: f64,
    pub r_start: f64,
    pub r_end: f64,
}

pub(crate) fn geometry(m: &CanonicalMove) -> Option<ArcGeometry> {
    let MoveKind::Arc {
        plane,
        center,
        clockwise,
        turns,
    } = m.kind
    else {
        return None;
    };
    let (u, v, _) = plane.axes();
    let c = [center.x, center.y, center.z];
    let (cu, cv) = (c[u], c[v]);
    let (su, sv) = (m.start.get(u) - cu, m.start.get(v) - cv);
    let (eu, ev) = (m.end.get(u) - cu, m.end.get(v) - cv);
    let start_angle = sv.atan2(su);
    let end_angle = ev.atan2(eu);
    let mut sweep = if clockwise {
        start_angle - end_angle
    } else {
        end_angle - start_angle
    };
    sweep = sweep.rem_euclid(TAU);
    // Same start and end point: a full circle (RS274/NGC 3.5.3.2).
    if (su - eu).hypot(sv - ev) < 1e-9 {
        sweep = TAU;
    }
    sweep += f64::from(turns.saturating_sub(1)) * TAU;
    if clockwise {
        sweep = -sweep;
    }
    Some(ArcGeometry {
        plane,
        center_uv: (cu, cv),
        start_angle,
        sweep,
        r_start: su.hypot(sv),
        r_end: eu.hypot(ev),
    })
}

/// Helical arc length of the linear axes, mm.
pub(crate) fn arc_length(m: &CanonicalMove) -> f64 {
    let Some(g) = geometry(m) else {
        return m.start.linear_distance(&m.end);
    };
    let (_, _, w) = g.plane.axes();
    let planar = g.sweep.abs() * (g.r_start + g.r_end) / 2.0;
    planar.hypot(m.end.get(w) - m.start.get(w))
}

/// Most chords one arc may become; a tolerance that needs more is a mistake.
const MAX_SEGMENTS_PER_ARC: f64 = 1.0e6;

/// Replaces every arc by feed moves whose chords stay within
/// `chord_tolerance_mm` of the true arc (sagitta); other moves pass through.
/// The normal axis and A/B change linearly along the arc (helix).
pub fn flatten_arcs(
    moves: &[CanonicalMove],
    chord_tolerance_mm: f64,
) -> Result<Vec<CanonicalMove>, FlattenError> {
    if !(chord_tolerance_mm.is_finite() && chord_tolerance_mm > 0.0) {
        return Err(FlattenError::BadTolerance(chord_tolerance_mm));
    }
    let mut out = Vec::with_capacity(moves.len());
    for m in moves {
        let Some(g) = geometry(m) else {
            out.push(*m);
            continue;
        };
        let r = g.r_start.max(g.r_end);
        // Sagitta s = r (1 - cos(θ/2)) ≤ tol  ⇒  θ ≤ 2 acos(1 - tol / r).
        let max_step = if chord_tolerance_mm >= r {
            std::f64::consts::PI
        } else {
            2.0 * (1.0 - chord_tolerance_mm / r).acos()
        };
        let n = (g.sweep.abs() / max_step).ceil().max(1.0);
        if n > MAX_SEGMENTS_PER_ARC {
            return Err(FlattenError::TooManySegments {
                line: m.line,
                tolerance_mm: chord_tolerance_mm,
            });
        }
        let n = n as usize;
        let (u, v, w) = g.plane.axes();
        let mut prev = m.start;
        for i in 1..=n {
            let t = i as f64 / n as f64;
            let p = if i == n {
                m.end
            } else {
                let angle = g.start_angle + g.sweep * t;
                let radius = g.r_start + (g.r_end - g.r_start) * t;
                let mut p = m.start;
                p.set(u, g.center_uv.0 + radius * angle.cos());
                p.set(v, g.center_uv.1 + radius * angle.sin());
                p.set(w, lerp(m.start.get(w), m.end.get(w), t));
                p.a = lerp(m.start.a, m.end.a, t);
                p.b = lerp(m.start.b, m.end.b, t);
                p
            };
            out.push(CanonicalMove {
                kind: MoveKind::Feed,
                start: prev,
                end: p,
                feed_mm_per_min: m.feed_mm_per_min,
                line: m.line,
            });
            prev = p;
        }
    }
    Ok(out)
}

fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// Why arcs could not be flattened.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FlattenError {
    #[error("chord tolerance {0} mm must be a positive number")]
    BadTolerance(f64),
    #[error("line {line}: chord tolerance {tolerance_mm} mm would cut this arc into more than a million chords; use a coarser tolerance")]
    TooManySegments { line: usize, tolerance_mm: f64 },
}
