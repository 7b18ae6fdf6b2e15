//! A simulated KFLOP: the console protocol of `kflop.rs` over a pty, a
//! coordinated-motion buffer of `kflop_buffer_segments` segments executed
//! in (time-scaled) real time by evaluating each segment's p(t), feed hold
//! as KFLOP does it (time slowed to a stop, StopImmediate0/1/2), independent
//! `Move<N>` moves, a homing user thread, and injected faults.
//!
//! It checks the host as it goes: a `Linear` into a full buffer is refused
//! and marks an overrun, and a segment that does not start where the one
//! before it ended is recorded as a bad command.

use std::collections::VecDeque;
use std::path::Path;
use std::time::Instant;

use super::plan::Profile;
use super::settings::MotionSettings;
use super::sim::{Fault, SimDevice, SimHandle, SimStats};
use crate::AxesPosition;

/// A running simulated KFLOP.
pub type KflopSim = SimHandle<KflopModel>;

/// Starts a simulated KFLOP behind `link` (a pty; open it like `/dev/kflop`).
pub fn start(settings: &MotionSettings, link: &Path) -> std::io::Result<KflopSim> {
    SimHandle::start(KflopModel::new(settings), link, settings.time_scale)
}

#[derive(Debug, Clone)]
enum SegKind {
    Linear {
        p0: [f64; 6],
        p1: [f64; 6],
        poly: [f64; 4],
    },
    Bit(u32, bool),
}

#[derive(Debug, Clone)]
struct Seg {
    kind: SegKind,
    t: f64,
}

#[derive(Debug, Clone, Copy)]
struct Indep {
    start: f64,
    dir: f64,
    profile: Profile,
    t: f64,
}

/// The board model.
pub struct KflopModel {
    capacity: usize,
    /// Counts.
    pos: [f64; 6],
    buf: VecDeque<Seg>,
    /// Where the last queued segment ends (continuity check).
    queued_end: Option<[f64; 6]>,
    executing: bool,
    seg_t: f64,
    exec_time: f64,
    starved: bool,
    /// Time warp 0..1 (feed hold slows time to a stop).
    rate: f64,
    stop: u8,
    disabled: bool,
    indep: [Option<Indep>; 6],
    vel: [f64; 6],
    accel: [f64; 6],
    homing: bool,
    home_thread: u32,
    counts_per_mm: f64,
    counts_per_deg: f64,
    rapid_counts: [f64; 6],
    accel_counts: [f64; 6],
    bits: u64,
    garbage: bool,
    pushes: Vec<u8>,
    input: Vec<u8>,
    stats: SimStats,
    /// Commands received (all kinds).
    pub commands: u64,
}

impl KflopModel {
    pub fn new(s: &MotionSettings) -> KflopModel {
        let lin_v = s.rapid_mm_per_min / 60.0 * s.counts_per_mm;
        let rot_v = s.rapid_deg_per_min / 60.0 * s.counts_per_deg;
        let lin_a = s.accel_mm_per_s2 * s.counts_per_mm;
        let rot_a = s.accel_deg_per_s2 * s.counts_per_deg;
        KflopModel {
            capacity: s.kflop_buffer_segments,
            pos: [0.0; 6],
            buf: VecDeque::new(),
            queued_end: None,
            executing: false,
            seg_t: 0.0,
            exec_time: 0.0,
            starved: false,
            rate: 1.0,
            stop: 0,
            disabled: false,
            indep: [None; 6],
            vel: [lin_v, lin_v, lin_v, rot_v, rot_v, rot_v],
            accel: [lin_a, lin_a, lin_a, rot_a, rot_a, rot_a],
            homing: false,
            home_thread: s.kflop_home_thread,
            counts_per_mm: s.counts_per_mm,
            counts_per_deg: s.counts_per_deg,
            rapid_counts: [lin_v, lin_v, lin_v, rot_v, rot_v, rot_v],
            accel_counts: [lin_a, lin_a, lin_a, rot_a, rot_a, rot_a],
            bits: 0,
            garbage: false,
            pushes: Vec::new(),
            input: Vec::new(),
            stats: SimStats {
                capacity: s.kflop_buffer_segments,
                ..SimStats::default()
            },
            commands: 0,
        }
    }

    /// Output bit `n` (e.g. the spindle).
    pub fn bit(&self, n: u32) -> bool {
        n < 64 && self.bits & (1 << n) != 0
    }

    /// Sets the machine position (mm, degrees), e.g. to start a test away
    /// from home.
    pub fn set_position(&mut self, p: AxesPosition) {
        self.pos = [
            p.x * self.counts_per_mm,
            p.y * self.counts_per_mm,
            p.z * self.counts_per_mm,
            p.a * self.counts_per_deg,
            p.b * self.counts_per_deg,
            0.0,
        ];
    }

