//! Velocity planning shared by the KFLOP host-side streamer and the grbl
//! simulator: trapezoidal profiles, corner speeds by junction deviation, and
//! the backward / forward passes over a queue of blocks.
//!
//! The corner rule and the passes follow grbl's planner (gnea/grbl
//! `planner.c`, "junction deviation" after Sonny Jeon's derivation): the
//! speed through a corner of angle θ is the one whose centripetal
//! acceleration on a circle tangent to both lines, `junction_deviation` from
//! the corner, equals the acceleration limit.

use mend_geometry::gcode::Position;

use super::settings::MotionSettings;

/// One straight move to plan. Lengths in mm (degrees for moves of the rotary
/// axes only), speeds in those units per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    pub start: Position,
    pub end: Position,
    /// Path length the feed applies to: linear mm, or degrees when only A/B move.
    pub length: f64,
    /// Programmed speed, units/s.
    pub v_max: f64,
    /// Path acceleration limit, units/s².
    pub accel: f64,
    /// Direction (per axis change / length), for corner speeds.
    pub unit: [f64; 5],
    /// 1-based program line.
    pub line: usize,
    /// Programmed feed per minute; `None` for a rapid.
    pub feed_per_min: Option<f64>,
}

fn axes(p: &Position) -> [f64; 5] {
    [p.x, p.y, p.z, p.a, p.b]
}

impl Block {
    /// A block from `start` to `end` at `feed` (mm/min, or deg/min for a
    /// rotary-only move; `None` = rapid). `None` when nothing moves.
    pub fn new(
        start: Position,
        end: Position,
        feed_per_min: Option<f64>,
        line: usize,
        limits: &MotionSettings,
    ) -> Option<Block> {
        let s = axes(&start);
        let e = axes(&end);
        let d: Vec<f64> = (0..5).map(|i| e[i] - s[i]).collect();
        let linear = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let rotary = d[3].abs().max(d[4].abs());
        let length = if linear > 1e-9 {
            linear
        } else if rotary > 1e-9 {
            rotary
        } else {
            return None;
        };
        let mut unit = [0.0; 5];
        for i in 0..5 {
            unit[i] = d[i] / length;
        }
        // Each axis bounds the path rate: axis rate = path rate * |unit|.
        let mut v_max = match feed_per_min {
            Some(f) if f > 0.0 => f / 60.0,
            _ => f64::INFINITY,
        };
        let mut accel = f64::INFINITY;
        for (i, u) in unit.iter().enumerate() {
            let u = u.abs();
            if u < 1e-12 {
                continue;
            }
            let (rapid, acc) = if i < 3 {
                (limits.rapid_mm_per_min / 60.0, limits.accel_mm_per_s2)
            } else {
                (limits.rapid_deg_per_min / 60.0, limits.accel_deg_per_s2)
            };
            v_max = v_max.min(rapid / u);
            accel = accel.min(acc / u);
        }
        Some(Block {
            start,
            end,
            length,
            v_max,
            accel,
            unit,
            line,
            feed_per_min,
        })
    }

    /// The point a fraction `f` (0..1) along the block.
    pub fn at(&self, f: f64) -> Position {
        let s = axes(&self.start);
        let e = axes(&self.end);
        let p: Vec<f64> = (0..5).map(|i| s[i] + (e[i] - s[i]) * f).collect();
        Position::new(p[0], p[1], p[2], p[3], p[4])
    }
}

/// Largest speed through the corner from `prev` into `next` (units/s).
pub fn junction_speed(prev: &Block, next: &Block, junction_deviation: f64) -> f64 {
    let cos_theta = -(0..5).map(|i| prev.unit[i] * next.unit[i]).sum::<f64>();
    let cap = prev.v_max.min(next.v_max);
    if cos_theta > 0.999_999 {
        return 0.0; // reversal
    }
    if cos_theta < -0.999_999 {
        return cap; // straight on
    }
    let sin_half = (0.5 * (1.0 - cos_theta)).sqrt();
    let accel = prev.accel.min(next.accel);
    (accel * junction_deviation * sin_half / (1.0 - sin_half))
        .sqrt()
        .min(cap)
}

/// A trapezoidal (or triangular) speed profile over one block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    pub length: f64,
    pub v_entry: f64,
    pub v_cruise: f64,
    pub v_exit: f64,
    pub accel: f64,
}

impl Profile {
    /// The fastest profile from `v_entry` to `v_exit` (both reachable, as the
    /// planner guarantees) under `v_max` and `accel`.
    pub fn new(length: f64, v_entry: f64, v_exit: f64, v_max: f64, accel: f64) -> Profile {
        let peak = (accel * length + 0.5 * (v_entry * v_entry + v_exit * v_exit)).sqrt();
        Profile {
            length,
            v_entry,
            v_cruise: v_max.min(peak).max(v_entry.max(v_exit)),
            v_exit,
            accel,
        }
    }

    /// Lengths of the accelerating, cruising and decelerating phases.
    pub fn phases(&self) -> (f64, f64, f64) {
        let a = self.accel;
        let d_acc = ((self.v_cruise.powi(2) - self.v_entry.powi(2)) / (2.0 * a)).max(0.0);
        let d_dec = ((self.v_cruise.powi(2) - self.v_exit.powi(2)) / (2.0 * a)).max(0.0);
        let over = d_acc + d_dec - self.length;
        // Rounding can make the ramps a hair longer than the block.
        let (d_acc, d_dec) = if over > 0.0 {
            (d_acc - over / 2.0, d_dec - over / 2.0)
        } else {
            (d_acc, d_dec)
        };
        (
            d_acc.max(0.0),
            (self.length - d_acc - d_dec).max(0.0),
            d_dec.max(0.0),
        )
    }

