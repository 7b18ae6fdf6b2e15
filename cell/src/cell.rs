//! The cell: one motion controller, one PTA torch, one scanner, and the
//! interlocks between them (DESIGN.md "Hardware").
//!
//! - It publishes one [`CellSnapshot`] (the three device statuses merged with
//!   its own state) at `cell.status_hz`.
//! - It runs programs ([`Cell::run_program`]) and carries out their device
//!   M-codes in program order ([`ActionHandler`]): M100/M101 arc, M102 P
//!   current code, M103 P gas code, M104/M105 pilot, M106/M107 powder gas,
//!   M119 scan trigger, and the clearance-unit codes from `[cell]`.
//! - Interlocks: the pilot and the arc only in a deposition program with
//!   motion armed; the arc only with the pilot burning and the gas flowing
//!   for `torch.pre_flow_s`; the gas off only with the arc off and at least
//!   `torch.post_flow_s` after it went off.
//! - Safety: `estop()` and every fault (lost heartbeat, bridge garbage or
//!   silence, controller alarm or link loss, a failed device action) turn
//!   the ARC OFF FIRST, then stop motion (`Motion::abort`), then switch the
//!   rest of the torch off, latch the e-stop and announce it. Nothing
//!   re-arms by itself: the cell starts latched, and only [`Cell::reset`]
//!   (an operator) clears the latch.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::FutureExt;
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, watch};
use tokio::task::AbortHandle;
use tokio::time::Instant;

use super::torch::{TorchTables, MAX_CODE};
use super::{
    ActionHandler, CellDevices, CellSnapshot, ClearanceUnit, DeviceAction, DeviceLink,
    HardwareError, Motion, MotionState, ProgramReport, RawView, ScanRequest, Scanner, Torch,
};
use crate::events::{DeviceEvent, EventSink};
pub use crate::port::ProgramKind;
use mend_geometry::gcode::{GcodeConfig, GcodeError};

/// `[cell]` in config.toml.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CellSettings {
    /// How often the cell status is published, Hz.
    pub status_hz: f64,
    /// M-code that raises the torch slide (clearance unit) for milling.
    pub clearance_up_code: u32,
    /// M-code that lowers the torch slide for deposition.
    pub clearance_down_code: u32,
}

impl Default for CellSettings {
    fn default() -> Self {
        CellSettings {
            status_hz: 10.0,
            clearance_up_code: 108,
            clearance_down_code: 109,
        }
    }
}

impl CellSettings {
    /// What is out of range: key, value, what is expected.
    pub fn check(&self) -> Result<(), (&'static str, String, &'static str)> {
        if !(self.status_hz.is_finite() && (1.0..=100.0).contains(&self.status_hz)) {
            return Err((
                "cell.status_hz",
                self.status_hz.to_string(),
                "1 to 100 Hz (the dashboard needs at least 10)",
            ));
        }
        let taken = [100, 101, 102, 103, 104, 105, 106, 107, M_SCAN];
        for (key, code) in [
            ("cell.clearance_up_code", self.clearance_up_code),
            ("cell.clearance_down_code", self.clearance_down_code),
        ] {
            // The G-code front end hands M100–M119 to the daemon.
            if !(100..=119).contains(&code) || taken.contains(&code) {
                return Err((
                    key,
                    code.to_string(),
                    "an M-code in 108–118 (M100–M107 and M119 are the torch and scanner)",
                ));
            }
        }
        if self.clearance_up_code == self.clearance_down_code {
            return Err((
                "cell.clearance_down_code",
                self.clearance_down_code.to_string(),
                "a code different from cell.clearance_up_code",
            ));
        }
        Ok(())
    }
}

/// Program dialect (PROTOCOLS.md, thesis Table 4.1).
const M_ARC_ON: u32 = 100;
const M_ARC_OFF: u32 = 101;
const M_CURRENT: u32 = 102;
const M_GAS_CODE: u32 = 103;
const M_PILOT_ON: u32 = 104;
const M_PILOT_OFF: u32 = 105;
const M_GAS_ON: u32 = 106;
const M_GAS_OFF: u32 = 107;
const M_SCAN: u32 = 119;
/// Program stop and optional stop, as the G-code front end hands them over.
const M_PROGRAM_STOP: u32 = 0;
const M_OPTIONAL_STOP: u32 = 1;
/// Tool change, with the T number as its P.
const M_TOOL_CHANGE: u32 = 6;

