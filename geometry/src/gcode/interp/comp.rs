//! Cutter radius compensation G41 / G42 as RS274/NGC defines it (NIST
//! RS274/NGC v3, 2.5.2.3 and 3.5.1.3) and LinuxCNC runs it: the first move
//! after G41/G42 is an entry line tangent to a circle of the tool radius
//! about its programmed end; every later move is offset by the radius to
//! the left or right of the programmed path. A convex corner gets an arc
//! about the programmed corner; at a concave corner the previous move's end
//! is pulled back to where the two offset paths meet, which is why the last
//! move is held back ("queued") until the next one is known. A corner the
//! tool cannot reach without cutting into the part is an error.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use super::super::error::GcodeErrorKind;
use super::super::{CanonicalMove, Event, MoveKind, Plane, Position};
use super::State;
use crate::math::Point3;

/// Corner angles closer than this (radians) to straight count as tangent
/// (LinuxCNC TOLERANCE_CONCAVE_CORNER).
const SMALL: f64 = 0.05;

/// Compensation in effect.
#[derive(Debug, Clone)]
pub(super) struct Comp {
    pub left: bool,
    /// Tool radius, mm (> 0; a zero radius cuts the programmed path).
    pub radius: f64,
    pub first_move: bool,
    /// The last programmed (uncompensated) point, machine coordinates.
    pub programmed: Position,
    /// Moves whose end a concave corner may still pull back: event index
    /// and, for straight feeds, the programmed direction in the plane.
    queued: Vec<(usize, (f64, f64), Option<f64>)>,
    /// Where the queued move starts, for the reversal check.
    endpoint: Option<(f64, f64)>,
}

impl Comp {
    pub fn new(left: bool, radius: f64, at: Position) -> Comp {
        Comp {
            left,
            radius,
            first_move: true,
            programmed: at,
            queued: Vec::new(),
            endpoint: None,
        }
    }
}

/// Signed sweep from (x1, y1) to (x2, y2) about the centre, `turn` as in
/// RS274/NGC (+n counter-clockwise, −n clockwise), radians.
fn find_turn(x1: f64, y1: f64, c: (f64, f64), turn: i32, x2: f64, y2: f64) -> f64 {
    if turn == 0 {
        return 0.0;
    }
    let mut alpha = (y1 - c.1).atan2(x1 - c.0);
    let mut beta = (y2 - c.1).atan2(x2 - c.0);
    if turn > 0 {
        if beta <= alpha {
            beta += TAU;
        }
        beta - alpha + f64::from(turn - 1) * TAU
    } else {
        if alpha <= beta {
            alpha += TAU;
        }
        beta - alpha + f64::from(turn + 1) * TAU
    }
}

/// The tool is inside the arc: left of a counter-clockwise or right of a
/// clockwise one.
fn tool_inside(left: bool, turn: i32) -> bool {
    (left && turn > 0) || (!left && turn < 0)
}

fn arc_turn(kind: &MoveKind) -> Option<(i32, (f64, f64), Plane)> {
    match *kind {
        MoveKind::Arc {
            plane,
            center,
            clockwise,
            turns,
        } => {
            let (u, v, _) = plane.axes();
            let c = [center.x, center.y, center.z];
            let t = turns as i32;
            Some((if clockwise { -t } else { t }, (c[u], c[v]), plane))
        }
        _ => None,
    }
}

impl State {
    fn comp_mut(&mut self) -> &mut Comp {
        self.comp.as_mut().expect("cutter compensation is on")
    }

    /// Appends a move and holds it back for a later concave corner.
    fn queue(
        &mut self,
        kind: MoveKind,
        end: Position,
        feed: Option<f64>,
        dir: (f64, f64),
        line: usize,
        events: &mut Vec<Event>,
    ) {
        let original = arc_turn(&kind).map(|(turn, c, plane)| {
            let (u, v, _) = plane.axes();
            let p = self.comp_mut().programmed;
            find_turn(p.get(u), p.get(v), c, turn, end.get(u), end.get(v))
        });
        events.push(Event::Move(CanonicalMove {
            kind,
            start: self.pos,
            end,
            feed_mm_per_min: feed,
            line,
        }));
        let index = events.len() - 1;
        self.comp_mut().queued.push((index, dir, original));
        self.pos = end;
    }

