//! mend-cell: the repair cell's devices (motion controller, PTA torch
//! bridge, scanner shim), the interlocks between them, and the port the
//! daemon's job executor drives them through. Each device is a trait with a
//! real driver and a simulator; the simulator speaks the same wire protocol
//! over a byte transport (pty, loopback socket or an in-memory duplex), so
//! the protocol code under test is the code that runs on the shop floor.
//!
//! The crate depends on mend-geometry only (G-code front end, kinematics,
//! the simulated scene): it knows nothing of jobs, the store or the HTTP
//! API. It takes its settings as values ([`config::CellSections`]), a
//! calibration as a value ([`Calibration`]), and hands its announcements to
//! an [`events::EventSink`] the daemon maps into its own events.
//!
//! This file holds what every part shares: the status snapshot the daemon
//! publishes (REST `/api/v1/cell/status`, WebSocket topic `cell`, MTConnect,
//! metrics, dashboard), the device traits and the hardware error.
//!
//! Layout:
//! - `port`: [`CellOps`], the executor's view of the cell, and the values
//!   that cross it.
//! - `config`: the config.toml sections the cell reads.
//! - `events`: what the cell announces, and where it sends it.
//! - `transport`: the byte transport (`AsyncRead + AsyncWrite`), serial and
//!   socket openers, ptys for simulators.
//! - `motion/`: KFLOP and grbl drivers, their simulators, the streamer.
//! - `torch/`: the PTA bridge driver and its simulator.
//! - `scanner/`: the scanner shim client and the simulated shim.
//! - `cell`: owns one of each, enforces the interlocks, publishes [`CellSnapshot`].
//! - `runtime`: the cell the daemon runs, built from its settings.
//! - `world`: the simulated part on the table, and the faults it can have.
//! - `calibration`: the thesis §3.2.2 routines' inputs and stored values.
//! - `fakes` (feature `sim`): in-memory motion and scanner for tests.

pub mod calibration;
pub mod cell;
pub mod config;
pub mod events;
#[cfg(feature = "sim")]
pub mod fakes;
pub mod motion;
pub mod port;
pub mod publish;
pub mod runtime;
pub mod scanner;
pub mod sim_settings;
pub mod torch;
pub mod transport;
#[cfg(feature = "sim")]
pub mod world;

pub use port::{Calibration, CellOps, ProgramKind, SimHint};

use futures_util::future::BoxFuture;
use serde::{Deserialize, Serialize};
use tokio::sync::watch;

/// Machine position: X Y Z in mm, A (yaw) and B (pitch) in degrees, machine
/// coordinates (not work offsets).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct AxesPosition {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub a: f64,
    pub b: f64,
}

/// What the motion controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MotionState {
    /// No link to the controller.
    #[default]
    Disconnected,
    Idle,
    /// Executing a program or a move.
    Running,
    /// Feed hold: motion decelerated to a stop, resumable.
    Hold,
    Homing,
    Jog,
    /// The controller raised an alarm; see `MotionStatus::alarm`.
    Alarm,
}

/// Live motion status, published at ≥ 10 Hz.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct MotionStatus {
    pub connected: bool,
    pub state: MotionState,
    pub position: AxesPosition,
    /// Commanded feed, mm/min.
    pub feed_mm_per_min: f64,
    /// Spindle speed, rpm (0 when off).
    pub spindle_rpm: f64,
    /// 1-based line of the program in execution, if any.
    pub program_line: Option<u64>,
    /// Controller buffer fill, 0 (empty) to 1 (full).
    pub buffer_fill: f64,
    /// The controller's alarm text, when in alarm.
    pub alarm: Option<String>,
}