/// Everything the cell needs besides its devices.
#[derive(Debug, Clone)]
pub struct CellConfig {
    pub cell: CellSettings,
    pub tables: TorchTables,
    pub pre_flow: Duration,
    pub post_flow: Duration,
    /// What M119 sends to the scanner.
    pub scan: ScanRequest,
    /// How programs are parsed (work offsets, start position).
    pub gcode: GcodeConfig,
    /// Where the devices are, to say in the snapshot what the daemon talks
    /// to ([`DeviceAddresses::describe`]).
    pub addresses: DeviceAddresses,
    /// The cutter in the spindle (`[toolpath.mill] tool`): the cell has no
    /// tool changer, so an M6 must ask for this one.
    pub spindle_tool: u32,
}

/// Where config.toml puts each device: what [`CellDevices`] is made from.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceAddresses {
    /// `[motion] kind = "sim"`: the simulator inside the daemon.
    pub motion_in_process: bool,
    /// `kflop` or `grbl`.
    pub motion_protocol: String,
    /// `[motion] device`.
    pub motion_device: String,
    pub torch_in_process: bool,
    /// `[torch] device`.
    pub torch_device: String,
    pub scanner_in_process: bool,
    /// `[scanner] url`.
    pub scanner_url: String,
    /// `[scanner] sim_world`: the shim is `mendcell sim`'s.
    pub scanner_sim_world: bool,
}

impl DeviceAddresses {
    /// What each device is, looking at the links as they are now: a serial
    /// path that resolves into `/dev/pts/` is a pseudo-terminal, which no
    /// USB controller or bridge is (the KFLOP's FTDI port is a ttyUSB, an
    /// Arduino's a ttyACM), so a simulator answers there.
    pub fn describe(&self) -> CellDevices {
        let serial = |driver: &str, device: &str| -> DeviceLink {
            if device.starts_with("tcp:") || device.starts_with("unix:") {
                return DeviceLink {
                    link: "socket".into(),
                    simulated: false,
                    detail: format!("{driver} driver on {device} (KMotionServer socket)"),
                };
            }
            let resolved = std::fs::canonicalize(device).ok();
            match resolved.as_deref() {
                Some(target) if target.starts_with("/dev/pts") => DeviceLink {
                    link: "pty".into(),
                    simulated: true,
                    detail: format!(
                        "{driver} driver on {device} -> {} (a pseudo-terminal: a simulator such as `mendcell sim` answers)",
                        target.display()
                    ),
                },
                Some(target) if target != std::path::Path::new(device) => DeviceLink {
                    link: "serial".into(),
                    simulated: false,
                    detail: format!("{driver} driver on {device} -> {}", target.display()),
                },
                Some(_) => DeviceLink {
                    link: "serial".into(),
                    simulated: false,
                    detail: format!("{driver} driver on {device}"),
                },
                None => DeviceLink {
                    link: "serial".into(),
                    simulated: false,
                    detail: format!("{driver} driver on {device} (not there now)"),
                },
            }
        };
        let in_process = |detail: String| DeviceLink {
            link: "sim".into(),
            simulated: true,
            detail,
        };
        let motion = if self.motion_in_process {
            in_process(format!(
                "{} driver on a pty to the {} simulator inside the daemon",
                self.motion_protocol, self.motion_protocol
            ))
        } else {
            serial(&self.motion_protocol, &self.motion_device)
        };
        let torch = if self.torch_in_process {
            in_process(
                "PTA bridge driver on an in-memory link to the bridge simulator inside the daemon"
                    .into(),
            )
        } else {
            serial("PTA bridge", &self.torch_device)
        };
        let scanner = if self.scanner_in_process {
            in_process("shim client to the simulated shim inside the daemon".into())
        } else {
            DeviceLink {
                link: "http".into(),
                simulated: self.scanner_sim_world,
                detail: if self.scanner_sim_world {
                    format!(
                        "shim client at {} (`mendcell sim`'s simulated shim: scanner.sim_world = true)",
                        self.scanner_url
                    )
                } else {
                    format!("shim client at {}", self.scanner_url)
                },
            }
        };
        CellDevices {
            motion,
            torch,
            scanner,
        }
    }
}

/// A frame taken by M119, for the job to store.
#[derive(Debug, Clone)]
pub struct CapturedView {
    pub job_id: Option<i64>,
    pub program: String,
    /// Program line of the M119.
    pub line: usize,
    /// Table angles when the frame was taken, degrees.
    pub alpha_deg: f64,
    pub beta_deg: f64,
    pub view: RawView,
}

