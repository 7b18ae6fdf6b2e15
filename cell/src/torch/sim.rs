//! A PTA bridge in Rust speaking the firmware's protocol (PROTOCOLS.md "PTA
//! bridge"; `firmware/pta_bridge/pta_bridge.ino` is the same logic in C++),
//! for tests and `kind = "sim"`. It runs on any byte transport: an in-memory
//! duplex ([`BridgeSim::duplex`]) or a pty.
//!
//! Faults a real bridge shows can be injected ([`BridgeFault`]): garbage on
//! the line (wrong baud rate, noise), a bridge that hears nothing (USB cable
//! pulled: its watchdog drops the relays), replies with bad checksums.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, BufReader};
use tokio::sync::{mpsc, Notify};
use tokio::task::AbortHandle;
use tokio::time::Instant;

use super::protocol::{self, err, LineRead, MAX_LINE};
use super::MAX_CODE;

/// The bridge's watchdog: no valid line for this long drops every relay.
pub const WATCHDOG: Duration = Duration::from_millis(300);

/// Firmware version the simulator reports to `HELLO`.
pub const SIM_VERSION: &str = "pta_bridge-sim 1.0";

/// A fault to inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BridgeFault {
    #[default]
    None,
    /// Every reply is replaced by non-protocol bytes.
    Garbage,
    /// The bridge hears nothing (and so says nothing): its watchdog trips.
    Silent,
    /// Replies carry a wrong checksum.
    BadChecksum,
}

/// What the simulated bridge's outputs are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BridgeState {
    pub pilot: bool,
    pub arc: bool,
    pub powder: bool,
    pub current_code: u8,
    pub gas_code: u8,
    /// After BOOT or WATCHDOG, until HELLO: `ARC 1` is refused.
    pub tripped: bool,
    /// How often the watchdog has fired.
    pub watchdog_trips: u32,
}

/// One line the bridge received.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedLine {
    /// Wall-clock order (strict even when Tokio's clock is paused in tests).
    pub at: std::time::Instant,
    /// Tokio's clock (follows a paused test clock).
    pub sim_time: Instant,
    pub line: String,
    /// False when the line was lost to [`BridgeFault::Silent`].
    pub heard: bool,
}

#[derive(Default)]
struct Shared {
    state: Mutex<BridgeState>,
    fault: Mutex<BridgeFault>,
    log: Mutex<Vec<ReceivedLine>>,
    reboot: Notify,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running simulated bridge; dropping it stops it (the link then closes).
pub struct BridgeSim {
    shared: Arc<Shared>,
    tasks: Vec<AbortHandle>,
}

impl Drop for BridgeSim {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl BridgeSim {
    /// Runs the bridge on `transport`; it announces `BOOT` first.
    pub fn spawn<T>(transport: T) -> BridgeSim
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        BridgeSim::spawn_with_watchdog(transport, WATCHDOG)
    }

    /// [`BridgeSim::spawn`] with another watchdog time (a test on a real
    /// clock may want more slack than the firmware's 300 ms).
    pub fn spawn_with_watchdog<T>(transport: T, watchdog: Duration) -> BridgeSim
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let shared = Arc::new(Shared::default());
        let (read, write) = tokio::io::split(transport);
        let (lines_tx, lines_rx) = mpsc::channel(64);
        // Reading lives in its own task so a half-read line is never lost
        // when the watchdog timer wins the select below.
        let reader = tokio::spawn(async move {
            let mut reader = BufReader::new(read);
            let mut buf = Vec::with_capacity(MAX_LINE);
            loop {
                let item = match protocol::read_line(&mut reader, &mut buf, MAX_LINE).await {
                    Ok(LineRead::Line) => Some(buf.clone()),
                    Ok(LineRead::TooLong) => None,
                    Ok(LineRead::Eof) | Err(_) => return,
                };
                if lines_tx.send(item).await.is_err() {
                    return;
                }
            }
        });
        let main = tokio::spawn(run(shared.clone(), write, lines_rx, watchdog));
        BridgeSim {
            shared,
            tasks: vec![reader.abort_handle(), main.abort_handle()],
        }
    }

    /// A bridge on one end of an in-memory link; the other end is returned
    /// for the driver.
    pub fn duplex() -> (tokio::io::DuplexStream, BridgeSim) {
        BridgeSim::duplex_with_watchdog(WATCHDOG)
    }

    /// [`BridgeSim::duplex`] with another watchdog time.
    pub fn duplex_with_watchdog(watchdog: Duration) -> (tokio::io::DuplexStream, BridgeSim) {
        let (host, bridge) = tokio::io::duplex(4096);
        (host, BridgeSim::spawn_with_watchdog(bridge, watchdog))
    }

    pub fn state(&self) -> BridgeState {
        *lock(&self.shared.state)
    }

    pub fn set_fault(&self, fault: BridgeFault) {
        *lock(&self.shared.fault) = fault;
    }

    /// Every line received so far, in order.
    pub fn log(&self) -> Vec<ReceivedLine> {
        lock(&self.shared.log).clone()
    }

    /// A power cycle: everything off, `EVT BOOT`, `ARC 1` refused until HELLO.
    pub fn reboot(&self) {
        self.shared.reboot.notify_one();
    }
}

fn drop_outputs(s: &mut BridgeState) {
    s.pilot = false;
    s.arc = false;
    s.powder = false;
    s.current_code = 0;
    s.gas_code = 0;
    s.tripped = true;
}