/// Live PTA torch (bridge) status.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct TorchStatus {
    pub connected: bool,
    pub pilot: bool,
    pub arc: bool,
    pub powder: bool,
    /// Arc-current set-point, code 0–63, and what it means in amperes.
    pub current_code: u8,
    pub current_a: f64,
    /// Powder-gas flow set-point, code 0–63, and what it means in l/min.
    pub gas_code: u8,
    pub gas_l_per_min: f64,
    /// The bridge's watchdog dropped the relays; `HELLO` re-arms it.
    pub watchdog_tripped: bool,
    /// Why the link is not trusted (garbage, no acknowledgement, closed),
    /// in words for the operator; cleared by a successful `HELLO`.
    pub fault: Option<String>,
}

/// Scanner shim status.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ScannerStatus {
    pub connected: bool,
    /// Device name the shim reports.
    pub device: String,
}

/// Position of the torch slide (clearance unit): up for milling, down for
/// deposition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ClearanceUnit {
    #[default]
    Up,
    Down,
}

/// How the daemon reaches one device, as far as it can tell.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct DeviceLink {
    /// `sim` (a simulator inside the daemon), `pty` (a pseudo-terminal: a
    /// simulator in another process, e.g. `mendcell sim`), `serial`,
    /// `socket` (KMotionServer) or `http`.
    pub link: String,
    /// Whether what answers is a simulator: `sim` and `pty` links, and a
    /// shim with `[scanner] sim_world = true` (only `mendcell sim`'s has it).
    pub simulated: bool,
    /// Driver and address in words, e.g. `kflop driver on /dev/kflop`.
    pub detail: String,
}

/// What the daemon talks to, per device.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CellDevices {
    pub motion: DeviceLink,
    pub torch: DeviceLink,
    pub scanner: DeviceLink,
}

impl CellDevices {
    /// `sim` when every device is simulated inside the daemon,
    /// `sim-process` when every device is simulated and some in another
    /// process (`mendcell sim`), `hardware` when none is simulated, `mixed`
    /// otherwise.
    pub fn kind(&self) -> &'static str {
        let all = [&self.motion, &self.torch, &self.scanner];
        if all.iter().all(|d| d.link == "sim") {
            "sim"
        } else if all.iter().all(|d| d.simulated) {
            "sim-process"
        } else if all.iter().all(|d| !d.simulated) {
            "hardware"
        } else {
            "mixed"
        }
    }
}

/// Everything the cell's devices report, as one snapshot. The daemon keeps
/// the latest in a `watch` channel and publishes it at `cell.status_hz`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CellSnapshot {
    /// `sim`, `sim-process`, `hardware` or `mixed` ([`CellDevices::kind`]).
    pub kind: String,
    /// What the daemon talks to, per device (boxed: the snapshot travels
    /// in every status event).
    pub devices: Box<CellDevices>,
    pub motion: MotionStatus,
    pub torch: TorchStatus,
    pub scanner: ScannerStatus,
    pub clearance_unit: ClearanceUnit,
    /// The e-stop is latched; an operator must reset it.
    pub estop: bool,
    /// Motion is armed for a deposition program (the arc interlock).
    pub deposition_armed: bool,
    /// Name of the program running (e.g. `job-12/mill.nc`), if any.
    pub program: Option<String>,
    /// Job whose program is running, if any.
    pub job_id: Option<i64>,
    /// Milliseconds since the Unix epoch when the snapshot was taken.
    pub time_ms: u64,
}

/// A device fault or refusal, in words for the operator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HardwareError {
    #[error("{device} is not connected: {detail}")]
    NotConnected {
        device: &'static str,
        detail: String,
    },
    #[error("{device} did not answer within {timeout_ms} ms")]
    Timeout {
        device: &'static str,
        timeout_ms: u64,
    },
    #[error("{device} answered garbage: {detail}")]
    Protocol {
        device: &'static str,
        detail: String,
    },
    #[error("{device} reported an error: {detail}")]
    Device {
        device: &'static str,
        detail: String,
    },
    #[error("controller alarm: {0}")]
    Alarm(String),
    #[error("refused by interlock: {0}")]
    Interlock(String),
    #[error("stopped by e-stop")]
    EStop,
    /// The cell's safe state stopped a running program: why it latched (an
    /// operator's e-stop, a device fault).
    #[error("stopped: {0}")]
    Stopped(String),
    #[error("aborted")]
    Aborted,
}