/// Why a program did not run to its end.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CellError {
    /// The program text is not valid G-code for our front end.
    #[error("program {name} cannot run: {source}; check it with `mendcell gcode check`")]
    Program {
        name: String,
        #[source]
        source: GcodeError,
    },
    #[error(transparent)]
    Hardware(#[from] HardwareError),
}

/// One step of the cell's safe-state sequence as it was carried out: the
/// record a test (or an investigation) reads to check the order, arc off
/// strictly before motion stop, even when neither device could answer.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyStep {
    /// `arc off`, `motion stop` or `torch off`.
    pub what: &'static str,
    /// Wall clock, when the cell started and finished the step.
    pub started: std::time::Instant,
    pub finished: std::time::Instant,
    /// Why the device did not confirm it, if it did not.
    pub unconfirmed: Option<String>,
}

/// One run of the safe-state sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeStateRecord {
    /// Why it ran (`e-stop by …`, the fault).
    pub why: String,
    pub steps: Vec<SafetyStep>,
}

/// How many safe-state runs [`Cell::safe_state_log`] keeps.
const SAFE_STATE_LOG: usize = 16;

#[derive(Debug, Clone)]
struct Running {
    name: String,
    job_id: Option<i64>,
}

#[derive(Debug)]
struct State {
    estop: bool,
    running: Option<Running>,
    deposition_armed: bool,
    clearance: ClearanceUnit,
    gas_on_since: Option<Instant>,
    arc_off_at: Option<Instant>,
    /// A feed hold put the arc out; resume strikes it again.
    arc_held: bool,
    /// Why the e-stop latched last (an operator, a device fault): a program
    /// the safe state stopped fails with this, not a bare "aborted".
    latched_by: Option<String>,
    /// The last safe-state runs, oldest first.
    safe_state_log: std::collections::VecDeque<SafeStateRecord>,
}

struct Inner {
    motion: Arc<dyn Motion>,
    torch: Arc<dyn Torch>,
    scanner: Arc<dyn Scanner>,
    config: CellConfig,
    events: EventSink,
    state: Mutex<State>,
    snapshot: watch::Sender<CellSnapshot>,
    /// What the daemon talks to; looked at again when a link comes up
    /// (a pty appears only once its simulator runs).
    devices: Mutex<CellDevices>,
    views: mpsc::UnboundedSender<CapturedView>,
    /// One safe-state sequence at a time.
    safety: tokio::sync::Mutex<()>,
}

/// The cell. Dropping it stops its status and supervision tasks.
pub struct Cell {
    inner: Arc<Inner>,
    tasks: Vec<AbortHandle>,
}

impl Drop for Cell {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// Which device an error is about, for [`DeviceEvent::Fault`].
fn device_of(e: &HardwareError) -> &'static str {
    match e {
        HardwareError::NotConnected { device, .. }
        | HardwareError::Timeout { device, .. }
        | HardwareError::Protocol { device, .. }
        | HardwareError::Device { device, .. } => device,
        HardwareError::Alarm(_) => "motion",
        HardwareError::Interlock(_)
        | HardwareError::EStop
        | HardwareError::Stopped(_)
        | HardwareError::Aborted => "cell",
    }
}

