//! A simulated grbl 1.1 controller over a pty: a 128-byte serial RX buffer
//! (the host must count characters; more than that unprocessed is an
//! overrun, recorded), a planner of `grbl_planner_blocks` blocks executed
//! with trapezoidal profiles and junction-deviation corners (`plan.rs`),
//! `ok` / `error:N`, realtime `?` `!` `~` 0x18, status reports, `$H` homing,
//! `$J=` jogging, `$X` unlock, `G4` (answered after the planner drains),
//! `ALARM:N`, and injected faults.

use std::collections::VecDeque;
use std::path::Path;
use std::time::Instant;

use mend_geometry::gcode::Position;

use super::plan::{junction_speed, Block, Profile};
use super::settings::MotionSettings;
use super::sim::{Fault, SimDevice, SimHandle, SimStats};
use crate::AxesPosition;

pub type GrblSim = SimHandle<GrblModel>;

/// Starts a simulated grbl behind `link`.
pub fn start(settings: &MotionSettings, link: &Path) -> std::io::Result<GrblSim> {
    SimHandle::start(GrblModel::new(settings), link, settings.time_scale)
}

const BANNER: &[u8] = b"\r\nGrbl 1.1h ['$' for help]\r\n";

#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    Idle,
    Run,
    Jog,
    Home,
    Alarm(u32),
}

#[derive(Debug, Clone, Copy)]
struct Exec {
    block: Block,
    profile: Profile,
    t: f64,
    jog: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Wait {
    /// G4 / M3 / M5: wait for the planner to empty, then dwell.
    Sync { dwell: f64 },
    /// `$H`: answered when homing is done.
    Home,
}

pub struct GrblModel {
    settings: MotionSettings,
    rx: Vec<u8>,
    /// Scratch for the line being read (no allocation per line).
    scratch: String,
    planner: VecDeque<(Block, bool)>,
    cur: Option<Exec>,
    /// Speed the next block must start at.
    carry: f64,
    pos: Position,
    state: State,
    hold: bool,
    rate: f64,
    wait: Option<Wait>,
    feed: Option<f64>,
    rapid: bool,
    spindle_rpm: f64,
    garbage: bool,
    pushes: Vec<u8>,
    stats: SimStats,
}

impl GrblModel {
    pub fn new(settings: &MotionSettings) -> GrblModel {
        GrblModel {
            settings: settings.clone(),
            rx: Vec::new(),
            scratch: String::new(),
            planner: VecDeque::new(),
            cur: None,
            carry: 0.0,
            pos: Position::ZERO,
            state: State::Idle,
            hold: false,
            rate: 1.0,
            wait: None,
            feed: None,
            rapid: true,
            spindle_rpm: 0.0,
            garbage: false,
            pushes: Vec::new(),
            stats: SimStats {
                capacity: settings.grbl_planner_blocks,
                ..SimStats::default()
            },
        }
    }

    /// Blocks queued or executing.
    pub fn buffered(&self) -> usize {
        self.planner.len() + usize::from(self.cur.is_some())
    }

    pub fn spindle_rpm(&self) -> f64 {
        self.spindle_rpm
    }

    fn moving(&self) -> bool {
        self.cur.is_some() || !self.planner.is_empty()
    }

    fn status_report(&mut self) -> String {
        if std::mem::take(&mut self.garbage) {
            return "<Run|MPos:1.0,@@,#|FS:?>".to_owned();
        }
        let state = match self.state {
            State::Alarm(_) => "Alarm".to_owned(),
            _ if self.hold && self.moving() => {
                if self.rate == 0.0 {
                    "Hold:0".to_owned()
                } else {
                    "Hold:1".to_owned()
                }
            }
            // A block queued but not started yet already counts as motion.
            State::Idle | State::Run | State::Jog if self.moving() => {
                let jog = self
                    .cur
                    .map(|e| e.jog)
                    .or(self.planner.front().map(|(_, j)| *j));
                if jog == Some(true) { "Jog" } else { "Run" }.to_owned()
            }
            State::Idle => "Idle".to_owned(),
            State::Run => "Run".to_owned(),
            State::Jog => "Jog".to_owned(),
            State::Home => "Home".to_owned(),
        };
        let p = self.pos;
        let (line, speed) = match &self.cur {
            Some(e) => (e.block.line, e.profile.at(e.t).1 * 60.0 * self.rate),
            None => (0, 0.0),
        };
        let free_blocks = self
            .settings
            .grbl_planner_blocks
            .saturating_sub(self.buffered());
        let free_rx = self.settings.grbl_rx_buffer.saturating_sub(self.rx.len());
        format!(
            "<{state}|MPos:{:.3},{:.3},{:.3},{:.3},{:.3}|Bf:{free_blocks},{free_rx}|Ln:{line}|FS:{speed:.0},{:.0}>",
            p.x, p.y, p.z, p.a, p.b, self.spindle_rpm
        )
    }