    fn bad(&mut self, what: String) -> String {
        self.stats.bad_commands.push(what.clone());
        format!("Error: {what}")
    }

    /// Runs one console command; returns its reply lines.
    fn command(&mut self, cmd: &str) -> Vec<String> {
        self.commands += 1;
        let cmd = cmd.trim();
        let lower = cmd.to_ascii_lowercase();
        let value = |v: String, garbage: &mut bool| -> Vec<String> {
            if std::mem::take(garbage) {
                vec!["\u{7}#?%~".to_owned()]
            } else {
                vec![v]
            }
        };
        let axis_arg = |prefix: &str| -> Option<(usize, Option<f64>)> {
            let rest = lower.strip_prefix(prefix)?;
            let (n, v) = match rest.split_once('=') {
                Some((n, v)) => (n, Some(v.trim().parse::<f64>().ok()?)),
                None => (rest, None),
            };
            let n: usize = n.trim().parse().ok()?;
            (n < 8).then_some((n, v))
        };
        if lower == "version" {
            return vec!["KFLOP 5.3.6 (mendcell simulator)".to_owned()];
        }
        if lower.starts_with("definecs") {
            return vec![];
        }
        if lower == "openbuf" {
            self.buf.clear();
            self.queued_end = None;
            self.executing = false;
            self.seg_t = 0.0;
            self.exec_time = 0.0;
            self.starved = false;
            return vec![];
        }
        if lower == "execbuf" {
            if !self.buf.is_empty() && !self.disabled {
                self.executing = true;
                self.starved = false;
            }
            return vec![];
        }
        if lower == "exectime" {
            let t = if self.starved {
                -self.exec_time
            } else {
                self.exec_time
            };
            return value(format!("{t:.9}"), &mut self.garbage);
        }
        if lower == "checkdonebuf" {
            let v = if self.disabled {
                -1
            } else if self.buf.is_empty() {
                1
            } else {
                0
            };
            return value(v.to_string(), &mut self.garbage);
        }
        if let Some(rest) = lower.strip_prefix("linear ") {
            let v: Vec<f64> = rest
                .split_whitespace()
                .filter_map(|w| w.parse::<f64>().ok())
                .collect();
            if v.len() != 17 || rest.split_whitespace().count() != 17 {
                return vec![self.bad(format!("Linear needs 17 numbers: {cmd}"))];
            }
            if self.buf.len() >= self.capacity {
                self.stats.overrun = true;
                return vec![self.bad("coordinated motion buffer full".to_owned())];
            }
            let mut p0 = [0.0; 6];
            let mut p1 = [0.0; 6];
            p0.copy_from_slice(&v[0..6]);
            p1.copy_from_slice(&v[6..12]);
            let from = self.queued_end.unwrap_or(self.pos);
            if (0..6).any(|i| (from[i] - p0[i]).abs() > 1.0) {
                return vec![self.bad(format!(
                    "segment starts at {p0:?}, the last one ended at {from:?}"
                ))];
            }
            let t = v[16];
            if !(t.is_finite() && t >= 0.0) {
                return vec![self.bad(format!("segment time {t}"))];
            }
            self.queued_end = Some(p1);
            self.buf.push_back(Seg {
                kind: SegKind::Linear {
                    p0,
                    p1,
                    poly: [v[12], v[13], v[14], v[15]],
                },
                t,
            });
            self.stats.max_fill = self.stats.max_fill.max(self.buf.len());
            return vec![];
        }
        for (prefix, on) in [("setbitbuf", true), ("clearbitbuf", false)] {
            if let Some(rest) = lower.strip_prefix(prefix) {
                if let Ok(n) = rest.trim().parse::<u32>() {
                    if self.buf.len() >= self.capacity {
                        self.stats.overrun = true;
                        return vec![self.bad("coordinated motion buffer full".to_owned())];
                    }
                    self.buf.push_back(Seg {
                        kind: SegKind::Bit(n, on),
                        t: 0.0,
                    });
                    return vec![];
                }
            }
        }
        for (prefix, on) in [("setbit", true), ("clearbit", false)] {
            if let Some(rest) = lower.strip_prefix(prefix) {
                if let Ok(n) = rest.trim().parse::<u32>() {
                    self.set_bit(n, on);
                    return vec![];
                }
            }
        }
        if let Some(rest) = lower.strip_prefix("readbit") {
            if let Ok(n) = rest.trim().parse::<u32>() {
                return value((self.bit(n) as u8).to_string(), &mut self.garbage);
            }
        }
        if let Some(rest) = lower.strip_prefix("stopimmediate") {
            match rest.trim() {
                "0" => {
                    if self.stop == 0 {
                        self.stop = 2;
                    }
                }
                "1" => self.stop = 0,
                "2" => {
                    self.buf.clear();
                    self.queued_end = None;
                    self.executing = false;
                    self.seg_t = 0.0;
                    self.stop = 0;
                    self.rate = 1.0;
                }
                _ => return vec![self.bad(format!("{cmd}: StopImmediate takes 0, 1 or 2"))],
            }
            return vec![];
        }
        if lower == "getstopstate" {
            return value(self.stop.to_string(), &mut self.garbage);
        }
        if let Some(rest) = lower.strip_prefix("execute") {
            if let Ok(n) = rest.trim().parse::<u32>() {
                if n == self.home_thread {
                    self.start_homing();
                }
                return vec![];
            }
        }
        if let Some(rest) = lower.strip_prefix("checkthread") {
            if let Ok(n) = rest.trim().parse::<u32>() {
                let running = n == self.home_thread && self.homing;
                return value((running as u8).to_string(), &mut self.garbage);
            }
        }
        if let Some(rest) = lower.strip_prefix("kill") {
            if let Ok(n) = rest.trim().parse::<u32>() {
                if n == self.home_thread && self.homing {
                    self.homing = false;
                    self.indep = [None; 6];
                }
                return vec![];
            }
        }
        if let Some((n, v)) = axis_arg("checkdone") {
            let _ = v;
            let d = if self.disabled {
                -1
            } else if self.indep[n].is_some() {
                0
            } else {
                1
            };
            return value(d.to_string(), &mut self.garbage);
        }
        for prefix in ["pos", "dest"] {
            if let Some((n, v)) = axis_arg(prefix) {
                return match v {
                    Some(v) => {
                        self.pos[n] = v;
                        vec![]
                    }
                    None => value(format!("{:.3}", self.pos[n.min(5)]), &mut self.garbage),
                };
            }
        }
        if let Some((n, Some(v))) = axis_arg("vel") {
            self.vel[n.min(5)] = v.abs();
            return vec![];
        }
        if let Some((n, Some(v))) = axis_arg("accel") {
            self.accel[n.min(5)] = v.abs();
            return vec![];
        }
        if let Some((n, Some(target))) = axis_arg("move") {
            let n = n.min(5);
            self.start_indep(n, target, self.vel[n], self.accel[n]);
            return vec![];
        }
        if let Some((n, Some(v))) = axis_arg("jog") {
            if v == 0.0 {
                // Stop the axis: what is left of its move is dropped.
                self.indep[n.min(5)] = None;
                return vec![];
            }
            return vec![self.bad("the simulator jogs only with Move<N>".to_owned())];
        }
        if axis_arg("enableaxis").is_some() {
            self.disabled = false;
            return vec![];
        }
        if axis_arg("disableaxis").is_some() {
            self.disable("DisableAxis");
            return vec![];
        }
        vec![self.bad(format!("Invalid command: {cmd}"))]
    }