impl Cell {
    /// Builds the cell around its devices and starts publishing its status
    /// and watching for faults. It starts with the e-stop latched: an
    /// operator [`Cell::reset`]s it. Frames taken by M119 arrive on the
    /// returned receiver. Needs a Tokio runtime.
    pub fn new(
        motion: Arc<dyn Motion>,
        torch: Arc<dyn Torch>,
        scanner: Arc<dyn Scanner>,
        config: CellConfig,
        events: EventSink,
    ) -> (Cell, mpsc::UnboundedReceiver<CapturedView>) {
        let (views, views_rx) = mpsc::unbounded_channel();
        let devices = config.addresses.describe();
        let (snapshot, _) = watch::channel(CellSnapshot {
            kind: devices.kind().to_owned(),
            devices: Box::new(devices.clone()),
            estop: true,
            ..CellSnapshot::default()
        });
        let period = Duration::from_secs_f64(1.0 / config.cell.status_hz.clamp(1.0, 100.0));
        let inner = Arc::new(Inner {
            motion,
            torch,
            scanner,
            config,
            events,
            state: Mutex::new(State {
                estop: true,
                running: None,
                deposition_armed: false,
                clearance: ClearanceUnit::Up,
                gas_on_since: None,
                arc_off_at: None,
                arc_held: false,
                latched_by: None,
                safe_state_log: std::collections::VecDeque::new(),
            }),
            snapshot,
            devices: Mutex::new(devices),
            views,
            safety: tokio::sync::Mutex::new(()),
        });
        inner.publish();
        let publisher = {
            let inner = inner.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tick.tick().await;
                    inner.publish();
                }
            })
        };
        let supervisor = tokio::spawn(supervise(inner.clone()));
        (
            Cell {
                inner,
                tasks: vec![publisher.abort_handle(), supervisor.abort_handle()],
            },
            views_rx,
        )
    }

    /// The latest snapshot, updated at `cell.status_hz` and on every change
    /// of the cell's own state.
    pub fn snapshot(&self) -> watch::Receiver<CellSnapshot> {
        self.inner.snapshot.subscribe()
    }

    pub fn motion(&self) -> &Arc<dyn Motion> {
        &self.inner.motion
    }

    pub fn torch(&self) -> &Arc<dyn Torch> {
        &self.inner.torch
    }

    pub fn scanner(&self) -> &Arc<dyn Scanner> {
        &self.inner.scanner
    }

    /// The last safe-state runs (e-stops, faults), oldest first, each with
    /// its steps in the order the cell ran them.
    pub fn safe_state_log(&self) -> Vec<SafeStateRecord> {
        self.inner.lock().safe_state_log.iter().cloned().collect()
    }

    /// E-stop: arc off first, then motion stopped, the rest of the torch
    /// off; the latch stays until [`Cell::reset`].
    pub async fn estop(&self, by: &str) {
        self.inner.safe_state(&format!("e-stop by {by}")).await;
        self.inner
            .events
            .send(DeviceEvent::EStop { by: by.to_owned() });
    }

    /// Feed hold: always allowed. A burning arc goes off first: a torch
    /// standing still over the part melts through it. [`Cell::resume`]
    /// strikes it again.
    pub async fn feed_hold(&self) -> Result<(), HardwareError> {
        if self.inner.torch.status().borrow().arc {
            self.inner.torch.arc(false).await?;
            let mut s = self.inner.lock();
            s.arc_off_at = Some(Instant::now());
            s.arc_held = true;
        }
        self.inner.motion.feed_hold().await
    }

    /// Resumes after a feed hold, striking the arc again first if the hold
    /// put it out (the same interlocks as M100); refused while latched.
    pub async fn resume(&self) -> Result<(), HardwareError> {
        self.inner.check_not_latched()?;
        let held = self.inner.lock().arc_held;
        if held {
            let kind = if self.inner.lock().deposition_armed {
                ProgramKind::Deposit
            } else {
                ProgramKind::Mill
            };
            self.inner
                .check_arc_allowed(kind, "resuming with the arc", 0)?;
            if !self.inner.torch.status().borrow().pilot {
                return Err(HardwareError::Interlock(
                    "resuming with the arc: the pilot arc is off".into(),
                ));
            }
            self.inner.torch.arc(true).await?;
            self.inner.lock().arc_held = false;
        }
        self.inner.motion.resume().await
    }

    /// Homes the axes; refused while latched or while a program runs.
    pub async fn home(&self) -> Result<(), HardwareError> {
        self.inner.check_manual_motion("homing")?;
        self.inner.motion.home().await
    }

    /// Jogs one axis; refused while latched or while a program runs.
    pub async fn jog(&self, axis: char, distance: f64, feed: f64) -> Result<(), HardwareError> {
        self.inner.check_manual_motion("jogging")?;
        self.inner.motion.jog(axis, distance, feed).await
    }

    /// An operator re-arms the cell: the bridge greeted again (`HELLO`,
    /// which clears its watchdog latch), every torch output confirmed off,
    /// then the e-stop latch cleared. Refused while a program runs or the
    /// controller is in alarm or not connected.
    pub async fn reset(&self, by: &str) -> Result<(), HardwareError> {
        let _guard = self.inner.safety.lock().await;
        let running = self.inner.lock().running.clone();
        if let Some(r) = running {
            return Err(HardwareError::Interlock(format!(
                "program {} is running; abort it before resetting",
                r.name
            )));
        }
        let motion = self.inner.motion.status().borrow().clone();
        if !motion.connected {
            return Err(HardwareError::NotConnected {
                device: "motion",
                detail: "the motion controller is not connected; check its USB link, then reset"
                    .into(),
            });
        }
        if motion.state == MotionState::Alarm {
            return Err(HardwareError::Alarm(format!(
                "{}; clear the controller alarm, then reset",
                motion.alarm.unwrap_or_default()
            )));
        }
        self.inner.torch.hello().await?;
        self.inner.torch.all_off().await?;
        {
            let mut s = self.inner.lock();
            s.estop = false;
            s.gas_on_since = None;
            s.arc_off_at = None;
            s.latched_by = None;
        }
        tracing::info!("cell reset by {by}");
        self.inner.publish();
        Ok(())
    }

    /// Runs `program_text` as `name` for `job_id`: parsed by our G-code
    /// front end, streamed by the motion controller, its device M-codes
    /// carried out here in order. A deposition program arms motion for the
    /// arc while it runs. On any failure the cell goes to its safe state
    /// (arc off first, motion stopped, latched) before this returns; at a
    /// normal end, anything of the torch still on is switched off (with the
    /// gas post-flow).
    pub async fn run_program(
        &self,
        name: &str,
        job_id: Option<i64>,
        program_text: &str,
        kind: ProgramKind,
    ) -> Result<ProgramReport, CellError> {
        // Interpreted from where the machine is, so the first move starts
        // there (the motion drivers refuse a program that starts elsewhere).
        let mut gcode = self.inner.config.gcode.clone();
        let here = self.inner.motion.position().await?;
        gcode.start = mend_geometry::gcode::Position::new(here.x, here.y, here.z, here.a, here.b);
        let program =
            mend_geometry::gcode::parse_program(program_text, &gcode).map_err(|source| {
                CellError::Program {
                    name: name.to_owned(),
                    source,
                }
            })?;
        {
            let mut s = self.inner.lock();
            if s.estop {
                return Err(HardwareError::Interlock(
                    "the e-stop is latched; an operator must reset the cell first".into(),
                )
                .into());
            }
            if let Some(r) = &s.running {
                return Err(HardwareError::Interlock(format!(
                    "program {} is already running",
                    r.name
                ))
                .into());
            }
            let armed = if kind == ProgramKind::Deposit {
                let motion = self.inner.motion.status().borrow().clone();
                if !motion.connected || motion.state == MotionState::Alarm {
                    return Err(HardwareError::Interlock(format!(
                        "deposition needs the motion controller connected and out of alarm (it is {:?})",
                        motion.state
                    ))
                    .into());
                }
                true
            } else {
                false
            };
            s.running = Some(Running {
                name: name.to_owned(),
                job_id,
            });
            s.deposition_armed = armed;
        }
        self.inner.publish();
        let handler = Actions {
            inner: &self.inner,
            kind,
        };
        let result = self.inner.motion.run_program(&program, &handler).await;
        let (latched, latched_by) = {
            let s = self.inner.lock();
            (s.estop, s.latched_by.clone())
        };
        let result = match result {
            // Stopped by the cell's safe state (an e-stop, a device fault):
            // the program fails with that cause, and the safe state has
            // already run, so no second fault is announced.
            Ok(_) | Err(HardwareError::Aborted | HardwareError::EStop) if latched => {
                Err(HardwareError::Stopped(
                    latched_by.unwrap_or_else(|| "the e-stop latched".to_owned()),
                ))
            }
            Ok(report) => {
                // A program that leaves the torch on is finished here.
                match self.inner.end_of_program().await {
                    Ok(()) => Ok(report),
                    Err(e) => {
                        self.inner.fault(device_of(&e), &e.to_string()).await;
                        Err(e)
                    }
                }
            }
            Err(e) => {
                // An action failure already turned the arc off and latched;
                // either way the sequence is safe to run again.
                self.inner
                    .fault(device_of(&e), &format!("program {name} failed: {e}"))
                    .await;
                Err(e)
            }
        };
        {
            let mut s = self.inner.lock();
            s.running = None;
            s.deposition_armed = false;
            s.arc_held = false;
        }
        self.inner.publish();
        result.map_err(CellError::from)
    }
}