    fn reset(&mut self, out: &mut Vec<u8>) {
        let in_motion = self.moving() && self.rate > 0.0 && !matches!(self.state, State::Alarm(_));
        self.rx.clear();
        self.planner.clear();
        self.cur = None;
        self.carry = 0.0;
        self.wait = None;
        self.hold = false;
        self.rate = 1.0;
        self.spindle_rpm = 0.0;
        if in_motion {
            self.state = State::Alarm(3);
            out.extend_from_slice(b"ALARM:3\r\n");
        } else if !matches!(self.state, State::Alarm(_)) {
            self.state = State::Idle;
        }
        out.extend_from_slice(BANNER);
        if matches!(self.state, State::Alarm(_)) {
            out.extend_from_slice(b"[MSG:'$H'|'$X' to unlock]\r\n");
        }
    }

    fn alarm(&mut self, code: u32, out: &mut Vec<u8>) {
        self.planner.clear();
        self.cur = None;
        self.carry = 0.0;
        self.rx.clear();
        self.wait = None;
        self.state = State::Alarm(code);
        out.extend_from_slice(format!("ALARM:{code}\r\n").as_bytes());
    }

    /// Takes the next RX line (upper case, blanks removed) into `scratch`;
    /// false when RX holds no complete line.
    fn read_line(&mut self) -> bool {
        loop {
            let Some(end) = self.rx.iter().position(|&b| b == b'\n' || b == b'\r') else {
                return false;
            };
            self.scratch.clear();
            for &b in &self.rx[..end] {
                if !b.is_ascii_whitespace() {
                    // Non-ASCII bytes stay visible and fail the parse (error:1).
                    self.scratch.push(char::from(b.to_ascii_uppercase()));
                }
            }
            self.rx.drain(..=end);
            if !self.scratch.is_empty() {
                return true;
            }
        }
    }

    /// Parses and runs RX lines while the planner has room.
    fn pump(&mut self, out: &mut Vec<u8>) {
        loop {
            if self.wait.is_some() || self.buffered() >= self.settings.grbl_planner_blocks {
                return;
            }
            if !self.read_line() {
                return;
            }
            let line = std::mem::take(&mut self.scratch);
            match self.execute(&line) {
                Ok(true) => out.extend_from_slice(b"ok\r\n"),
                Ok(false) => {} // answered later (G4, $H)
                Err(code) => out.extend_from_slice(format!("error:{code}\r\n").as_bytes()),
            }
            // The buffer (and its capacity) serves the next line.
            self.scratch = line;
        }
    }

    /// Ok(true): answer ok now; Ok(false): the answer comes later.
    fn execute(&mut self, line: &str) -> Result<bool, u32> {
        if let Some(sys) = line.strip_prefix('$') {
            return match sys {
                "X" => {
                    if matches!(self.state, State::Alarm(_)) {
                        self.state = State::Idle;
                        self.pushes
                            .extend_from_slice(b"[MSG:Caution: Unlocked]\r\n");
                    }
                    Ok(true)
                }
                "H" => {
                    if self.moving() {
                        return Err(8);
                    }
                    self.state = State::Home;
                    let v = self.settings.rapid_mm_per_min / 4.0;
                    let target = Position::ZERO;
                    if let Some(b) = Block::new(self.pos, target, Some(v), 0, &self.settings) {
                        self.planner.push_back((b, false));
                    }
                    self.wait = Some(Wait::Home);
                    Ok(false)
                }
                "$" | "I" | "G" | "#" => Ok(true),
                _ if sys.starts_with("J=") => {
                    if matches!(self.state, State::Alarm(_)) {
                        return Err(9);
                    }
                    self.gcode(&sys[2..], true).map(|_| true)
                }
                _ => Err(3),
            };
        }
        if matches!(self.state, State::Alarm(_)) {
            return Err(9);
        }
        self.gcode(line, false)
    }