async fn run<W>(
    shared: Arc<Shared>,
    mut write: W,
    mut lines: mpsc::Receiver<Option<Vec<u8>>>,
    watchdog: Duration,
) where
    W: AsyncWrite + Unpin,
{
    drop_outputs(&mut lock(&shared.state));
    if send(&shared, &mut write, "0 EVT BOOT").await.is_err() {
        return;
    }
    let mut deadline = Instant::now() + watchdog;
    let mut quiet_reported = false;
    let mut link_open = true;
    loop {
        if !link_open && quiet_reported {
            // Unplugged, and the watchdog has dropped everything.
            return;
        }
        tokio::select! {
            item = lines.recv(), if link_open => {
                let Some(item) = item else {
                    // The host is gone; the bridge stays powered and its
                    // watchdog still has to fire.
                    link_open = false;
                    continue;
                };
                let reply = match item {
                    Some(line) => {
                        let text = String::from_utf8_lossy(&line).into_owned();
                        let heard = *lock(&shared.fault) != BridgeFault::Silent;
                        lock(&shared.log).push(ReceivedLine {
                            at: std::time::Instant::now(),
                            sim_time: Instant::now(),
                            line: text,
                            heard,
                        });
                        if !heard {
                            continue;
                        }
                        match protocol::parse(&line) {
                            Ok(frame) => {
                                // Only a valid line feeds the watchdog.
                                deadline = Instant::now() + watchdog;
                                quiet_reported = false;
                                let body = execute(&mut lock(&shared.state), &frame.words);
                                format!("{} {body}", frame.seq)
                            }
                            Err(e) => {
                                let seq = leading_seq(&line);
                                format!("{seq} ERR {} {e}", err::CHECKSUM)
                            }
                        }
                    }
                    None => format!("0 ERR {} line longer than {MAX_LINE} bytes", err::TOO_LONG),
                };
                // A write error means the host is gone; the watchdog still runs.
                let _ = send(&shared, &mut write, &reply).await;
            }
            _ = tokio::time::sleep_until(deadline), if !quiet_reported => {
                quiet_reported = true;
                {
                    let mut s = lock(&shared.state);
                    drop_outputs(&mut s);
                    s.watchdog_trips += 1;
                }
                let _ = send(&shared, &mut write, "0 EVT WATCHDOG").await;
            }
            _ = shared.reboot.notified() => {
                drop_outputs(&mut lock(&shared.state));
                deadline = Instant::now() + watchdog;
                quiet_reported = false;
                let _ = send(&shared, &mut write, "0 EVT BOOT").await;
            }
        }
    }
}

/// The seq a line starts with, if it parses (to number an ERR reply).
fn leading_seq(line: &[u8]) -> u16 {
    std::str::from_utf8(line)
        .ok()
        .and_then(|t| t.split_ascii_whitespace().next())
        .and_then(|w| w.parse().ok())
        .unwrap_or(0)
}

/// Writes `body` as a frame, or as the injected fault makes it.
async fn send<W: AsyncWrite + Unpin>(
    shared: &Shared,
    write: &mut W,
    body: &str,
) -> std::io::Result<()> {
    let fault = *lock(&shared.fault);
    let bytes = match fault {
        BridgeFault::None => protocol::frame(body).into_bytes(),
        BridgeFault::Silent => return Ok(()),
        BridgeFault::Garbage => b"\x15\xfe~?#GARBAGE\x00\n".to_vec(),
        BridgeFault::BadChecksum => {
            let good = protocol::checksum(body.as_bytes());
            format!("{body} *{:02X}\n", good ^ 0x5A).into_bytes()
        }
    };
    write.write_all(&bytes).await?;
    write.flush().await
}

fn flag(arg: Option<&&str>) -> Option<bool> {
    match arg.copied() {
        Some("0") => Some(false),
        Some("1") => Some(true),
        _ => None,
    }
}

/// Applies one valid command; the reply without its seq.
fn execute(s: &mut BridgeState, words: &[&str]) -> String {
    let bad_arg = || format!("ERR {} missing or bad argument", err::ARGUMENT);
    match words {
        ["HELLO"] => {
            s.tripped = false;
            format!("OK {SIM_VERSION}")
        }
        ["HB"] => "OK".into(),
        ["STATUS"] => format!(
            "OK {} {} {} {} {} {}",
            u8::from(s.pilot),
            u8::from(s.arc),
            u8::from(s.powder),
            s.current_code,
            s.gas_code,
            u8::from(s.tripped)
        ),
        ["SET", what @ ("CURRENT" | "GAS"), n] => match n.parse::<u8>() {
            Ok(code) if code <= MAX_CODE => {
                if *what == "CURRENT" {
                    s.current_code = code;
                } else {
                    s.gas_code = code;
                }
                "OK".into()
            }
            _ => bad_arg(),
        },
        [cmd @ ("PILOT" | "ARC" | "POWDER"), rest @ ..] if rest.len() <= 1 => {
            let Some(on) = flag(rest.first()) else {
                return bad_arg();
            };
            match *cmd {
                "PILOT" => {
                    s.pilot = on;
                    // The transferred arc cannot burn without the pilot.
                    if !on {
                        s.arc = false;
                    }
                }
                "ARC" if on && s.tripped => {
                    return format!("ERR {} watchdog or boot: send HELLO first", err::NOT_ARMED)
                }
                "ARC" if on && !s.pilot => {
                    return format!("ERR {} pilot arc is off", err::NO_PILOT)
                }
                "ARC" => s.arc = on,
                _ => s.powder = on,
            }
            "OK".into()
        }
        _ => format!("ERR {} unknown command", err::UNKNOWN),
    }
}