impl Inner {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Looks at the device links again (after a link came up).
    fn refresh_devices(&self) {
        let devices = self.config.addresses.describe();
        *self.devices.lock().unwrap_or_else(|e| e.into_inner()) = devices;
    }

    fn publish(&self) {
        let devices = self
            .devices
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        let s = self.lock();
        let snapshot = CellSnapshot {
            kind: devices.kind().to_owned(),
            devices: Box::new(devices),
            motion: self.motion.status().borrow().clone(),
            torch: self.torch.status().borrow().clone(),
            scanner: self.scanner.status().borrow().clone(),
            clearance_unit: s.clearance,
            estop: s.estop,
            deposition_armed: s.deposition_armed,
            program: s.running.as_ref().map(|r| r.name.clone()),
            job_id: s.running.as_ref().and_then(|r| r.job_id),
            time_ms: now_ms(),
        };
        drop(s);
        self.snapshot.send_replace(snapshot);
    }

    /// Latches the e-stop, then: arc off, motion abort, the rest of the
    /// torch off. Every step is tried whatever the others did. Returns what
    /// could not be confirmed.
    async fn safe_state(&self, why: &str) -> Vec<String> {
        let _guard = self.safety.lock().await;
        {
            let mut s = self.lock();
            s.estop = true;
            s.deposition_armed = false;
            s.arc_held = false;
            s.latched_by = Some(why.to_owned());
        }
        let mut steps: Vec<SafetyStep> = Vec::with_capacity(3);
        let mut record = |what: &'static str, started, result: Result<(), HardwareError>| {
            steps.push(SafetyStep {
                what,
                started,
                finished: std::time::Instant::now(),
                unconfirmed: result.err().map(|e| e.to_string()),
            });
        };
        // 1. The arc: it is what burns (DESIGN.md: arc off before motion stop).
        let started = std::time::Instant::now();
        let arc = self.torch.arc(false).await;
        record("arc off", started, arc);
        {
            let mut s = self.lock();
            s.arc_off_at = Some(Instant::now());
        }
        // 2. Motion.
        let started = std::time::Instant::now();
        let motion = self.motion.abort().await;
        record("motion stop", started, motion);
        // 3. Pilot, gas, set-points.
        let started = std::time::Instant::now();
        let rest = self.torch.all_off().await;
        record("torch off", started, rest);
        let unconfirmed = steps
            .iter()
            .filter_map(|step| {
                step.unconfirmed.as_ref().map(|e| match step.what {
                    "arc off" => format!(
                        "arc off not confirmed ({e}); the bridge watchdog drops it within 300 ms"
                    ),
                    "motion stop" => format!("motion abort not confirmed ({e})"),
                    _ => format!("torch off not confirmed ({e})"),
                })
            })
            .collect();
        {
            let mut s = self.lock();
            s.gas_on_since = None;
            if s.safe_state_log.len() == SAFE_STATE_LOG {
                s.safe_state_log.pop_front();
            }
            s.safe_state_log.push_back(SafeStateRecord {
                why: why.to_owned(),
                steps,
            });
        }
        tracing::warn!("cell safe state: {why}");
        self.publish();
        unconfirmed
    }

    /// A fault: safe state, then one [`DeviceEvent::Fault`] saying what
    /// happened and what the cell did.
    async fn fault(&self, device: &str, message: &str) {
        let unconfirmed = self.safe_state(message).await;
        let mut text = format!(
            "{message}; the cell switched the arc off, stopped motion and latched the e-stop: reset to re-arm"
        );
        for u in unconfirmed {
            text.push_str("; ");
            text.push_str(&u);
        }
        self.events.send(DeviceEvent::Fault {
            device: device.to_owned(),
            message: text,
        });
    }

    /// Torch off after a normal end: arc, then pilot, then the gas once
    /// its post-flow has passed.
    async fn end_of_program(&self) -> Result<(), HardwareError> {
        let torch = self.torch.status().borrow().clone();
        if torch.arc {
            self.torch.arc(false).await?;
            self.lock().arc_off_at = Some(Instant::now());
        }
        if torch.pilot {
            self.torch.pilot(false).await?;
        }
        if torch.powder {
            self.wait_post_flow().await;
            self.torch.powder(false).await?;
            self.lock().gas_on_since = None;
        }
        Ok(())
    }

    async fn wait_post_flow(&self) {
        let off_at = self.lock().arc_off_at;
        if let Some(t) = off_at {
            tokio::time::sleep_until(t + self.config.post_flow).await;
        }
    }

    fn check_manual_motion(&self, what: &str) -> Result<(), HardwareError> {
        let s = self.lock();
        if s.estop {
            return Err(HardwareError::Interlock(format!(
                "{what} refused: the e-stop is latched; reset the cell first"
            )));
        }
        if let Some(r) = &s.running {
            return Err(HardwareError::Interlock(format!(
                "{what} refused: program {} is running",
                r.name
            )));
        }
        Ok(())
    }

    fn check_not_latched(&self) -> Result<(), HardwareError> {
        if self.lock().estop {
            Err(HardwareError::EStop)
        } else {
            Ok(())
        }
    }

    /// The arc interlock: a deposition program, motion armed and healthy.
    fn check_arc_allowed(
        &self,
        kind: ProgramKind,
        what: &str,
        line: usize,
    ) -> Result<(), HardwareError> {
        let armed = self.lock().deposition_armed;
        if kind != ProgramKind::Deposit || !armed {
            return Err(HardwareError::Interlock(format!(
                "{what} at line {line} outside a deposition program; the arc may burn only while a deposition program runs with motion armed"
            )));
        }
        let motion = self.motion.status().borrow().clone();
        if !motion.connected || motion.state == MotionState::Alarm {
            return Err(HardwareError::Interlock(format!(
                "{what} at line {line}: motion is not armed (controller {:?})",
                motion.state
            )));
        }
        Ok(())
    }

    async fn act(&self, kind: ProgramKind, action: DeviceAction) -> Result<(), HardwareError> {
        self.check_not_latched()?;
        let line = action.line;
        let code_p = |what: &str| -> Result<u8, HardwareError> {
            match action.p {
                Some(p) if p.fract() == 0.0 && (0.0..=f64::from(MAX_CODE)).contains(&p) => {
                    Ok(p as u8)
                }
                other => Err(HardwareError::Interlock(format!(
                    "M{} at line {line} needs a {what} code P0–P{MAX_CODE} (got {other:?})",
                    action.code
                ))),
            }
        };
        match action.code {
            M_ARC_ON => {
                self.check_arc_allowed(kind, "M100 (arc on)", line)?;
                let torch = self.torch.status().borrow().clone();
                if !torch.pilot {
                    return Err(HardwareError::Interlock(format!(
                        "M100 (arc on) at line {line} before M104 (pilot on): the pilot arc must burn first"
                    )));
                }
                let gas_since = self.lock().gas_on_since;
                let Some(since) = gas_since.filter(|_| torch.powder) else {
                    return Err(HardwareError::Interlock(format!(
                        "M100 (arc on) at line {line} with the gas off: M106 first (gas pre-flow {} s)",
                        self.config.pre_flow.as_secs_f64()
                    )));
                };
                // Gas pre-flow: the torch is purged before the arc strikes.
                tokio::time::sleep_until(since + self.config.pre_flow).await;
                self.check_not_latched()?;
                self.check_arc_allowed(kind, "M100 (arc on)", line)?;
                self.torch.arc(true).await
            }
            M_ARC_OFF => {
                self.torch.arc(false).await?;
                self.lock().arc_off_at = Some(Instant::now());
                Ok(())
            }
            M_CURRENT => self.torch.set_current(code_p("current")?).await,
            M_GAS_CODE => self.torch.set_gas(code_p("gas-flow")?).await,
            M_PILOT_ON => {
                self.check_arc_allowed(kind, "M104 (pilot on)", line)?;
                self.torch.pilot(true).await
            }
            M_PILOT_OFF => {
                // The transferred arc cannot outlive the pilot: arc first.
                if self.torch.status().borrow().arc {
                    self.torch.arc(false).await?;
                    self.lock().arc_off_at = Some(Instant::now());
                }
                self.torch.pilot(false).await
            }
            M_GAS_ON => {
                self.torch.powder(true).await?;
                let mut s = self.lock();
                if s.gas_on_since.is_none() {
                    s.gas_on_since = Some(Instant::now());
                }
                Ok(())
            }
            M_GAS_OFF => {
                if self.torch.status().borrow().arc {
                    return Err(HardwareError::Interlock(format!(
                        "M107 (gas off) at line {line} while the arc burns: M101 first"
                    )));
                }
                // Gas post-flow: the hot torch and the weld pool stay shielded.
                self.wait_post_flow().await;
                self.torch.powder(false).await?;
                self.lock().gas_on_since = None;
                Ok(())
            }
            M_SCAN => self.scan(line).await,
            M_TOOL_CHANGE => {
                let mounted = self.config.spindle_tool;
                match action.p {
                    Some(t) if t == f64::from(mounted) => Ok(()),
                    Some(t) => Err(HardwareError::Interlock(format!(
                        "T{t} M6 at line {line}: this cell has no tool changer and its spindle holds \
                         T{mounted} ([toolpath.mill] tool); mount the tool and set it there, or post \
                         the program for T{mounted}"
                    ))),
                    None => Err(HardwareError::Interlock(format!(
                        "M6 at line {line} without a T word: which tool is unknown"
                    ))),
                }
            }
            M_PROGRAM_STOP | M_OPTIONAL_STOP => Err(HardwareError::Interlock(format!(
                "M{} at line {line}: the cell does not stop a program to wait for an operator; \
                 remove it and use the job's pause and the approval gates",
                action.code
            ))),
            code if code == self.config.cell.clearance_up_code => {
                if self.torch.status().borrow().arc {
                    return Err(HardwareError::Interlock(format!(
                        "M{code} (clearance unit up) at line {line} while the arc burns"
                    )));
                }
                self.lock().clearance = ClearanceUnit::Up;
                Ok(())
            }
            code if code == self.config.cell.clearance_down_code => {
                self.lock().clearance = ClearanceUnit::Down;
                Ok(())
            }
            code => Err(HardwareError::Interlock(format!(
                "M{code} at line {line} is not a device action of this cell (PROTOCOLS.md, cell.clearance_*_code)"
            ))),
        }
    }

    async fn scan(&self, line: usize) -> Result<(), HardwareError> {
        // The frame is filed under the angles the table stands at now, read
        // fresh: the last polled status can still hold the previous view's
        // angles right after the move (a whole view merged 60° off).
        let position = self.motion.position().await?;
        let view = self.scanner.scan(self.config.scan).await?;
        let (program, job_id) = {
            let s = self.lock();
            let r = s.running.as_ref();
            (
                r.map(|r| r.name.clone()).unwrap_or_default(),
                r.and_then(|r| r.job_id),
            )
        };
        let captured = CapturedView {
            job_id,
            program,
            line,
            alpha_deg: position.a,
            beta_deg: position.b,
            view,
        };
        if self.views.send(captured).is_err() {
            tracing::warn!("M119 at line {line}: nobody stores scanner views; frame dropped");
        }
        Ok(())
    }
}

