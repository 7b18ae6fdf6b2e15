//! Repair jobs: the pure state machine ([`state`]). The runner that
//! persists its transitions and carries out their actions is
//! `crate::runner`.

pub mod state;
pub use state::{step, Action, Event, Rejected, State, Step};
