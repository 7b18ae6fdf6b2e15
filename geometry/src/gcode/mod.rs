//! RS274/NGC G-code front end: the programs our post-processor emits and the
//! KMotionCNC / Mastercam programs the cell is asked to run.
//!
//! [`parse_program`] turns program text into canonical events in program order:
//! moves with machine-coordinate end points (work offsets applied, inches
//! converted to mm, A/B in degrees), dwells, spindle, coolant, tool changes,
//! the cell's M100–M119 actions, pauses and the program end. The dialect is the
//! RS274/NGC subset described in the NIST RS274/NGC Interpreter v3 report
//! (Kramer, Proctor, Messina 2000) as LinuxCNC implements it; where the two
//! differ, LinuxCNC's behaviour wins (it is our cross-check, see
//! `server/tests/gcode_rs274.rs`, `geometry/tests/gcode_rs274_tools.rs` and
//! `geometry/tests/gcode_corpus.rs`).
//!
//! Supported beyond plain motion: the tool table (`G10 L1/L10/L11`), tool
//! length offsets (`G43 H`, `G43.1`, `G43.2`, `G49`), cutter radius
//! compensation `G41/G42 D` and `G41.1/G42.1` in G17 and G18 (entry line,
//! convex-corner arcs, concave corners pulled back, the gouging errors of
//! RS274/NGC; see `interp/comp.rs`), work offsets with rotation (`G10 L2/L20
//! … R`), `G52`, `G92`/`G92.1`/`G92.2`/`G92.3`, and KMotionCNC / Fanuc
//! subprograms `M98 P… L…` / `M99` within the file. Parameters, expressions,
//! O-word flow control, canned cycles and an arc as the compensation entry
//! move are rejected with an "unsupported: …" error that names the line,
//! never silently mis-executed.
//!
//! Machine coordinates include the tool length offset: under `G43 H1` with
//! tool 1 50 mm long, `G0 Z0` ends at machine Z 50 (the spindle's point),
//! as LinuxCNC's canonical layer computes it.
//!
//! Pure: no I/O, no clock.

mod arc;
mod error;
mod interp;
mod lexer;
mod tools;
mod write;

#[cfg(test)]
mod tests;

pub use arc::{flatten_arcs, FlattenError};
pub use error::{GcodeError, GcodeErrorKind};
pub use interp::parse_program;
pub use tools::{Tool, ToolTable};
pub use write::{format_move, to_gcode};

use crate::math::Point3;

/// A position of all five axes in the machine frame F0: X Y Z in mm, A (table
/// yaw) and B (table pitch) in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Position {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub a: f64,
    pub b: f64,
}

impl Position {
    pub const ZERO: Position = Position {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        a: 0.0,
        b: 0.0,
    };

    pub fn new(x: f64, y: f64, z: f64, a: f64, b: f64) -> Position {
        Position { x, y, z, a, b }
    }

    /// The linear part, mm.
    pub fn xyz(&self) -> Point3 {
        Point3::new(self.x, self.y, self.z)
    }

    pub(crate) fn get(&self, axis: usize) -> f64 {
        match axis {
            0 => self.x,
            1 => self.y,
            2 => self.z,
            3 => self.a,
            _ => self.b,
        }
    }

    pub(crate) fn set(&mut self, axis: usize, value: f64) {
        match axis {
            0 => self.x = value,
            1 => self.y = value,
            2 => self.z = value,
            3 => self.a = value,
            _ => self.b = value,
        }
    }

    /// Straight-line distance of the linear axes, mm.
    pub fn linear_distance(&self, other: &Position) -> f64 {
        (self.xyz() - other.xyz()).norm()
    }

    /// Largest rotary-axis change, degrees.
    pub fn rotary_distance(&self, other: &Position) -> f64 {
        (self.a - other.a).abs().max((self.b - other.b).abs())
    }
}

/// Work offsets G54–G59 (index 0 = G54), each the machine position of that
/// coordinate system's origin: mm and degrees.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WorkOffsets(pub [Position; 6]);

