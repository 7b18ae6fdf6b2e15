//! `[http]` in config.toml: what one client on the shop LAN may hold of
//! the daemon. Connections (in all and per address), how long a request's
//! headers and body may take, how many topics a WebSocket may follow and
//! how large its messages may be, how often a login may fail, and how long
//! a dashboard session lives. Every default here is the value shown in the
//! shipped config.toml (a test in `config.rs` keeps the two equal).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// `[http]`: the daemon's limits for clients.
/// Why the `[http]` section or `server.bind` cannot be used; the
/// configuration turns it into its own error, naming the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidLimits {
    #[error("{}: {key} = {value} is out of range: expected {expected}", path.display())]
    OutOfRange {
        path: PathBuf,
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("{}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpLimits {
    /// Open connections in all; one more is closed at once.
    pub max_connections: usize,
    /// Open connections from one IP address.
    pub max_connections_per_address: usize,
    /// A client must have sent a request's complete headers this long
    /// after it connected (or after its previous request). ms.
    pub header_read_timeout_ms: u64,
    /// A request's body must have arrived this long after its headers. ms.
    pub body_read_timeout_ms: u64,
    /// A handler (body read included) must have answered by then; the
    /// client gets 408. WebSocket feeds and MTConnect streams are timed only
    /// until their first byte. ms.
    pub request_timeout_ms: u64,
    /// Topics one WebSocket may follow at once.
    pub max_topics_per_socket: usize,
    /// Largest message a WebSocket client may send, bytes.
    pub max_ws_message_bytes: usize,
    /// Failed logins allowed per user name and per address before each
    /// further try waits (the wait doubles per failure).
    pub login_failures_before_backoff: u32,
    /// The first wait after `login_failures_before_backoff` failures. ms.
    pub login_backoff_initial_ms: u64,
    /// The longest wait between two login tries. ms.
    pub login_backoff_max_ms: u64,
    /// A session unused this long is gone: log in again. Minutes.
    pub session_idle_minutes: u64,
    /// A session is gone this long after its login, used or not. Minutes.
    pub session_max_minutes: u64,
}

impl Default for HttpLimits {
    fn default() -> Self {
        HttpLimits {
            max_connections: 512,
            max_connections_per_address: 64,
            header_read_timeout_ms: 10_000,
            body_read_timeout_ms: 30_000,
            request_timeout_ms: 120_000,
            max_topics_per_socket: 64,
            max_ws_message_bytes: 65_536,
            login_failures_before_backoff: 5,
            login_backoff_initial_ms: 1_000,
            login_backoff_max_ms: 300_000,
            session_idle_minutes: 120,
            session_max_minutes: 720,
        }
    }
}

fn out_of_range(
    path: &Path,
    key: &'static str,
    value: u64,
    expected: &'static str,
) -> InvalidLimits {
    InvalidLimits::OutOfRange {
        path: path.to_owned(),
        key,
        value: value.to_string(),
        expected,
    }
}

/// Checks the ranges the types cannot express, and that `server.bind` is an
/// address the daemon can listen on (`IP:port` or `host:port`).
pub fn validate(limits: &HttpLimits, bind: &str, path: &Path) -> Result<(), InvalidLimits> {
    if let Err(reason) = check_bind(bind) {
        return Err(InvalidLimits::Invalid {
            path: path.to_owned(),
            reason: format!(
                "server.bind = {bind:?} is not an address to listen on: {reason}; use IP:PORT, e.g. \"0.0.0.0:8080\" or \"127.0.0.1:8080\""
            ),
        });
    }
    let checks: [(&'static str, u64, u64, u64, &'static str); 12] = [
        (
            "http.max_connections",
            limits.max_connections as u64,
            1,
            100_000,
            "1 to 100000",
        ),
        (
            "http.max_connections_per_address",
            limits.max_connections_per_address as u64,
            1,
            limits.max_connections as u64,
            "1 to http.max_connections",
        ),
        (
            "http.header_read_timeout_ms",
            limits.header_read_timeout_ms,
            100,
            600_000,
            "100 to 600000 ms",
        ),
        (
            "http.body_read_timeout_ms",
            limits.body_read_timeout_ms,
            100,
            3_600_000,
            "100 to 3600000 ms",
        ),
        (
            "http.request_timeout_ms",
            limits.request_timeout_ms,
            100,
            3_600_000,
            "100 to 3600000 ms",
        ),
        (
            "http.max_topics_per_socket",
            limits.max_topics_per_socket as u64,
            1,
            10_000,
            "1 to 10000",
        ),
        (
            "http.max_ws_message_bytes",
            limits.max_ws_message_bytes as u64,
            1024,
            16 << 20,
            "1024 to 16777216 bytes",
        ),
        (
            "http.login_failures_before_backoff",
            u64::from(limits.login_failures_before_backoff),
            1,
            1000,
            "1 to 1000",
        ),
        (
            "http.login_backoff_initial_ms",
            limits.login_backoff_initial_ms,
            1,
            3_600_000,
            "1 to 3600000 ms",
        ),
        (
            "http.login_backoff_max_ms",
            limits.login_backoff_max_ms,
            limits.login_backoff_initial_ms,
            86_400_000,
            "http.login_backoff_initial_ms to 86400000 ms",
        ),
        (
            "http.session_idle_minutes",
            limits.session_idle_minutes,
            1,
            limits.session_max_minutes,
            "1 to http.session_max_minutes",
        ),
        (
            "http.session_max_minutes",
            limits.session_max_minutes,
            1,
            525_600,
            "1 to 525600 minutes (a year)",
        ),
    ];
    for (key, value, lo, hi, expected) in checks {
        if !(lo..=hi).contains(&value) {
            return Err(out_of_range(path, key, value, expected));
        }
    }
    Ok(())
}

/// Whether `bind` is `IP:port`, `[IPv6]:port` or `hostname:port`.
fn check_bind(bind: &str) -> Result<(), String> {
    if bind.parse::<std::net::SocketAddr>().is_ok() {
        return Ok(());
    }
    let Some((host, port)) = bind.rsplit_once(':') else {
        return Err("it has no `:PORT`".to_owned());
    };
    port.parse::<u16>()
        .map_err(|_| format!("`{port}` is not a port (0 to 65535)"))?;
    let hostname = !host.is_empty()
        && host.len() <= 253
        && host.split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && label
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-')
                && !label.starts_with('-')
        });
    if hostname {
        Ok(())
    } else {
        Err(format!("`{host}` is neither an IP address nor a host name"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bind_must_be_an_address_with_a_port() {
        for good in [
            "127.0.0.1:8080",
            "0.0.0.0:0",
            "[::1]:8080",
            "localhost:8080",
        ] {
            assert!(check_bind(good).is_ok(), "{good}");
        }
        for bad in [
            "not-an-address",
            "127.0.0.1",
            "127.0.0.1:99999",
            ":8080",
            "a b:80",
        ] {
            assert!(check_bind(bad).is_err(), "{bad}");
        }
        let err = validate(
            &HttpLimits::default(),
            "not-an-address",
            Path::new("c.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("server.bind") && err.contains("IP:PORT"),
            "{err}"
        );
    }

    #[test]
    fn limits_out_of_range_are_named() {
        let limits = HttpLimits {
            max_topics_per_socket: 0,
            ..HttpLimits::default()
        };
        let err = validate(&limits, "127.0.0.1:8080", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("http.max_topics_per_socket"), "{err}");
        let limits = HttpLimits {
            session_idle_minutes: 10_000,
            ..HttpLimits::default()
        };
        assert!(validate(&limits, "127.0.0.1:8080", Path::new("c.toml")).is_err());
        assert!(validate(
            &HttpLimits::default(),
            "127.0.0.1:8080",
            Path::new("c.toml")
        )
        .is_ok());
    }
}