    fn set_bit(&mut self, n: u32, on: bool) {
        if n < 64 {
            if on {
                self.bits |= 1 << n;
            } else {
                self.bits &= !(1 << n);
            }
        }
    }

    fn disable(&mut self, why: &str) {
        self.disabled = true;
        self.executing = false;
        self.buf.clear();
        self.queued_end = None;
        self.indep = [None; 6];
        self.homing = false;
        self.pushes
            .extend_from_slice(format!("\x1b{why}: axis 0 disabled\r\n").as_bytes());
    }

    fn start_indep(&mut self, n: usize, target: f64, v: f64, a: f64) {
        let d = target - self.pos[n];
        if d.abs() < 1e-6 || v <= 0.0 || a <= 0.0 {
            self.indep[n] = None;
            return;
        }
        self.indep[n] = Some(Indep {
            start: self.pos[n],
            dir: d.signum(),
            profile: Profile::new(d.abs(), 0.0, 0.0, v, a),
            t: 0.0,
        });
    }

    fn start_homing(&mut self) {
        // The homing program: every axis to 0 at rapid (a real one seeks
        // switches; the simulated table is calibrated at 0).
        self.homing = true;
        for n in 0..5 {
            let (v, a) = (self.rapid_counts[n] / 4.0, self.accel_counts[n]);
            self.start_indep(n, 0.0, v, a);
        }
    }

