//! What the KFLOP and grbl simulators share: a pty served by one task that
//! feeds bytes to the device model, advances its clock in time-scaled steps,
//! writes what it answers, and obeys the test controls (faults, unplug,
//! replug). The device model sits behind a mutex so tests can read the
//! simulated position and the simulator's own checks.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;

use crate::transport::SimPty;
use crate::AxesPosition;

/// A fault a test can inject.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// The controller raises an alarm (KFLOP: an axis disabled by a
    /// following error; grbl: `ALARM:1`, hard limit) and stops.
    Alarm,
    /// The next value reply is garbage.
    Garbage,
    /// The controller stops answering (`true`) or answers again (`false`).
    Silent(bool),
}

/// What the simulator observed, for assertions and the benchmark.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimStats {
    /// The host sent more than the controller can hold (buffer or RX).
    pub overrun: bool,
    /// Commands the simulator refused as malformed or out of order.
    pub bad_commands: Vec<String>,
    /// Motion segments / blocks finished.
    pub executed: u64,
    /// Most buffered at once.
    pub max_fill: usize,
    pub capacity: usize,
    /// (wall time, buffered segments, segments executed) sampled every tick
    /// while moving.
    pub fill_trace: Vec<(Instant, usize, u64)>,
    /// (wall time of the host's answer, how long after the simulator's last
    /// write it came): the host's round trip over the link, pty and both
    /// schedulers included, e.g. from a grbl `ok` to the refill it frees.
    pub round_trips: Vec<(Instant, Duration)>,
}

impl SimStats {
    /// Lowest fill between `from` and `to` (wall times), if any sample.
    pub fn min_fill_between(&self, from: Instant, to: Instant) -> Option<usize> {
        self.fill_trace
            .iter()
            .filter(|(t, _, _)| *t >= from && *t <= to)
            .map(|(_, f, _)| *f)
            .min()
    }

    /// Segments executed per second between `from` and `to` (wall times).
    pub fn rate_between(&self, from: Instant, to: Instant) -> Option<f64> {
        let mut inside = self
            .fill_trace
            .iter()
            .filter(|(t, _, _)| *t >= from && *t <= to);
        let (t0, _, e0) = inside.next()?;
        let (t1, _, e1) = inside.next_back()?;
        let dt = t1.duration_since(*t0).as_secs_f64();
        (dt > 0.0).then(|| (e1 - e0) as f64 / dt)
    }
}

/// A controller model the pty loop drives.
pub trait SimDevice: Send + 'static {
    /// Bytes from the host; answers go to `out`.
    fn on_input(&mut self, bytes: &[u8], out: &mut Vec<u8>);
    /// Advance `machine_dt` seconds of machine time; pushes go to `out`.
    fn tick(&mut self, machine_dt: f64, now: Instant, out: &mut Vec<u8>);
    /// A host opened the port (a fresh pty): banner, if any.
    fn on_plug(&mut self, out: &mut Vec<u8>);
    fn inject(&mut self, fault: Fault, out: &mut Vec<u8>);
    /// The link went away (cable pulled). A KFLOP's watchdog thread
    /// (Dynomotion's WatchdogStatusRequests.c) and grbl's reset on the
    /// next open both end motion: the models stop here.
    fn on_unplug(&mut self);
    fn position(&self) -> AxesPosition;
    fn stats(&mut self) -> &mut SimStats;
}

enum Ctl {
    Unplug,
    Replug,
    Silent(bool),
}

/// A running simulator.
pub struct SimHandle<D: SimDevice> {
    device: Arc<Mutex<D>>,
    ctl: mpsc::UnboundedSender<Ctl>,
    link: PathBuf,
}

