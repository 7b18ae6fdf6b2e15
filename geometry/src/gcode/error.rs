//! Errors of the G-code front end: every one names the 1-based line and says
//! what to change.

use thiserror::Error;

/// A program that cannot be run as written.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("line {line}: {kind}")]
pub struct GcodeError {
    /// 1-based line in the program text.
    pub line: usize,
    pub kind: GcodeErrorKind,
}

/// What is wrong with the line.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GcodeErrorKind {
    /// A real RS274/NGC feature this interpreter does not execute.
    #[error("unsupported: {feature}; {hint}")]
    Unsupported { feature: String, hint: &'static str },
    #[error("{0}")]
    Syntax(String),
    #[error("{letter} word has no number after it")]
    MissingValue { letter: char },
    #[error("'{text}' is not a number")]
    BadNumber { text: String },
    #[error("two {letter} words on one line; keep one")]
    DuplicateWord { letter: char },
    #[error("{first} and {second} are both in the {group} group; use one per line")]
    ModalConflict {
        group: &'static str,
        first: String,
        second: String,
    },
    #[error("unknown {letter}-code {code}")]
    UnknownCode { letter: char, code: String },
    #[error("{letter} word is not used by anything on this line ({hint})")]
    UnusedWord { letter: char, hint: &'static str },
    #[error("axis word {letter} but no motion mode is in effect; add G0, G1, G2 or G3")]
    AxisWithoutMotion { letter: char },
    #[error("{code} arc has neither I/J/K nor R; give the centre offset or the radius")]
    ArcWithoutCenter { code: &'static str },
    #[error("{code} arc has no end point; give at least one axis word")]
    ArcWithoutEnd { code: &'static str },
    #[error("{code} arc has zero radius: its centre is at the start point; check I/J/K")]
    ZeroRadiusArc { code: &'static str },
    #[error(
        "{code} arc end point is {off_by_mm:.3} mm off the circle through the start point; check I/J/K"
    )]
    ArcRadiusMismatch { code: &'static str, off_by_mm: f64 },
    #[error(
        "{code} arc radius R {radius_mm:.4} mm is shorter than half the chord ({half_chord_mm:.4} mm); \
         the end point cannot be reached"
    )]
    ArcRadiusTooSmall {
        code: &'static str,
        radius_mm: f64,
        half_chord_mm: f64,
    },
    #[error("{code} arc with R ends at its start point; a full circle needs I/J/K")]
    FullCircleWithR { code: &'static str },
    #[error("{code} arc with R 0; give a non-zero radius")]
    ZeroR { code: &'static str },
    #[error("{word} word is not allowed for an arc in the {plane} plane ({allowed} are)")]
    OffPlaneWord {
        word: char,
        plane: &'static str,
        allowed: &'static str,
    },
    #[error("{code} feed move with no feed rate; give F (mm/min, in/min under G20)")]
    NoFeed { code: &'static str },
    #[error("{code} feed move with feed rate {feed}; F must be positive")]
    BadFeed { code: &'static str, feed: f64 },
    #[error("{what} is {value}; {must}")]
    BadValue {
        what: &'static str,
        value: f64,
        must: &'static str,
    },
    #[error("checksum *{given} does not match the line (computed {computed}); the line was corrupted in transfer")]
    Checksum { given: u32, computed: u32 },
    #[error("{0}")]
    Rule(&'static str),
}

impl GcodeErrorKind {
    pub(crate) fn at(self, line: usize) -> GcodeError {
        GcodeError { line, kind: self }
    }

    pub(crate) fn unsupported(feature: impl Into<String>, hint: &'static str) -> Self {
        GcodeErrorKind::Unsupported {
            feature: feature.into(),
            hint,
        }
    }
}
