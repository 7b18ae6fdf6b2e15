//! Roles, API tokens and passwords. Tokens are 32 random bytes shown once
//! and stored as their sha256; passwords are stored as argon2id hashes.

use std::fmt;
use std::str::FromStr;

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;

use crate::artifacts::{hex, sha256_hex};

/// What a caller may do. Ordered: viewer < operator < admin.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Read jobs, artifacts and cell status; e-stop.
    Viewer,
    /// Also create, start, approve, pause, resume, abort and retry jobs.
    Operator,
    /// Also users, tokens and configuration.
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Admin => "admin",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why an auth helper failed.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("`{0}` is not a role; use viewer, operator or admin")]
    BadRole(String),
    #[error("the operating system's random source failed: {0}")]
    Random(String),
    #[error("cannot hash the password: {0}")]
    Hash(String),
    #[error("a password must have 8 to 1024 characters")]
    BadPassword,
}

impl FromStr for Role {
    type Err = AuthError;
    fn from_str(s: &str) -> Result<Role, AuthError> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "operator" => Ok(Role::Operator),
            "admin" => Ok(Role::Admin),
            other => Err(AuthError::BadRole(other.to_owned())),
        }
    }
}

fn random<const N: usize>() -> Result<[u8; N], AuthError> {
    let mut bytes = [0u8; N];
    getrandom::fill(&mut bytes).map_err(|e| AuthError::Random(e.to_string()))?;
    Ok(bytes)
}

/// A new secret (32 random bytes, hex, prefixed `mc_`) and its sha256.
pub fn new_secret() -> Result<(String, String), AuthError> {
    let secret = format!("mc_{}", hex(&random::<32>()?));
    let hash = secret_hash(&secret);
    Ok((secret, hash))
}

/// The sha256 under which a token or session secret is stored.
pub fn secret_hash(secret: &str) -> String {
    sha256_hex(secret.as_bytes())
}

/// Characters a password may have: at least, at most.
pub const PASSWORD_CHARS: (usize, usize) = (8, 1024);

/// An argon2id hash of the password in PHC string form (slow: call from a
/// blocking thread).
pub fn hash_password(password: &str) -> Result<String, AuthError> {
    if !(PASSWORD_CHARS.0..=PASSWORD_CHARS.1).contains(&password.chars().count()) {
        return Err(AuthError::BadPassword);
    }
    let salt =
        SaltString::encode_b64(&random::<16>()?).map_err(|e| AuthError::Hash(e.to_string()))?;
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| AuthError::Hash(e.to_string()))
}

/// Whether `password` matches the stored hash (false for a corrupt hash).
pub fn verify_password(password: &str, stored: &str) -> bool {
    PasswordHash::new(stored)
        .map(|h| {
            Argon2::default()
                .verify_password(password.as_bytes(), &h)
                .is_ok()
        })
        .unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_are_ordered_and_parsed() {
        assert!(Role::Viewer < Role::Operator && Role::Operator < Role::Admin);
        assert_eq!("operator".parse::<Role>().unwrap(), Role::Operator);
        assert!("root"
            .parse::<Role>()
            .unwrap_err()
            .to_string()
            .contains("viewer, operator or admin"));
    }

    #[test]
    fn secrets_are_random_and_stored_hashed() {
        let (a, ha) = new_secret().unwrap();
        let (b, _) = new_secret().unwrap();
        assert_ne!(a, b);
        assert_eq!(a.len(), 3 + 64);
        assert_eq!(ha, secret_hash(&a));
        assert_ne!(ha, a);
    }

    #[test]
    fn passwords_verify_only_when_right() {
        let h = hash_password("correct horse").unwrap();
        assert!(h.starts_with("$argon2id$"));
        assert!(verify_password("correct horse", &h));
        assert!(!verify_password("wrong horse", &h));
        assert!(!verify_password("x", "not a hash"));
        assert!(hash_password("short").is_err());
    }
}