fn lock<D>(m: &Mutex<D>) -> std::sync::MutexGuard<'_, D> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl<D: SimDevice> SimHandle<D> {
    /// Serves `device` on a new pty whose slave `link` points at (a
    /// symlink, as udev makes `/dev/kflop`).
    pub fn start(device: D, link: &Path, time_scale: f64) -> io::Result<SimHandle<D>> {
        let device = Arc::new(Mutex::new(device));
        let (ctl, rx) = mpsc::unbounded_channel();
        let pty = SimPty::open()?;
        pty.link_at(link)?;
        tokio::spawn(serve(device.clone(), pty, link.to_owned(), rx, time_scale));
        Ok(SimHandle {
            device,
            ctl,
            link: link.to_owned(),
        })
    }

    /// The path a driver opens.
    pub fn link(&self) -> &Path {
        &self.link
    }

    /// Simulated machine position (mm, degrees).
    pub fn position(&self) -> AxesPosition {
        lock(&self.device).position()
    }

    /// A reader of the simulated position that outlives this borrow (the
    /// simulated scanner renders the table where these axes are).
    pub fn position_reader(&self) -> impl Fn() -> AxesPosition + Send + Sync + 'static {
        let device = self.device.clone();
        move || lock(&device).position()
    }

    pub fn stats(&self) -> SimStats {
        lock(&self.device).stats().clone()
    }

    /// Runs `f` on the device model (test set-up and inspection).
    pub fn with<R>(&self, f: impl FnOnce(&mut D) -> R) -> R {
        f(&mut lock(&self.device))
    }

    pub fn inject(&self, fault: Fault) {
        if let Fault::Silent(on) = fault {
            let _ = self.ctl.send(Ctl::Silent(on));
        }
        // Alarm and garbage act through the device; their pushes are
        // written on the next tick.
        let mut out = Vec::new();
        lock(&self.device).inject(fault, &mut out);
        let _ = out;
    }

    /// Closes the link as a pulled USB cable does: the pty goes away.
    pub fn unplug(&self) {
        let _ = self.ctl.send(Ctl::Unplug);
    }

    /// A new pty appears behind the same link path.
    pub fn replug(&self) {
        let _ = self.ctl.send(Ctl::Replug);
    }
}

impl<D: SimDevice> Drop for SimHandle<D> {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.link);
    }
}

async fn serve<D: SimDevice>(
    device: Arc<Mutex<D>>,
    pty: SimPty,
    link: PathBuf,
    mut ctl: mpsc::UnboundedReceiver<Ctl>,
    time_scale: f64,
) {
    let mut pty = Some(pty);
    let mut silent = false;
    let mut buf = vec![0u8; 16384];
    let mut out: Vec<u8> = Vec::with_capacity(16384);
    let mut last = Instant::now();
    // When the simulator last wrote to the host, until the host answers.
    let mut wrote_at: Option<Instant> = None;
    let mut tick = tokio::time::interval(Duration::from_millis(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    lock(&device).on_plug(&mut out);
    loop {
        if !out.is_empty() {
            if let (Some(p), false) = (pty.as_mut(), silent) {
                if p.master.write_all(&out).await.is_err() {
                    // Nobody has the port open; drop what was said.
                }
                wrote_at = wrote_at.or(Some(Instant::now()));
            }
            out.clear();
        }
        tokio::select! {
            read = async {
                match pty.as_mut() {
                    Some(p) => p.master.read(&mut buf).await,
                    None => std::future::pending().await,
                }
            } => {
                match read {
                    Ok(n) if n > 0 => {
                        // Catch the clock up first: the controller runs
                        // continuously, not in 1 ms steps.
                        let now = Instant::now();
                        let dt = now.duration_since(last).as_secs_f64();
                        last = now;
                        let mut device = lock(&device);
                        if let Some(at) = wrote_at.take() {
                            device.stats().round_trips.push((now, now.duration_since(at)));
                        }
                        device.tick(dt * time_scale, now, &mut out);
                        if !silent {
                            device.on_input(&buf[..n], &mut out);
                        }
                    }
                    // EIO while no host has the slave open: wait a little.
                    _ => tokio::time::sleep(Duration::from_millis(2)).await,
                }
            }
            _ = tick.tick() => {
                let now = Instant::now();
                let dt = now.duration_since(last).as_secs_f64();
                last = now;
                lock(&device).tick(dt * time_scale, now, &mut out);
            }
            c = ctl.recv() => match c {
                None => return,
                Some(Ctl::Unplug) => {
                    pty = None;
                    lock(&device).on_unplug();
                    let _ = std::fs::remove_file(&link);
                }
                Some(Ctl::Replug) => {
                    if pty.is_none() {
                        if let Ok(p) = SimPty::open() {
                            if p.link_at(&link).is_ok() {
                                pty = Some(p);
                                lock(&device).on_plug(&mut out);
                            }
                        }
                    }
                }
                Some(Ctl::Silent(on)) => silent = on,
            }
        }
    }
}