    fn dequeue(&mut self) {
        let comp = self.comp_mut();
        comp.queued.clear();
        comp.endpoint = None;
    }

    fn set_endpoint(&mut self, x: f64, y: f64) {
        self.comp_mut().endpoint = Some((x, y));
    }

    /// Moves the in-plane end of every queued move to (x, y) and lets them
    /// go; refuses when that reverses a move (the path would cross itself
    /// and the tool gouge). LinuxCNC interp_queue.cc, move_endpoint_and_flush.
    fn move_endpoint_and_flush(
        &mut self,
        x: f64,
        y: f64,
        events: &mut [Event],
    ) -> Result<(), GcodeErrorKind> {
        let (u, v, _) = self.plane.axes();
        let metric = self.metric;
        let comp = self.comp_mut();
        let endpoint = comp.endpoint;
        for (k, &(index, dir, original)) in comp.queued.iter().enumerate() {
            let Some(Event::Move(m)) = events.get_mut(index) else {
                continue;
            };
            if k > 0 {
                // Later queued moves (a Z move in the corner) start there too.
                m.start.set(u, x);
                m.start.set(v, y);
            }
            match m.kind {
                MoveKind::Feed => {
                    if let Some((ex, ey)) = endpoint {
                        if dir.0 * (x - ex) + dir.1 * (y - ey) < 0.0 {
                            return Err(GcodeErrorKind::Rule(
                                "cutter compensation: a straight feed into this concave corner cannot \
                                 be reached by the tool without gouging; use a smaller tool or a \
                                 longer move",
                            ));
                        }
                    }
                }
                MoveKind::Arc { .. } => {
                    if let (Some((ex, ey)), Some((turn, c, _)), Some(l1)) =
                        (endpoint, arc_turn(&m.kind), original)
                    {
                        let l2 = find_turn(ex, ey, c, turn, x, y);
                        let slack = if metric { 0.254 } else { 0.01 };
                        if l1 != 0.0 && l2.abs() > l1.abs() + slack {
                            return Err(GcodeErrorKind::Rule(
                                "cutter compensation: an arc into this concave corner cannot be \
                                 reached by the tool without gouging; use a smaller tool",
                            ));
                        }
                    }
                }
                MoveKind::Rapid => {}
            }
            m.end.set(u, x);
            m.end.set(v, y);
        }
        // The move after the last queued one starts at the new end.
        let last = comp.queued.last().map(|q| q.0);
        comp.queued.clear();
        comp.endpoint = Some((x, y));
        if let Some(last) = last {
            for event in events.iter_mut().skip(last + 1) {
                if let Event::Move(m) = event {
                    m.start.set(u, x);
                    m.start.set(v, y);
                    break;
                }
            }
        }
        self.pos.set(u, x);
        self.pos.set(v, y);
        Ok(())
    }

