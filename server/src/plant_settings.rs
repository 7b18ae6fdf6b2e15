//! Settings of the plant integration: `[mtconnect]`, `[webhooks]`
//! and `[metrics]` in config.toml. Every default here is the value shown in
//! the shipped config.toml (a test in `config.rs` keeps the two equal).

use ipnet::IpNet;
use serde::{Deserialize, Serialize};

/// `[mtconnect]`: the MTConnect agent served at `/mtconnect`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MtconnectSettings {
    /// Observations kept in the ring buffer (MTConnect Part 1 §8.3: the
    /// agent's `bufferSize`). A client that falls further behind gets
    /// OUT_OF_RANGE and starts again from `/current`.
    pub buffer_size: u32,
    /// The device's `uuid`: unique and stable for this cell in the plant.
    pub device_uuid: String,
    /// The device's `name`, as monitoring shows it.
    pub device_name: String,
    /// Streaming (`interval=`): a document at least this often even when
    /// nothing changed, unless the client asks for another `heartbeat`. ms.
    pub heartbeat_ms: u64,
}

impl Default for MtconnectSettings {
    fn default() -> Self {
        MtconnectSettings {
            buffer_size: 131_072,
            device_uuid: "mendcell-cell-1".to_owned(),
            device_name: "mendcell".to_owned(),
            heartbeat_ms: 10_000,
        }
    }
}

/// `[webhooks]`: how job events are delivered to MES webhooks.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct WebhookSettings {
    /// Attempts per delivery, the first one included.
    pub max_attempts: u32,
    /// Wait before the second attempt; doubles each attempt. ms.
    pub initial_backoff_ms: u64,
    /// Longest wait between two attempts. ms.
    pub max_backoff_ms: u64,
    /// An attempt that has no answer after this is a failure. ms.
    pub timeout_ms: u64,
    /// Networks (CIDR) webhook targets may be in; empty: none (see
    /// `crate::webhooks::check_target`).
    pub allowed_networks: Vec<IpNet>,
}

impl Default for WebhookSettings {
    fn default() -> Self {
        WebhookSettings {
            max_attempts: 8,
            initial_backoff_ms: 1_000,
            max_backoff_ms: 300_000,
            timeout_ms: 10_000,
            allowed_networks: Vec::new(),
        }
    }
}

/// `[metrics]`: who may read `/metrics` and `/mtconnect/*` without a token.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsSettings {
    /// Networks (CIDR) whose clients read without a token; everyone else
    /// needs a viewer token (Moonraker's `trusted_clients` idea).
    pub trusted_networks: Vec<IpNet>,
}

impl Default for MetricsSettings {
    fn default() -> Self {
        MetricsSettings {
            trusted_networks: vec![
                IpNet::V4("127.0.0.0/8".parse().expect("a valid literal")),
                IpNet::V6("::1/128".parse().expect("a valid literal")),
            ],
        }
    }
}

/// `[fleet]`: this cell among others sharing one PostgreSQL database.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FleetSettings {
    /// This cell's id, unique in the plant; every job and artifact row
    /// carries it and a daemon touches only its own cell's jobs. Empty: a
    /// database of its own (one cell).
    pub cell_id: String,
}

/// A value out of range: the key, the value, what is expected.
pub type OutOfRange = (&'static str, String, &'static str);

fn out_of_range(key: &'static str, value: impl ToString, expected: &'static str) -> OutOfRange {
    (key, value.to_string(), expected)
}

/// Checks the ranges the types cannot express.
pub fn validate(
    mtconnect: &MtconnectSettings,
    webhooks: &WebhookSettings,
    fleet: &FleetSettings,
) -> Result<(), OutOfRange> {
    if fleet.cell_id.len() > 64
        || !fleet
            .cell_id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        return Err(out_of_range(
            "fleet.cell_id",
            &fleet.cell_id,
            "at most 64 characters: letters, digits, - _ .",
        ));
    }
    if !(16..=16_777_216).contains(&mtconnect.buffer_size) {
        return Err(out_of_range(
            "mtconnect.buffer_size",
            mtconnect.buffer_size,
            "16 to 16777216 observations",
        ));
    }
    let uuid_ok = |s: &str| {
        !s.is_empty()
            && s.len() <= 255
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.:".contains(c))
    };
    if !uuid_ok(&mtconnect.device_uuid) {
        return Err(out_of_range(
            "mtconnect.device_uuid",
            &mtconnect.device_uuid,
            "1 to 255 characters: letters, digits, - _ . :",
        ));
    }
    if !uuid_ok(&mtconnect.device_name) {
        return Err(out_of_range(
            "mtconnect.device_name",
            &mtconnect.device_name,
            "1 to 255 characters: letters, digits, - _ . :",
        ));
    }
    if !(100..=3_600_000).contains(&mtconnect.heartbeat_ms) {
        return Err(out_of_range(
            "mtconnect.heartbeat_ms",
            mtconnect.heartbeat_ms,
            "100 ms to 1 hour",
        ));
    }
    if !(1..=100).contains(&webhooks.max_attempts) {
        return Err(out_of_range(
            "webhooks.max_attempts",
            webhooks.max_attempts,
            "1 to 100",
        ));
    }
    if webhooks.initial_backoff_ms == 0 || webhooks.max_backoff_ms < webhooks.initial_backoff_ms {
        return Err(out_of_range(
            "webhooks.initial_backoff_ms",
            webhooks.initial_backoff_ms,
            "at least 1 ms and at most webhooks.max_backoff_ms",
        ));
    }
    if !(100..=600_000).contains(&webhooks.timeout_ms) {
        return Err(out_of_range(
            "webhooks.timeout_ms",
            webhooks.timeout_ms,
            "100 ms to 10 minutes",
        ));
    }
    Ok(())
}