    /// One G-code block in grbl's dialect (the subset the driver sends).
    fn gcode(&mut self, line: &str, jog: bool) -> Result<bool, u32> {
        let bytes = line.as_bytes();
        let mut i = 0;
        let mut words: Vec<(char, f64)> = Vec::new();
        while i < bytes.len() {
            let letter = bytes[i] as char;
            if !letter.is_ascii_alphabetic() {
                return Err(1);
            }
            i += 1;
            let start = i;
            while i < bytes.len()
                && (bytes[i].is_ascii_digit()
                    || bytes[i] == b'.'
                    || bytes[i] == b'-'
                    || bytes[i] == b'+')
            {
                i += 1;
            }
            let value: f64 = line[start..i].parse().map_err(|_| 2u32)?;
            words.push((letter, value));
        }
        let mut target = self.planned_end();
        let mut relative = false;
        let mut has_axis = false;
        let mut motion: Option<bool> = None; // Some(true) = rapid
        let mut dwell: Option<f64> = None;
        let mut spindle: Option<f64> = None;
        let mut s_word = None;
        let mut line_no = 0usize;
        let mut axes: Vec<(usize, f64)> = Vec::new();
        for (letter, v) in words {
            match letter {
                'N' => line_no = v as usize,
                'G' => match (v * 10.0).round() as i64 {
                    0 => motion = Some(true),
                    10 => motion = Some(false),
                    40 => dwell = Some(0.0),
                    530 | 170 | 210 | 900 | 940 | 540 => {}
                    910 => relative = true,
                    _ => return Err(20),
                },
                'M' => match v as i64 {
                    3 | 4 => spindle = Some(f64::NAN),
                    5 => spindle = Some(0.0),
                    2 | 30 | 8 | 9 => {}
                    _ => return Err(20),
                },
                'S' => s_word = Some(v),
                'F' => self.feed = Some(v),
                'P' => {
                    if dwell.is_some() {
                        dwell = Some(v);
                    }
                }
                'X' | 'Y' | 'Z' | 'A' | 'B' => {
                    let axis = "XYZAB".find(letter).unwrap_or(0);
                    axes.push((axis, v));
                    has_axis = true;
                }
                _ => return Err(20),
            }
        }
        if let Some(s) = spindle {
            self.wait = Some(Wait::Sync { dwell: 0.0 });
            self.spindle_rpm = if s == 0.0 { 0.0 } else { s_word.unwrap_or(0.0) };
            return Ok(false);
        }
        if let Some(d) = dwell {
            self.wait = Some(Wait::Sync { dwell: d.max(0.0) });
            return Ok(false);
        }
        if let Some(rapid) = motion {
            self.rapid = rapid;
        }
        if !has_axis {
            return Ok(true);
        }
        if jog && self.feed.is_none() {
            return Err(22);
        }
        for (axis, v) in axes {
            let base = if relative {
                target_get(&target, axis)
            } else {
                0.0
            };
            target_set(&mut target, axis, base + v);
        }
        let feed = if self.rapid && !jog {
            None
        } else {
            Some(self.feed.ok_or(22u32)?)
        };
        if let Some(b) = Block::new(self.planned_end(), target, feed, line_no, &self.settings) {
            self.planner.push_back((b, jog));
            self.stats.max_fill = self.stats.max_fill.max(self.buffered());
        }
        Ok(true)
    }

    fn planned_end(&self) -> Position {
        self.planner
            .back()
            .map(|(b, _)| b.end)
            .or(self.cur.map(|e| e.block.end))
            .unwrap_or(self.pos)
    }

