//! The daemon on the shop LAN: one test binary (each module one concern)
//! so the suite links once.

#[path = "../common/mod.rs"]
mod common;

mod lan_auth;
mod lan_cell;
mod lan_contract;
mod lan_errors;
mod lan_limits;
mod lan_webhooks;