/// What a `kind = "sim"` device answers in a build without simulators.
pub fn no_simulators(device: &'static str) -> HardwareError {
    HardwareError::Device {
        device,
        detail: format!(
            "this build has no simulators (mend-cell without its `sim` feature); \
             set [{device}] kind to the real device in config.toml"
        ),
    }
}

/// An M-code the motion layer hands to the daemon, in program order, after
/// the motion queue has drained (PROTOCOLS.md "Program dialect").
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceAction {
    /// M-code number (100–119 for the cell's own, or the clearance-unit code).
    pub code: u32,
    /// Its P word, if any.
    pub p: Option<f64>,
    /// 1-based program line.
    pub line: usize,
}

/// Carries out device actions for a running program (torch, scanner,
/// clearance unit). The program waits for each to finish.
pub trait ActionHandler: Send + Sync {
    fn act(&self, action: DeviceAction) -> BoxFuture<'_, Result<(), HardwareError>>;
}

/// How a program run ended.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ProgramReport {
    pub lines_sent: u64,
    pub moves: u64,
    pub elapsed_s: f64,
}

/// A motion controller (KFLOP or grbl), real or simulated.
pub trait Motion: Send + Sync {
    /// Latest status; updated at ≥ 10 Hz while connected.
    fn status(&self) -> watch::Receiver<MotionStatus>;
    /// Streams a parsed program with flow control, handing device M-codes
    /// to `actions` in order. Resolves when the program has finished moving.
    fn run_program<'a>(
        &'a self,
        program: &'a mend_geometry::gcode::Program,
        actions: &'a dyn ActionHandler,
    ) -> BoxFuture<'a, Result<ProgramReport, HardwareError>>;
    /// Decelerates to a stop, resumable.
    fn feed_hold(&self) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>>;
    /// Stops motion now and flushes the buffer; a running program fails.
    fn abort(&self) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn home(&self) -> BoxFuture<'_, Result<(), HardwareError>>;
    /// The machine position now: a fresh reading where the controller
    /// allows one (programs are interpreted from it), else the latest status.
    fn position(&self) -> BoxFuture<'_, Result<AxesPosition, HardwareError>> {
        let p = self.status().borrow().position;
        Box::pin(async move { Ok(p) })
    }
    /// Jogs one axis (`'X'`…`'B'`) by `distance` (mm or deg) at `feed` mm/min.
    fn jog(&self, axis: char, distance: f64, feed: f64)
        -> BoxFuture<'_, Result<(), HardwareError>>;
}

/// The PTA torch bridge, real or simulated.
pub trait Torch: Send + Sync {
    fn status(&self) -> watch::Receiver<TorchStatus>;
    /// Re-arms after BOOT / WATCHDOG (`HELLO`).
    fn hello(&self) -> BoxFuture<'_, Result<String, HardwareError>>;
    fn set_current(&self, code: u8) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn set_gas(&self, code: u8) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn pilot(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn arc(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>>;
    fn powder(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>>;
    /// Arc, pilot and powder off, set-points 0, in that order. Never fails
    /// silently: an error means the bridge could not confirm.
    fn all_off(&self) -> BoxFuture<'_, Result<(), HardwareError>>;
}

/// A raw view from the scanner shim: PLY bytes in the scanner frame.
#[derive(Debug, Clone)]
pub struct RawView {
    pub ply: Vec<u8>,
    /// The shim's `X-Frame-Info` JSON.
    pub frame_info: serde_json::Value,
}

/// Scan settings sent with `POST /scan`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanRequest {
    pub exposure_ms: f64,
    pub laser_power: u32,
    pub timeout_ms: u64,
}

/// The scanner shim, real or simulated.
pub trait Scanner: Send + Sync {
    fn status(&self) -> watch::Receiver<ScannerStatus>;
    fn scan(&self, request: ScanRequest) -> BoxFuture<'_, Result<RawView, HardwareError>>;
}