    /// A G0 / G1 with compensation on; `end` is the programmed end point
    /// (machine coordinates). LinuxCNC convert_straight_comp1 / comp2.
    pub(super) fn comp_straight(
        &mut self,
        rapid: bool,
        end: Position,
        feed: Option<f64>,
        line: usize,
        events: &mut Vec<Event>,
    ) -> Result<(), GcodeErrorKind> {
        let (u, v, _) = self.plane.axes();
        let kind = if rapid {
            MoveKind::Rapid
        } else {
            MoveKind::Feed
        };
        let (px, py) = (end.get(u), end.get(v));
        let (cx, cy) = (self.pos.get(u), self.pos.get(v));
        let Comp {
            left,
            radius,
            first_move,
            programmed,
            ..
        } = self.comp_mut().clone();
        let at = |x: f64, y: f64| {
            let mut p = end;
            p.set(u, x);
            p.set(v, y);
            p
        };
        if first_move {
            let distance = (px - cx).hypot(py - cy);
            if distance <= radius {
                return Err(GcodeErrorKind::Rule(
                    "cutter compensation entry move is not longer than the tool radius; start the \
                     entry farther from the contour",
                ));
            }
            let alpha = (py - cy).atan2(px - cx) + if left { FRAC_PI_2 } else { -FRAC_PI_2 };
            let e = at(px + radius * alpha.cos(), py + radius * alpha.sin());
            self.set_endpoint(cx, cy);
            self.queue(kind, e, feed, (alpha.cos(), alpha.sin()), line, events);
            let comp = self.comp_mut();
            comp.first_move = false;
            comp.programmed = end;
            return Ok(());
        }
        let (opx, opy) = (programmed.get(u), programmed.get(v));
        if px == opx && py == opy {
            // No motion in the plane: the tool stays where it is.
            self.queue(kind, at(cx, cy), feed, (0.0, 0.0), line, events);
            self.comp_mut().programmed = end;
            return Ok(());
        }
        let mut theta = (cy - opy).atan2(cx - opx);
        let mut alpha = (py - opy).atan2(px - opx);
        let (beta, gamma) = if left {
            if theta < alpha {
                theta += TAU;
            }
            (theta - alpha - FRAC_PI_2, FRAC_PI_2)
        } else {
            if alpha < theta {
                alpha += TAU;
            }
            (alpha - theta - FRAC_PI_2, -FRAC_PI_2)
        };
        let end_xy = (
            px + radius * (alpha + gamma).cos(),
            py + radius * (alpha + gamma).sin(),
        );
        let mid = (
            opx + radius * (alpha + gamma).cos(),
            opy + radius * (alpha + gamma).sin(),
        );
        let front = self.queued_front(events);
        let front_arc = front.and_then(|m| arc_turn(&m.kind));
        let concave = !(-SMALL..=PI + SMALL).contains(&beta)
            || (beta > PI - SMALL
                && front_arc.is_some_and(|(turn, _, _)| (!left && turn > 0) || (left && turn < 0)));
        if !concave && beta > SMALL {
            // Convex corner: round it with an arc about the programmed corner.
            self.move_endpoint_and_flush(cx, cy, events)?;
            let mut corner_end = at(mid.0, mid.1);
            corner_end.set(self.plane.axes().2, self.pos.get(self.plane.axes().2));
            let corner = if rapid {
                MoveKind::Rapid
            } else {
                MoveKind::Arc {
                    plane: self.plane,
                    center: self.center_point(opx, opy),
                    clockwise: left,
                    turns: 1,
                }
            };
            self.queue(corner, corner_end, feed, (0.0, 0.0), line, events);
            self.dequeue();
            self.set_endpoint(mid.0, mid.1);
        } else if concave {
            match front_arc {
                None => {
                    // Line → line: back up along the previous offset path.
                    let halfcorner = (beta + PI) / 2.0;
                    if halfcorner == 0.0 {
                        return Err(GcodeErrorKind::Rule(
                            "cutter compensation: a zero-degree inside corner cannot be cut",
                        ));
                    }
                    let retreat = radius / halfcorner.tan();
                    let mx = cx + retreat * (theta + gamma).cos();
                    let my = cy + retreat * (theta + gamma).sin();
                    self.move_endpoint_and_flush(mx, my, events)?;
                }
                Some((turn, center, _)) => {
                    // Arc → line: where the new offset line meets the
                    // previous offset arc.
                    let prev_end = front
                        .map(|m| (m.end.get(u), m.end.get(v)))
                        .unwrap_or((cx, cy));
                    let oldrad = (center.1 - prev_end.1).hypot(center.0 - prev_end.0);
                    let base_dir = (py - opy).atan2(px - opx);
                    let theta = if turn > 0 {
                        base_dir + FRAC_PI_2
                    } else {
                        base_dir - FRAC_PI_2
                    };
                    let phi = (center.1 - opy).atan2(center.0 - opx);
                    let inside = tool_inside(left, turn);
                    let oldrad_uncomp = if inside {
                        oldrad + radius
                    } else {
                        oldrad - radius
                    };
                    let d = oldrad_uncomp * (theta - phi).cos();
                    let d2 = if inside { d - radius } else { d + radius };
                    let l = d2 / oldrad;
                    if !(-1.0..=1.0).contains(&l) {
                        return Err(GcodeErrorKind::Rule(
                            "cutter compensation: the arc-to-line corner is too tight for the tool \
                             without gouging; use a smaller tool",
                        ));
                    }
                    let sign = if inside == (turn > 0) { -1.0 } else { 1.0 };
                    let angle = sign * l.acos() + theta + PI;
                    let mx = center.0 + oldrad * angle.cos();
                    let my = center.1 + oldrad * angle.sin();
                    self.move_endpoint_and_flush(mx, my, events)?;
                }
            }
        } else {
            // Straight on (collinear, or a tangent arc → line).
            self.dequeue();
            self.set_endpoint(cx, cy);
        }
        self.queue(
            kind,
            at(end_xy.0, end_xy.1),
            feed,
            (px - opx, py - opy),
            line,
            events,
        );
        self.comp_mut().programmed = end;
        Ok(())
    }