impl WorkOffsets {
    /// The offset of G54 + `index` (0..6).
    pub fn get(&self, index: usize) -> Position {
        self.0.get(index).copied().unwrap_or_default()
    }
}

/// What the interpreter needs to know about the cell.
#[derive(Debug, Clone, PartialEq)]
pub struct GcodeConfig {
    /// Initial values of G54–G59 (a program may change them with G10 L2).
    pub work_offsets: WorkOffsets,
    /// Where G28 goes (machine coordinates).
    pub home: Position,
    /// Where G30 goes (machine coordinates).
    pub home2: Position,
    /// Machine position when the program starts.
    pub start: Position,
    /// Skip lines starting with `/` (the block-delete switch is on).
    pub block_delete: bool,
    /// Largest allowed difference between the start and end radius of an
    /// IJK arc, mm. Under G20 LinuxCNC allows 0.0002 in; we take the larger.
    pub arc_radius_tolerance_mm: f64,
    /// Feed rate in effect before the program's first F word, mm/min. `None`
    /// (RS274/NGC): a feed move before any F is an error. KMotionCNC keeps
    /// the last feed of its previous run, which programs such as
    /// testG17G18G19.ngc rely on.
    pub initial_feed_mm_per_min: Option<f64>,
    /// The cell's tool table (config.toml `[tools]`): what `G43 H…` and
    /// `G41/G42 D…` read. A program's `G10 L1/L10/L11` changes its own copy.
    pub tools: ToolTable,
}

impl Default for GcodeConfig {
    fn default() -> Self {
        GcodeConfig {
            work_offsets: WorkOffsets::default(),
            home: Position::ZERO,
            home2: Position::ZERO,
            start: Position::ZERO,
            block_delete: true,
            arc_radius_tolerance_mm: 0.002,
            initial_feed_mm_per_min: None,
            tools: ToolTable::default(),
        }
    }
}

/// Arc plane (RS274/NGC G17 / G18 / G19).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Plane {
    /// G17: XY, arc normal +Z.
    Xy,
    /// G18: ZX, arc normal +Y (RS274/NGC orders the plane's axes Z then X).
    Xz,
    /// G19: YZ, arc normal +X.
    Yz,
}

impl Plane {
    /// Axis indices (u, v, normal) with u × v = normal, so "clockwise" is a
    /// negative rotation about the normal in every plane (RS274/NGC 2.1.2.4:
    /// clockwise as seen from the positive end of the normal axis).
    pub fn axes(self) -> (usize, usize, usize) {
        match self {
            Plane::Xy => (0, 1, 2),
            Plane::Xz => (2, 0, 1),
            Plane::Yz => (1, 2, 0),
        }
    }

    pub fn gcode(self) -> &'static str {
        match self {
            Plane::Xy => "G17",
            Plane::Xz => "G18",
            Plane::Yz => "G19",
        }
    }
}

/// How a move gets to its end point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MoveKind {
    /// G0 (also the G28 / G30 home moves).
    Rapid,
    /// G1.
    Feed,
    /// G2 / G3: a circular (or helical, when the normal axis changes) arc.
    Arc {
        plane: Plane,
        /// Machine coordinates, mm; its normal-axis coordinate is the start's.
        center: Point3,
        clockwise: bool,
        /// Full revolutions counted as in LinuxCNC's `P` word: 1 means the arc
        /// goes the short way round to the end point (a full circle when it is
        /// the start point), each further turn adds 360°.
        turns: u32,
    },
}

/// One canonical move, in machine coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanonicalMove {
    pub kind: MoveKind,
    pub start: Position,
    pub end: Position,
    /// mm/min (degrees/min for a move of rotary axes only); `None` for rapids.
    pub feed_mm_per_min: Option<f64>,
    /// 1-based line in the program text.
    pub line: usize,
}

impl CanonicalMove {
    /// Path length of the linear axes, mm (arc length for arcs).
    pub fn length_mm(&self) -> f64 {
        match self.kind {
            MoveKind::Rapid | MoveKind::Feed => self.start.linear_distance(&self.end),
            MoveKind::Arc { .. } => arc::arc_length(self),
        }
    }