    fn advance_buffer(&mut self, mut dt: f64) {
        while self.executing && dt > 0.0 {
            let Some(seg) = self.buf.front().cloned() else {
                // Ran dry while executing: starved (ExecTime goes negative).
                self.executing = false;
                self.starved = true;
                break;
            };
            let left = seg.t - self.seg_t;
            if dt >= left {
                dt -= left;
                match seg.kind {
                    SegKind::Linear { p1, .. } => self.pos = p1,
                    SegKind::Bit(n, on) => self.set_bit(n, on),
                }
                self.exec_time += seg.t;
                self.seg_t = 0.0;
                self.buf.pop_front();
                self.stats.executed += 1;
                if self.buf.is_empty() {
                    self.executing = false;
                    self.starved = true;
                }
            } else {
                self.seg_t += dt;
                if let SegKind::Linear { p0, p1, poly } = seg.kind {
                    let t = self.seg_t;
                    let f = (((poly[0] * t + poly[1]) * t + poly[2]) * t + poly[3]).clamp(0.0, 1.0);
                    for i in 0..6 {
                        self.pos[i] = p0[i] + (p1[i] - p0[i]) * f;
                    }
                }
                dt = 0.0;
            }
        }
    }
}

impl SimDevice for KflopModel {
    fn on_input(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        // Commands end with CR (LF accepted) and may be split across reads;
        // a leading ESC 0x01 means "do not echo".
        for &byte in bytes {
            if byte != b'\r' && byte != b'\n' {
                self.input.push(byte);
                if self.input.len() > 4096 {
                    self.input.clear();
                    let e = self.bad("a command longer than 4 KiB".to_owned());
                    out.extend_from_slice(format!("{e}\r\nReady\r\n").as_bytes());
                }
                continue;
            }
            if self.input.is_empty() {
                continue;
            }
            let line = std::mem::take(&mut self.input);
            let (echo, body) = match line.strip_prefix(&[0x1b, 0x01]) {
                Some(body) => (false, body),
                None => (true, &line[..]),
            };
            let cmd = String::from_utf8_lossy(body).into_owned();
            if echo {
                out.extend_from_slice(cmd.as_bytes());
                out.extend_from_slice(b"\r\n");
            }
            for reply in self.command(&cmd) {
                out.extend_from_slice(reply.as_bytes());
                out.extend_from_slice(b"\r\n");
            }
            out.extend_from_slice(b"Ready\r\n");
        }
    }

    fn tick(&mut self, machine_dt: f64, now: Instant, out: &mut Vec<u8>) {
        out.append(&mut self.pushes);
        // Feed hold slows time to a stop in 0.1 s (machine time), as
        // KFLOP's StopImmediate does; resume speeds it up again.
        let ramp = machine_dt / 0.1;
        if self.stop == 2 || self.stop == 4 {
            self.rate = (self.rate - ramp).max(0.0);
            if self.rate == 0.0 {
                self.stop = 4;
            }
        } else {
            self.rate = (self.rate + ramp).min(1.0);
        }
        let dt = machine_dt * self.rate;
        if self.executing {
            self.advance_buffer(dt);
            let executed = self.stats.executed;
            self.stats.fill_trace.push((now, self.buf.len(), executed));
        }
        for n in 0..6 {
            if let Some(mut m) = self.indep[n] {
                m.t += machine_dt;
                let (d, _) = m.profile.at(m.t);
                self.pos[n] = m.start + m.dir * d;
                self.indep[n] = if m.t >= m.profile.duration() {
                    None
                } else {
                    Some(m)
                };
            }
        }
        if self.homing && self.indep.iter().all(|m| m.is_none()) {
            self.homing = false;
            out.extend_from_slice(b"\x1bHoming complete\r\n");
        }
    }

    fn on_unplug(&mut self) {
        self.buf.clear();
        self.queued_end = None;
        self.executing = false;
        self.indep = [None; 6];
        self.homing = false;
    }

    fn on_plug(&mut self, _out: &mut Vec<u8>) {
        self.input.clear();
    }

    fn inject(&mut self, fault: Fault, _out: &mut Vec<u8>) {
        match fault {
            Fault::Alarm => self.disable("following error"),
            Fault::Garbage => self.garbage = true,
            Fault::Silent(_) => {}
        }
    }

    fn position(&self) -> AxesPosition {
        AxesPosition {
            x: self.pos[0] / self.counts_per_mm,
            y: self.pos[1] / self.counts_per_mm,
            z: self.pos[2] / self.counts_per_mm,
            a: self.pos[3] / self.counts_per_deg,
            b: self.pos[4] / self.counts_per_deg,
        }
    }

    fn stats(&mut self) -> &mut SimStats {
        &mut self.stats
    }
}

impl KflopModel {
    /// Segments queued or executing.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }
}