    /// A G2 / G3 with compensation on; `programmed` is the arc as written
    /// (from the last programmed point to `end`). LinuxCNC convert_arc_comp2.
    pub(super) fn comp_arc(
        &mut self,
        programmed_kind: MoveKind,
        end: Position,
        feed: f64,
        line: usize,
        events: &mut Vec<Event>,
    ) -> Result<(), GcodeErrorKind> {
        let (u, v, w) = self.plane.axes();
        let Some((turn, center, _)) = arc_turn(&programmed_kind) else {
            return Ok(());
        };
        let Comp {
            left,
            radius,
            first_move,
            programmed,
            ..
        } = self.comp_mut().clone();
        if first_move {
            return Err(GcodeErrorKind::unsupported(
                "an arc as the first move after G41/G42 (compensation entry arc)",
                "make the entry move a G1 line",
            ));
        }
        let (end_x, end_y) = (end.get(u), end.get(v));
        let (opx, opy) = (programmed.get(u), programmed.get(v));
        let (cx, cy) = (self.pos.get(u), self.pos.get(v));
        let (centerx, centery) = center;
        let arc_radius = (centerx - end_x).hypot(centery - end_y);
        let mut theta = (cy - opy).atan2(cx - opx);
        theta = if left {
            theta - FRAC_PI_2
        } else {
            theta + FRAC_PI_2
        };
        let mut delta = (centery - opy).atan2(centerx - opx);
        let alpha = if turn > 0 {
            delta - FRAC_PI_2
        } else {
            delta + FRAC_PI_2
        };
        let mut beta = if left { theta - alpha } else { alpha - theta };
        if beta > 1.5 * PI {
            beta -= TAU;
        } else if beta < -FRAC_PI_2 {
            beta += TAU;
        }
        let inside = tool_inside(left, turn);
        let gamma = if inside {
            if arc_radius <= radius {
                return Err(GcodeErrorKind::Rule(
                    "cutter compensation: the tool radius is not smaller than this arc's radius; \
                     use a smaller tool",
                ));
            }
            (centery - end_y).atan2(centerx - end_x)
        } else {
            delta += PI;
            (end_y - centery).atan2(end_x - centerx)
        };
        let new_end = (end_x + radius * gamma.cos(), end_y + radius * gamma.sin());
        let mut arc_end = end;
        arc_end.set(u, new_end.0);
        arc_end.set(v, new_end.1);
        let arc = MoveKind::Arc {
            plane: self.plane,
            center: self.center_point(centerx, centery),
            clockwise: turn < 0,
            turns: turn.unsigned_abs(),
        };
        let front = self.queued_front(events);
        let front_arc = front.and_then(|m| arc_turn(&m.kind));
        let concave =
            !(-SMALL..=PI + SMALL).contains(&beta) || ((beta - PI).abs() < SMALL && !inside);
        if concave {
            match front_arc {
                None => {
                    // Line → arc.
                    let across = arc_radius * (beta - FRAC_PI_2).sin();
                    let (dist, toward) = if inside {
                        (arc_radius - radius, across + radius)
                    } else {
                        (arc_radius + radius, across - radius)
                    };
                    let l = toward / dist;
                    if !(-1.0..=1.0).contains(&l) {
                        return Err(GcodeErrorKind::Rule(
                            "cutter compensation: an arc move in this concave corner cannot be \
                             reached by the tool without gouging; use a smaller tool",
                        ));
                    }
                    let angle = match (inside, turn > 0) {
                        (true, true) => theta + l.asin(),
                        (true, false) => theta - l.asin(),
                        (false, true) => theta + PI - l.asin(),
                        (false, false) => theta + PI + l.asin(),
                    };
                    let mx = centerx + dist * angle.cos();
                    let my = centery + dist * angle.sin();
                    self.move_endpoint_and_flush(mx, my, events)?;
                }
                Some((prev_turn, prev_center, _)) => {
                    // Arc → arc: where the two offset circles meet.
                    let prev_end = front
                        .map(|m| (m.end.get(u), m.end.get(v)))
                        .unwrap_or((cx, cy));
                    let oldrad = (prev_center.1 - prev_end.1).hypot(prev_center.0 - prev_end.0);
                    let newrad = if inside {
                        arc_radius - radius
                    } else {
                        arc_radius + radius
                    };
                    let arc_cc = (prev_center.1 - centery).hypot(prev_center.0 - centerx);
                    if oldrad == 0.0 || arc_cc == 0.0 {
                        return Err(GcodeErrorKind::Rule(
                            "cutter compensation: arc to arc motion with the same centre is invalid",
                        ));
                    }
                    let a = (oldrad * oldrad + arc_cc * arc_cc - newrad * newrad)
                        / (2.0 * oldrad * arc_cc);
                    if !(-1.0..=1.0).contains(&a) {
                        return Err(GcodeErrorKind::Rule(
                            "cutter compensation: the arc-to-arc corner is too tight for the tool \
                             without gouging; use a smaller tool",
                        ));
                    }
                    let pullback = a.acos();
                    let cc_dir = (centery - prev_center.1).atan2(centerx - prev_center.0);
                    let dir = if tool_inside(left, prev_turn) == (turn > 0) {
                        cc_dir + pullback
                    } else {
                        cc_dir - pullback
                    };
                    let mx = prev_center.0 + oldrad * dir.cos();
                    let my = prev_center.1 + oldrad * dir.sin();
                    self.move_endpoint_and_flush(mx, my, events)?;
                }
            }
            self.queue(arc, arc_end, Some(feed), (0.0, 0.0), line, events);
        } else if beta > SMALL {
            // Convex: an arc about the programmed corner first.
            let mid = (opx + radius * delta.cos(), opy + radius * delta.sin());
            self.dequeue();
            let mut corner_end = end;
            corner_end.set(u, mid.0);
            corner_end.set(v, mid.1);
            corner_end.set(w, self.pos.get(w));
            let corner = MoveKind::Arc {
                plane: self.plane,
                center: self.center_point(opx, opy),
                clockwise: left,
                turns: 1,
            };
            self.queue(corner, corner_end, Some(feed), (0.0, 0.0), line, events);
            self.dequeue();
            self.set_endpoint(mid.0, mid.1);
            self.queue(arc, arc_end, Some(feed), (0.0, 0.0), line, events);
        } else {
            self.dequeue();
            self.set_endpoint(cx, cy);
            self.queue(arc, arc_end, Some(feed), (0.0, 0.0), line, events);
        }
        self.comp_mut().programmed = end;
        Ok(())
    }

    /// The first queued move (the one a concave corner would shorten).
    fn queued_front(&self, events: &[Event]) -> Option<CanonicalMove> {
        let comp = self.comp.as_ref()?;
        let &(index, _, _) = comp.queued.first()?;
        match events.get(index) {
            Some(Event::Move(m)) => Some(*m),
            _ => None,
        }
    }

    /// A point with in-plane coordinates (cu, cv) and the current position's
    /// other coordinates: an arc centre.
    fn center_point(&self, cu: f64, cv: f64) -> Point3 {
        let (u, v, _) = self.plane.axes();
        let mut c = self.pos;
        c.set(u, cu);
        c.set(v, cv);
        Point3::new(c.x, c.y, c.z)
    }
}