    /// Starts the next planner block: its exit speed is the most the queue
    /// behind it allows (backward pass), its entry the previous exit.
    fn start_next(&mut self) -> bool {
        let Some((block, jog)) = self.planner.pop_front() else {
            return false;
        };
        let jd = self.settings.junction_deviation_mm;
        let mut next_entry = 0.0;
        for k in (0..self.planner.len()).rev() {
            let prev = if k == 0 {
                &block
            } else {
                &self.planner[k - 1].0
            };
            let b = &self.planner[k].0;
            let reach = (next_entry * next_entry + 2.0 * b.accel * b.length).sqrt();
            next_entry = junction_speed(prev, b, jd).min(b.v_max).min(reach);
        }
        let v0 = self.carry.min(block.v_max);
        let reach = (v0 * v0 + 2.0 * block.accel * block.length).sqrt();
        let v1 = next_entry.min(reach);
        self.carry = v1;
        self.cur = Some(Exec {
            block,
            profile: Profile::new(block.length, v0, v1, block.v_max, block.accel),
            t: 0.0,
            jog,
        });
        if !matches!(self.state, State::Home) {
            self.state = if jog { State::Jog } else { State::Run };
        }
        true
    }
}

/// Machine seconds the simulated grbl takes to run `lines` (G-code lines of
/// one run of moves, as the driver sends them) when the host keeps its RX
/// buffer as full as character counting allows: the fastest this program
/// runs on this machine, with the planner's depth and the accelerations
/// limiting it as they do live. `mendcell bench stream` sets the time scale
/// from it.
pub fn machine_time(settings: &MotionSettings, lines: impl IntoIterator<Item = String>) -> f64 {
    run_with_ideal_host(settings, lines, 1e-3)
}

/// [`machine_time`], the model advanced in ticks of `step_s` machine seconds.
fn run_with_ideal_host(
    settings: &MotionSettings,
    lines: impl IntoIterator<Item = String>,
    step_s: f64,
) -> f64 {
    let mut model = GrblModel::new(settings);
    let mut out = Vec::new();
    let mut bytes = Vec::new();
    let mut lines = lines.into_iter().peekable();
    let mut t = 0.0;
    loop {
        while let Some(line) = lines.peek() {
            // Unacknowledged bytes are the ones still in the model's RX.
            let fits = model.rx.len() + line.len() < settings.grbl_rx_buffer;
            if !fits && !model.rx.is_empty() {
                break;
            }
            bytes.clear();
            bytes.extend_from_slice(line.as_bytes());
            bytes.push(b'\n');
            lines.next();
            model.on_input(&bytes, &mut out);
        }
        if lines.peek().is_none() && !model.moving() && model.rx.is_empty() {
            return t;
        }
        model.tick(step_s, Instant::now(), &mut out);
        out.clear();
        model.stats.fill_trace.clear();
        t += step_s;
    }
}

fn target_get(p: &Position, axis: usize) -> f64 {
    [p.x, p.y, p.z, p.a, p.b][axis]
}

fn target_set(p: &mut Position, axis: usize, v: f64) {
    match axis {
        0 => p.x = v,
        1 => p.y = v,
        2 => p.z = v,
        3 => p.a = v,
        _ => p.b = v,
    }
}

impl SimDevice for GrblModel {
    fn on_input(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        for &b in bytes {
            match b {
                b'?' => {
                    let report = self.status_report();
                    out.extend_from_slice(report.as_bytes());
                    out.extend_from_slice(b"\r\n");
                }
                b'!' => {
                    if self.moving() {
                        self.hold = true;
                    }
                }
                b'~' => self.hold = false,
                0x18 => self.reset(out),
                0x85 => {
                    if self.cur.is_some_and(|e| e.jog) {
                        self.planner.clear();
                        self.cur = None;
                        self.carry = 0.0;
                    }
                }
                _ => {
                    self.rx.push(b);
                    if self.rx.len() > self.settings.grbl_rx_buffer {
                        // The real controller would drop these bytes.
                        self.stats.overrun = true;
                        self.stats
                            .bad_commands
                            .push(format!("RX overrun: {} bytes unprocessed", self.rx.len()));
                    }
                }
            }
        }
        self.pump(out);
    }

