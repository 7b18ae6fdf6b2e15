//! `[motion]`: which motion controller the cell has and how to reach it,
//! and the machine's feed and acceleration limits (the host-side planner for
//! KFLOP and the simulators use them).

use serde::{Deserialize, Serialize};

/// Which motion controller drives the cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MotionKind {
    /// The built-in simulator, speaking `sim_protocol` over a pty.
    #[default]
    Sim,
    /// A Dynomotion KFLOP (USB serial or KMotionServer socket).
    Kflop,
    /// A grbl-class controller (USB serial).
    Grbl,
}

/// Which wire protocol a driver or simulator speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    #[default]
    Kflop,
    Grbl,
}

impl std::str::FromStr for Controller {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "kflop" => Ok(Controller::Kflop),
            "grbl" => Ok(Controller::Grbl),
            other => Err(format!(
                "unknown controller {other:?}: expected kflop or grbl"
            )),
        }
    }
}

/// `[motion]` in config.toml; every key is documented there.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionSettings {
    pub kind: MotionKind,
    /// Protocol the simulator speaks when `kind = "sim"`.
    pub sim_protocol: Controller,
    /// Serial device path (`/dev/kflop`, `/dev/ttyACM0`), `tcp:HOST:PORT` or
    /// `unix:/tmp/kmotionsocket` (KMotionServer).
    pub device: String,
    pub baud: u32,
    /// Simulator speed: machine seconds per wall second (1 = real time).
    pub time_scale: f64,
    pub accel_mm_per_s2: f64,
    pub accel_deg_per_s2: f64,
    pub rapid_mm_per_min: f64,
    pub rapid_deg_per_min: f64,
    /// Corner speed limit as grbl's junction deviation, mm.
    pub junction_deviation_mm: f64,
    /// Chord tolerance when arcs are sent as line segments, mm.
    pub arc_tolerance_mm: f64,
    pub status_hz: f64,
    /// No reply to a status request within this time: the link is lost.
    pub link_timeout_ms: u64,
    /// Wait between reconnection attempts.
    pub reconnect_ms: u64,
    /// KFLOP axis scale: counts per mm (X Y Z) and per degree (A B).
    pub counts_per_mm: f64,
    pub counts_per_deg: f64,
    /// KFLOP coordinated-motion buffer size, segments.
    pub kflop_buffer_segments: usize,
    /// Most machine time the KFLOP driver keeps queued ahead, s.
    pub kflop_lookahead_s: f64,
    /// KFLOP output bit that switches the spindle on.
    pub kflop_spindle_bit: u32,
    /// KFLOP user thread that runs the homing program.
    pub kflop_home_thread: u32,
    /// grbl serial receive buffer, bytes.
    pub grbl_rx_buffer: usize,
    /// grbl planner blocks (simulator).
    pub grbl_planner_blocks: usize,
}

impl Default for MotionSettings {
    fn default() -> Self {
        MotionSettings {
            kind: MotionKind::Sim,
            sim_protocol: Controller::Kflop,
            device: "/dev/kflop".to_owned(),
            baud: 115_200,
            time_scale: 1.0,
            accel_mm_per_s2: 500.0,
            accel_deg_per_s2: 720.0,
            rapid_mm_per_min: 5000.0,
            rapid_deg_per_min: 3600.0,
            junction_deviation_mm: 0.01,
            arc_tolerance_mm: 0.002,
            status_hz: 10.0,
            link_timeout_ms: 250,
            reconnect_ms: 500,
            counts_per_mm: 1000.0,
            counts_per_deg: 100.0,
            kflop_buffer_segments: 1000,
            kflop_lookahead_s: 2.0,
            kflop_spindle_bit: 44,
            kflop_home_thread: 2,
            grbl_rx_buffer: 128,
            grbl_planner_blocks: 15,
        }
    }
}

impl MotionSettings {
    /// The wire protocol the cell's motion link speaks: the controller
    /// `kind` names, or the simulator's `sim_protocol`.
    pub fn protocol(&self) -> Controller {
        match self.kind {
            MotionKind::Kflop => Controller::Kflop,
            MotionKind::Grbl => Controller::Grbl,
            MotionKind::Sim => self.sim_protocol,
        }
    }

    /// Refuses values no machine can run with; the message names the key.
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("motion.time_scale", self.time_scale),
            ("motion.accel_mm_per_s2", self.accel_mm_per_s2),
            ("motion.accel_deg_per_s2", self.accel_deg_per_s2),
            ("motion.rapid_mm_per_min", self.rapid_mm_per_min),
            ("motion.rapid_deg_per_min", self.rapid_deg_per_min),
            ("motion.junction_deviation_mm", self.junction_deviation_mm),
            ("motion.arc_tolerance_mm", self.arc_tolerance_mm),
            ("motion.counts_per_mm", self.counts_per_mm),
            ("motion.counts_per_deg", self.counts_per_deg),
            ("motion.kflop_lookahead_s", self.kflop_lookahead_s),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!("{key} = {value}: must be a positive number"));
            }
        }
        if !(self.status_hz >= 10.0 && self.status_hz <= 1000.0) {
            return Err(format!(
                "motion.status_hz = {}: must be 10 to 1000 (the dashboard needs >= 10 Hz)",
                self.status_hz
            ));
        }
        if self.kflop_buffer_segments < 16 {
            return Err("motion.kflop_buffer_segments must be at least 16".to_owned());
        }
        if self.grbl_rx_buffer < 32 || self.grbl_planner_blocks < 2 {
            return Err(
                "motion.grbl_rx_buffer must be >= 32 bytes and grbl_planner_blocks >= 2".to_owned(),
            );
        }
        if self.link_timeout_ms < 20 {
            return Err("motion.link_timeout_ms must be at least 20 ms".to_owned());
        }
        Ok(())
    }

    /// Status poll period.
    pub fn status_period(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(1.0 / self.status_hz.max(1.0))
    }
}
