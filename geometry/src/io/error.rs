//! One error type for every reader: it names the file, where in it (byte or
//! line), and what is wrong, so an operator can fix the export and retry.

use std::fmt;

/// Where in a file a problem was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// 1-based line number (text formats and PLY headers).
    Line(u64),
    /// 0-based byte offset from the start of the file (binary bodies).
    Byte(u64),
    /// The file as a whole (size checks, empty files).
    File,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(n) => write!(f, "line {n}"),
            Location::Byte(n) => write!(f, "byte {n}"),
            Location::File => write!(f, "whole file"),
        }
    }
}

/// What is wrong with the input.
#[derive(Debug, thiserror::Error)]
pub enum ReadErrorKind {
    /// The file could not be read at all (permissions, missing, a directory).
    #[error("cannot read the file: {0}")]
    Io(#[from] std::io::Error),
    /// Zero bytes: the export or copy did not finish.
    #[error("the file is empty; re-export it or check the copy finished")]
    EmptyFile,
    /// The file ends before the data the header promises.
    #[error("file ends early: {0}; the file is truncated or its header counts are wrong")]
    Truncated(String),
    /// The header or body does not follow the format.
    #[error("{0}")]
    Malformed(String),
    /// Text that is not UTF-8 where the format needs text.
    #[error(
        "not valid text (UTF-8/ASCII): {0}; the header may be damaged or this is not a text file"
    )]
    NotText(String),
    /// A coordinate is NaN or infinite.
    #[error("{0} is not a finite number; fix the exporter or crop invalid points before saving")]
    NonFinite(String),
    /// The header promises more data than the file can hold.
    #[error("{0}")]
    ImplausibleSize(String),
    /// A face refers to a vertex that does not exist.
    #[error("{0}")]
    BadIndex(String),
    /// The data is valid but empty where points are required.
    #[error("no points: {0}; check the scan or the crop settings")]
    EmptyCloud(String),
    /// The file is valid but uses something we do not read.
    #[error("unsupported: {0}")]
    Unsupported(String),
}

/// A reader error: file, location, and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{source_name}: {location}: {kind}")]
pub struct ReadError {
    pub source_name: String,
    pub location: Location,
    #[source]
    pub kind: ReadErrorKind,
}

impl ReadError {
    pub fn new(source_name: &str, location: Location, kind: ReadErrorKind) -> Self {
        ReadError {
            source_name: source_name.to_owned(),
            location,
            kind,
        }
    }
}

/// A writer error: which output and what failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot write {target}: {source}; check the disk space and permissions")]
    Io {
        target: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {target}: {reason}")]
    Invalid { target: String, reason: String },
}