    fn tick(&mut self, machine_dt: f64, now: Instant, out: &mut Vec<u8>) {
        out.append(&mut self.pushes);
        let ramp = machine_dt / 0.1;
        self.rate = if self.hold {
            (self.rate - ramp).max(0.0)
        } else {
            (self.rate + ramp).min(1.0)
        };
        let mut dt = machine_dt * self.rate;
        let was_moving = self.moving();
        while dt > 0.0 {
            if self.cur.is_none() && !self.start_next() {
                break;
            }
            let Some(mut e) = self.cur else { break };
            let left = e.profile.duration() - e.t;
            if dt >= left {
                dt -= left;
                self.pos = e.block.end;
                self.cur = None;
                self.stats.executed += 1;
                // grbl's main loop moves the next RX line into the planner
                // while the steppers run; a tick covers several blocks, so
                // refill between them too, not only once per tick.
                self.pump(out);
            } else {
                e.t += dt;
                let (d, _) = e.profile.at(e.t);
                self.pos = e.block.at((d / e.block.length).min(1.0));
                self.cur = Some(e);
                dt = 0.0;
            }
        }
        if was_moving {
            let executed = self.stats.executed;
            self.stats.fill_trace.push((now, self.buffered(), executed));
        }
        if !self.moving() {
            self.carry = 0.0;
            if self.hold {
                self.hold = false;
                self.rate = 1.0;
            }
            match self.wait {
                Some(Wait::Sync { dwell }) => {
                    let left = dwell - machine_dt;
                    if left <= 0.0 {
                        self.wait = None;
                        out.extend_from_slice(b"ok\r\n");
                    } else {
                        self.wait = Some(Wait::Sync { dwell: left });
                    }
                }
                Some(Wait::Home) => {
                    self.wait = None;
                    self.state = State::Idle;
                    out.extend_from_slice(b"ok\r\n");
                }
                None => {}
            }
            if matches!(self.state, State::Run | State::Jog) {
                self.state = State::Idle;
            }
        }
        self.pump(out);
    }

    fn on_unplug(&mut self) {
        let mut out = Vec::new();
        self.reset(&mut out);
    }

    fn on_plug(&mut self, out: &mut Vec<u8>) {
        self.rx.clear();
        out.extend_from_slice(BANNER);
    }

    fn inject(&mut self, fault: Fault, _out: &mut Vec<u8>) {
        match fault {
            Fault::Alarm => {
                let mut out = Vec::new();
                self.alarm(1, &mut out);
                self.pushes.extend_from_slice(&out);
            }
            Fault::Garbage => self.garbage = true,
            Fault::Silent(_) => {}
        }
    }

    fn position(&self) -> AxesPosition {
        AxesPosition {
            x: self.pos.x,
            y: self.pos.y,
            z: self.pos.z,
            a: self.pos.a,
            b: self.pos.b,
        }
    }

    fn stats(&mut self) -> &mut SimStats {
        &mut self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::grbl::run_lines;

    fn straight(n: usize, segment_mm: f64, feed: f64, s: &MotionSettings) -> Vec<Block> {
        let at = |i: usize| Position::new(i as f64 * segment_mm, 0.0, 0.0, 0.0, 0.0);
        (0..n)
            .map(|i| Block::new(at(i), at(i + 1), Some(feed), i + 1, s).expect("moves"))
            .collect()
    }

    #[test]
    fn a_shallow_planner_caps_the_feed_on_short_segments() {
        // grbl must be able to stop within the blocks behind the running
        // one: on 0.1 mm segments at 500 mm/s² its 15 blocks allow
        // sqrt(2 a · 14 · 0.1 mm) = 37.4 mm/s, not the programmed 50.
        let s = MotionSettings::default();
        let blocks = straight(5000, 0.1, 3000.0, &s);
        let v = 500.0 / machine_time(&s, run_lines(&blocks));
        let cap = (2.0 * s.accel_mm_per_s2 * 0.1 * (s.grbl_planner_blocks - 1) as f64).sqrt();
        assert!((v - cap).abs() < 0.03 * cap, "{v} mm/s, planner cap {cap}");
        // With room to stop, it runs at the programmed feed.
        let deep = MotionSettings {
            grbl_planner_blocks: 100,
            ..s.clone()
        };
        // 500 mm at 50 mm/s, plus v/(2a) = 0.05 s for each of the two ramps.
        let t = machine_time(&deep, run_lines(&blocks));
        assert!((t - 10.1).abs() < 0.02, "{t} s with 100 blocks");
    }

    #[test]
    fn the_machine_runs_alike_whatever_the_tick() {
        // A time-scaled simulator ticks tens of milliseconds of machine time
        // at once; the planner must still be refilled between the blocks of
        // one tick, as grbl's main loop does while the steppers run.
        let s = MotionSettings::default();
        let blocks = straight(3000, 0.1, 3000.0, &s);
        let fine = run_with_ideal_host(&s, run_lines(&blocks), 1e-3);
        let coarse = run_with_ideal_host(&s, run_lines(&blocks), 1.5e-2);
        assert!(
            (coarse - fine).abs() < 0.02 * fine,
            "{fine} s in 1 ms ticks, {coarse} s in 15 ms ticks"
        );
    }
}