    /// Durations of the three phases, s.
    pub fn times(&self) -> (f64, f64, f64) {
        let (_, d_cruise, _) = self.phases();
        let a = self.accel;
        let t_acc = (self.v_cruise - self.v_entry).max(0.0) / a;
        let t_dec = (self.v_cruise - self.v_exit).max(0.0) / a;
        let t_cruise = if self.v_cruise > 0.0 {
            d_cruise / self.v_cruise
        } else {
            0.0
        };
        (t_acc, t_cruise, t_dec)
    }

    pub fn duration(&self) -> f64 {
        let (a, c, d) = self.times();
        a + c + d
    }

    /// Distance travelled and speed `t` seconds into the block.
    pub fn at(&self, t: f64) -> (f64, f64) {
        let (t_acc, t_cruise, t_dec) = self.times();
        let (d_acc, d_cruise, _) = self.phases();
        let a = self.accel;
        if t <= t_acc {
            (self.v_entry * t + 0.5 * a * t * t, self.v_entry + a * t)
        } else if t <= t_acc + t_cruise {
            (d_acc + self.v_cruise * (t - t_acc), self.v_cruise)
        } else {
            let u = (t - t_acc - t_cruise).min(t_dec);
            (
                (d_acc + d_cruise + self.v_cruise * u - 0.5 * a * u * u).min(self.length),
                (self.v_cruise - a * u).max(0.0),
            )
        }
    }
}

/// Plans a run of blocks that starts and ends at rest: returns one profile
/// per block (backward pass from the final stop, forward pass from the start).
pub fn plan(blocks: &[Block], junction_deviation: f64) -> Vec<Profile> {
    let n = blocks.len();
    let mut entry = vec![0.0; n + 1];
    // Backward: the most each block may enter at and still stop in time.
    for i in (0..n).rev() {
        let b = &blocks[i];
        let corner = if i == 0 {
            0.0
        } else {
            junction_speed(&blocks[i - 1], b, junction_deviation)
        };
        let reach = (entry[i + 1] * entry[i + 1] + 2.0 * b.accel * b.length).sqrt();
        entry[i] = corner.min(b.v_max).min(reach);
    }
    // Forward: what can actually be reached from the previous entry.
    for i in 0..n {
        let b = &blocks[i];
        let reach = (entry[i] * entry[i] + 2.0 * b.accel * b.length).sqrt();
        entry[i + 1] = entry[i + 1].min(reach);
    }
    (0..n)
        .map(|i| {
            let b = &blocks[i];
            Profile::new(b.length, entry[i], entry[i + 1], b.v_max, b.accel)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(x0: f64, x1: f64, y1: f64, feed: f64, s: &MotionSettings) -> Block {
        Block::new(
            Position::new(x0, 0.0, 0.0, 0.0, 0.0),
            Position::new(x1, y1, 0.0, 0.0, 0.0),
            Some(feed),
            1,
            s,
        )
        .expect("moves")
    }

    #[test]
    fn straight_runs_keep_speed_and_stop_at_the_end() {
        let s = MotionSettings::default();
        let blocks: Vec<Block> = (0..100)
            .map(|i| line(i as f64 * 0.1, (i + 1) as f64 * 0.1, 0.0, 600.0, &s))
            .collect();
        let profiles = plan(&blocks, s.junction_deviation_mm);
        assert_eq!(profiles[0].v_entry, 0.0);
        assert_eq!(profiles[99].v_exit, 0.0);
        // 10 mm/s is reached after 0.1 mm at 500 mm/s²; the middle cruises.
        assert!((profiles[50].v_cruise - 10.0).abs() < 1e-9);
        assert!((profiles[50].v_entry - 10.0).abs() < 1e-9);
        let total: f64 = profiles.iter().map(|p| p.duration()).sum();
        // 10 mm at 10 mm/s plus the ramps (each costs v/(2a) = 0.01 s extra).
        assert!((total - 1.02).abs() < 1e-3, "{total}");
    }

    #[test]
    fn a_right_angle_slows_the_corner_and_a_reversal_stops() {
        let s = MotionSettings::default();
        let a = line(0.0, 10.0, 0.0, 3000.0, &s);
        let b = Block::new(
            a.end,
            Position::new(10.0, 10.0, 0.0, 0.0, 0.0),
            Some(3000.0),
            2,
            &s,
        )
        .expect("moves");
        let back = Block::new(a.end, a.start, Some(3000.0), 2, &s).expect("moves");
        let corner = junction_speed(&a, &b, 0.01);
        assert!(corner > 0.5 && corner < 5.0, "{corner}");
        assert_eq!(junction_speed(&a, &back, 0.01), 0.0);
    }

    #[test]
    fn profile_position_reaches_the_end_at_the_duration() {
        let p = Profile::new(2.0, 0.0, 0.0, 50.0, 500.0);
        let (d, v) = p.at(p.duration());
        assert!((d - 2.0).abs() < 1e-9 && v.abs() < 1e-9);
        let (d_half, _) = p.at(p.duration() / 2.0);
        assert!((d_half - 1.0).abs() < 1e-9);
    }
}
