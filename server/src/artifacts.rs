//! Artifacts on disk by content hash: `<data_dir>/artifacts/ab/cdef…` where
//! `abcdef…` is the sha256 of the content. A blob is written to a temporary
//! file, fsynced, renamed into place and its directory fsynced, before any
//! database row refers to it; the same content is stored once.

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::jobs::state::ArtifactRef;

/// Why an artifact could not be stored or read.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    /// The disk refused a write or read.
    #[error(
        "artifact store {path}: {source}; check free space and permissions of the data directory"
    )]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A name that could escape the artifact directory or confuse a download.
    #[error("artifact name `{0}` is not allowed: use 1 to 128 letters, digits, '.', '_' or '-', not starting with '.'")]
    BadName(String),
    /// A hash that is not 64 lowercase hex digits.
    #[error("`{0}` is not a sha256 (64 lowercase hex digits)")]
    BadHash(String),
}

/// Checks an artifact name: no separators, no `..`, no hidden files.
pub fn validate_name(name: &str) -> Result<(), ArtifactError> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(ArtifactError::BadName(name.to_owned()))
    }
}

/// The content type a download of `name` is served with.
pub fn content_type_for(name: &str) -> &'static str {
    let ext = name
        .rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "stl" => "model/stl",
        "ply" => "application/octet-stream",
        "nc" | "gcode" | "ngc" | "tap" => "text/plain; charset=utf-8",
        "json" => "application/json",
        "txt" | "log" => "text/plain; charset=utf-8",
        "csv" => "text/csv",
        _ => "application/octet-stream",
    }
}

/// Lowercase hex sha256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The blob directory.
#[derive(Debug, Clone)]
pub struct ArtifactStore {
    root: PathBuf,
}

impl ArtifactStore {
    /// Uses (and creates) `<data_dir>/artifacts`.
    pub fn open(data_dir: &Path) -> Result<ArtifactStore, ArtifactError> {
        let root = data_dir.join("artifacts");
        for dir in [&root, &root.join("tmp")] {
            std::fs::create_dir_all(dir).map_err(|source| ArtifactError::Io {
                path: dir.clone(),
                source,
            })?;
        }
        Ok(ArtifactStore { root })
    }

    /// Where the blob with this hash lives.
    pub fn path_of(&self, sha256: &str) -> Result<PathBuf, ArtifactError> {
        if sha256.len() != 64
            || !sha256
                .bytes()
                .all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
        {
            return Err(ArtifactError::BadHash(sha256.to_owned()));
        }
        Ok(self.root.join(&sha256[..2]).join(&sha256[2..]))
    }

    /// Stores `bytes` durably (blocking I/O: call from a blocking thread or
    /// through [`ArtifactStore::put_async`]) and returns its reference.
    pub fn put(&self, kind: &str, name: &str, bytes: &[u8]) -> Result<ArtifactRef, ArtifactError> {
        validate_name(name)?;
        let sha256 = sha256_hex(bytes);
        let path = self.path_of(&sha256)?;
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| ArtifactError::Io { path, source }
        };
        if !path.is_file() {
            let dir = path.parent().unwrap_or(&self.root).to_owned();
            std::fs::create_dir_all(&dir).map_err(io(&dir))?;
            let tmp_dir = self.root.join("tmp");
            let mut tmp = tempfile::NamedTempFile::new_in(&tmp_dir).map_err(io(&tmp_dir))?;
            tmp.write_all(bytes).map_err(io(tmp.path()))?;
            tmp.as_file().sync_all().map_err(io(tmp.path()))?;
            tmp.persist(&path).map_err(|e| ArtifactError::Io {
                path: path.clone(),
                source: e.error,
            })?;
            std::fs::File::open(&dir)
                .and_then(|d| d.sync_all())
                .map_err(io(&dir))?;
        }
        Ok(ArtifactRef {
            kind: kind.to_owned(),
            name: name.to_owned(),
            sha256,
            size: bytes.len() as u64,
            content_type: content_type_for(name).to_owned(),
        })
    }

    /// [`ArtifactStore::put`] on the blocking pool.
    pub async fn put_async(
        &self,
        kind: String,
        name: String,
        bytes: Vec<u8>,
    ) -> Result<ArtifactRef, ArtifactError> {
        let store = self.clone();
        tokio::task::spawn_blocking(move || store.put(&kind, &name, &bytes))
            .await
            .map_err(|e| ArtifactError::Io {
                path: PathBuf::from("<blocking task>"),
                source: std::io::Error::other(e),
            })?
    }

    /// Reads a whole blob (for steps that need their inputs).
    pub fn read(&self, sha256: &str) -> Result<Vec<u8>, ArtifactError> {
        let path = self.path_of(sha256)?;
        std::fs::read(&path).map_err(|source| ArtifactError::Io { path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_that_could_escape_are_refused() {
        for bad in [
            "",
            "../x",
            "a/b",
            "a\\b",
            ".hidden",
            "..",
            "a b",
            "é.stl",
            &"x".repeat(129),
        ] {
            assert!(validate_name(bad).is_err(), "{bad:?}");
        }
        for good in ["nominal.stl", "mill.nc", "scan_0-1.ply", "report.json"] {
            validate_name(good).unwrap();
        }
    }

    #[test]
    fn blobs_are_stored_once_by_hash_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let store = ArtifactStore::open(dir.path()).unwrap();
        let a = store.put("gcode", "mill.nc", b"G0 X1\n").unwrap();
        let b = store.put("gcode", "again.nc", b"G0 X1\n").unwrap();
        assert_eq!(a.sha256, b.sha256);
        assert_eq!(a.sha256, sha256_hex(b"G0 X1\n"));
        assert_eq!(a.content_type, "text/plain; charset=utf-8");
        let path = store.path_of(&a.sha256).unwrap();
        assert!(path.starts_with(dir.path().join("artifacts").join(&a.sha256[..2])));
        assert_eq!(store.read(&a.sha256).unwrap(), b"G0 X1\n");
        assert!(store.path_of("../../etc/passwd").is_err());
        assert_eq!(
            std::fs::read_dir(dir.path().join("artifacts/tmp"))
                .unwrap()
                .count(),
            0
        );
    }

    #[test]
    fn content_types_follow_the_extension() {
        assert_eq!(content_type_for("part.STL"), "model/stl");
        assert_eq!(content_type_for("scan.ply"), "application/octet-stream");
        assert_eq!(content_type_for("r.json"), "application/json");
        assert_eq!(content_type_for("noext"), "application/octet-stream");
    }
}
