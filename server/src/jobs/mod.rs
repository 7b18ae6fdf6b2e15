//! Repair jobs: the pure state machine ([`state`]) and the runner that
//! persists its transitions and carries out their actions ([`runner`]).

pub mod runner;
pub mod state;

pub use runner::{
    Runner, RunnerError, Script, ScriptedExecutor, StepContext, StepExecutor, StepOutput,
};
pub use state::{step, Action, Event, Rejected, State, Step};