    /// Time at the programmed feed (or `rapid_mm_per_min` for rapids), s.
    /// A move of rotary axes only takes its feed as degrees/min (RS274/NGC
    /// 2.1.2.5).
    pub fn duration_s(&self, rapid_mm_per_min: f64) -> f64 {
        let length = self.length_mm();
        let distance = if length > 1e-12 {
            length
        } else {
            self.start.rotary_distance(&self.end)
        };
        let rate = self.feed_mm_per_min.unwrap_or(rapid_mm_per_min);
        if rate > 0.0 {
            distance / rate * 60.0
        } else {
            0.0
        }
    }
}

/// Spindle direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpindleState {
    /// M3.
    Clockwise,
    /// M4.
    CounterClockwise,
    /// M5.
    Off,
}

/// One thing the cell does, in program order.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Move(CanonicalMove),
    /// G4 P seconds.
    Dwell {
        seconds: f64,
        line: usize,
    },
    /// M3 / M4 / M5, or an S word while the spindle turns.
    Spindle {
        state: SpindleState,
        rpm: f64,
        line: usize,
    },
    /// M7 (mist) / M8 (flood) / M9 (both off): the state after the line.
    Coolant {
        mist: bool,
        flood: bool,
        line: usize,
    },
    /// M6 with the tool selected by the last T word.
    ToolChange {
        tool: u32,
        line: usize,
    },
    /// M100–M119: the cell's arc / pilot / gas / scan-trigger codes, with
    /// their P argument (e.g. M102 P10 sets the arc-current code to 10).
    Action {
        code: u32,
        p: Option<f64>,
        line: usize,
    },
    /// M0 (pause) or M1 (`optional`: pause if the optional-stop switch is on).
    Pause {
        optional: bool,
        line: usize,
    },
    /// M2 or M30; nothing after it is read.
    ProgramEnd {
        code: u32,
        line: usize,
    },
}

impl Event {
    /// 1-based source line.
    pub fn line(&self) -> usize {
        match self {
            Event::Move(m) => m.line,
            Event::Dwell { line, .. }
            | Event::Spindle { line, .. }
            | Event::Coolant { line, .. }
            | Event::ToolChange { line, .. }
            | Event::Action { line, .. }
            | Event::Pause { line, .. }
            | Event::ProgramEnd { line, .. } => *line,
        }
    }
}

/// An interpreted program.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Program {
    pub events: Vec<Event>,
    /// What the program does that a reader should know although it runs:
    /// e.g. it ends without M2/M30 or a closing `%` (RS274/NGC refuses that;
    /// we run it to the end of the file and say so).
    pub warnings: Vec<GcodeError>,
}

/// Totals over a program.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ProgramStats {
    pub moves: usize,
    pub rapid_moves: usize,
    /// Linear-axis path length of G1/G2/G3 moves, mm.
    pub feed_length_mm: f64,
    /// Straight-line length of rapids, mm.
    pub rapid_length_mm: f64,
    /// Feeds at their programmed rate, rapids at the given rapid rate, plus
    /// dwells, s. Acceleration is ignored, so this is a lower bound.
    pub estimated_time_s: f64,
}

impl Program {
    /// The moves, in order.
    pub fn moves(&self) -> impl Iterator<Item = &CanonicalMove> {
        self.events.iter().filter_map(|e| match e {
            Event::Move(m) => Some(m),
            _ => None,
        })
    }

    /// Lengths and the estimated run time; rapids at `rapid_mm_per_min`.
    pub fn stats(&self, rapid_mm_per_min: f64) -> ProgramStats {
        let mut stats = ProgramStats::default();
        for event in &self.events {
            match event {
                Event::Move(m) => {
                    stats.moves += 1;
                    if m.kind == MoveKind::Rapid {
                        stats.rapid_moves += 1;
                        stats.rapid_length_mm += m.length_mm();
                    } else {
                        stats.feed_length_mm += m.length_mm();
                    }
                    stats.estimated_time_s += m.duration_s(rapid_mm_per_min);
                }
                Event::Dwell { seconds, .. } => stats.estimated_time_s += seconds,
                _ => {}
            }
        }
        stats
    }
}