/// The ActionHandler of one program run.
struct Actions<'a> {
    inner: &'a Inner,
    kind: ProgramKind,
}

impl ActionHandler for Actions<'_> {
    fn act(&self, action: DeviceAction) -> BoxFuture<'_, Result<(), HardwareError>> {
        async move {
            let code = action.code;
            let line = action.line;
            match self.inner.act(self.kind, action).await {
                Ok(()) => Ok(()),
                Err(e) => {
                    // Arc off before anything else; the program's end then
                    // stops motion and latches (`run_program`).
                    if let Err(off) = self.inner.torch.arc(false).await {
                        tracing::error!("arc off after M{code} at line {line} failed: {off}");
                    }
                    Err(e)
                }
            }
        }
        .boxed()
    }
}

/// Watches the device statuses and turns every fault into the safe state.
async fn supervise(inner: Arc<Inner>) {
    let mut motion = inner.motion.status();
    let mut torch = inner.torch.status();
    let mut last_motion = motion.borrow_and_update().clone();
    let mut last_torch = torch.borrow_and_update().clone();
    loop {
        tokio::select! {
            changed = motion.changed() => {
                if changed.is_err() {
                    inner.fault("motion", "the motion driver stopped").await;
                    return;
                }
                let now = motion.borrow_and_update().clone();
                if !last_motion.connected && now.connected {
                    inner.refresh_devices();
                }
                if last_motion.connected && !now.connected {
                    inner.fault("motion", "lost the link to the motion controller").await;
                } else if last_motion.state != MotionState::Alarm && now.state == MotionState::Alarm {
                    let alarm = now.alarm.clone().unwrap_or_else(|| "no text".into());
                    inner.fault("motion", &format!("controller alarm: {alarm}")).await;
                }
                last_motion = now;
            }
            changed = torch.changed() => {
                if changed.is_err() {
                    inner.fault("torch", "the torch driver stopped").await;
                    return;
                }
                let now = torch.borrow_and_update().clone();
                if !last_torch.connected && now.connected {
                    inner.refresh_devices();
                }
                if last_torch.connected && !now.connected {
                    let why = now.fault.clone().unwrap_or_else(|| "lost the link to the bridge".into());
                    inner.fault("torch", &why).await;
                } else if !last_torch.watchdog_tripped && now.watchdog_tripped {
                    inner
                        .fault(
                            "torch",
                            "the bridge dropped every relay (its heartbeat watchdog fired, or it rebooted)",
                        )
                        .await;
                }
                last_torch = now;
            }
        }
        inner.publish();
    }
}
