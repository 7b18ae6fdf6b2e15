//! Driver of the PTA bridge (PROTOCOLS.md "PTA bridge"), generic over any
//! byte transport: the serial port on the cell, a pty to the simulator, or
//! an in-memory `tokio::io::duplex` in tests.
//!
//! One reader task matches replies to commands by sequence number and
//! applies events; one heartbeat task sends `HB` every 100 ms so the
//! bridge's 300 ms watchdog stays fed. Every command waits for its `OK` or
//! `ERR` at most `ack_timeout`; a timeout, garbage on the line or a closed
//! link marks the torch disconnected with the reason in
//! [`TorchStatus::fault`], which the cell treats as a fault (arc off, motion
//! stopped). Only `HELLO` clears the fault.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::FutureExt;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, BufReader};
use tokio::sync::{oneshot, watch};
use tokio::task::AbortHandle;

use super::protocol::{self, LineRead, EVENT_SEQ, MAX_LINE};
use super::{TorchTables, MAX_CODE};
use crate::{HardwareError, Torch, TorchStatus};

/// The host sends `HB` this often (PROTOCOLS.md).
pub const HEARTBEAT: Duration = Duration::from_millis(100);

/// How often a lost link is reopened.
pub const REOPEN_INTERVAL: Duration = Duration::from_millis(500);

/// Opens the link again (the same shape as `transport::Connector`).
pub type Reopen<T> = Box<dyn Fn() -> BoxFuture<'static, std::io::Result<T>> + Send + Sync>;

const DEVICE: &str = "torch";

type Writer = Box<dyn AsyncWrite + Unpin + Send>;

enum Reply {
    Ok(String),
    Err(String),
    Failed(HardwareError),
}

struct Inner {
    writer: tokio::sync::Mutex<Writer>,
    pending: Mutex<HashMap<u16, oneshot::Sender<Reply>>>,
    next_seq: Mutex<u16>,
    status: watch::Sender<TorchStatus>,
    tables: TorchTables,
    ack_timeout: Duration,
}

/// The PTA bridge driver. Dropping it stops its tasks (the bridge's watchdog
/// then drops every relay within 300 ms).
pub struct PtaBridge {
    inner: Arc<Inner>,
    tasks: Vec<AbortHandle>,
}

impl Drop for PtaBridge {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl PtaBridge {
    /// Starts the reader and heartbeat on `transport` without greeting the
    /// bridge: the status says disconnected until the first reply, and the
    /// bridge refuses `ARC 1` until [`Torch::hello`]. Needs a Tokio runtime.
    pub fn new<T>(transport: T, tables: TorchTables, ack_timeout: Duration) -> PtaBridge
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        PtaBridge::start(transport, None, tables, ack_timeout)
    }

    /// [`PtaBridge::new`] on `transport`, reopening the link with `reopen`
    /// every [`REOPEN_INTERVAL`] after it is lost (USB cable pulled and
    /// plugged back). A reopened bridge has rebooted (`BOOT`): the fault
    /// stays in the status until `HELLO` (an operator's reset).
    pub fn with_reopen<T>(
        transport: T,
        reopen: Reopen<T>,
        tables: TorchTables,
        ack_timeout: Duration,
    ) -> PtaBridge
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        PtaBridge::start(transport, Some(reopen), tables, ack_timeout)
    }

    fn start<T>(
        transport: T,
        reopen: Option<Reopen<T>>,
        tables: TorchTables,
        ack_timeout: Duration,
    ) -> PtaBridge
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let (read, write) = tokio::io::split(transport);
        let (status, _) = watch::channel(TorchStatus::default());
        let inner = Arc::new(Inner {
            writer: tokio::sync::Mutex::new(Box::new(write)),
            pending: Mutex::new(HashMap::new()),
            next_seq: Mutex::new(0),
            status,
            tables,
            ack_timeout,
        });
        let reader = tokio::spawn(link_loop(inner.clone(), read, reopen));
        let beat = inner.clone();
        let heartbeat = tokio::spawn(async move {
            let mut tick = tokio::time::interval(HEARTBEAT);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                // A failure is already recorded in the status by `command`.
                let _ = beat.command("HB").await;
            }
        });
        PtaBridge {
            inner,
            tasks: vec![reader.abort_handle(), heartbeat.abort_handle()],
        }
    }

    /// [`PtaBridge::new`], then `HELLO`: a bridge that does not answer is an
    /// error here rather than a disconnected status later.
    pub async fn connect<T>(
        transport: T,
        tables: TorchTables,
        ack_timeout: Duration,
    ) -> Result<PtaBridge, HardwareError>
    where
        T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let bridge = PtaBridge::new(transport, tables, ack_timeout);
        bridge.inner.hello().await?;
        Ok(bridge)
    }

    /// `STATUS`: what the bridge itself reports (pilot arc powder current
    /// gas watchdog), parsed into a [`TorchStatus`].
    pub async fn query_status(&self) -> Result<TorchStatus, HardwareError> {
        let data = self.inner.command("STATUS").await?;
        let fields: Vec<u8> = data
            .split_ascii_whitespace()
            .map(str::parse::<u8>)
            .collect::<Result<_, _>>()
            .map_err(|_| {
                self.inner
                    .garbage(format!("STATUS reply '{data}' is not 6 numbers"))
            })?;
        let [pilot, arc, powder, current, gas, watchdog] = fields[..] else {
            return Err(self
                .inner
                .garbage(format!("STATUS reply '{data}' is not 6 numbers")));
        };
        Ok(TorchStatus {
            connected: true,
            pilot: pilot != 0,
            arc: arc != 0,
            powder: powder != 0,
            current_code: current,
            current_a: self.inner.tables.current.value(current),
            gas_code: gas,
            gas_l_per_min: self.inner.tables.gas.value(gas),
            watchdog_tripped: watchdog != 0,
            fault: None,
        })
    }
}

impl Inner {
    fn next_seq(&self) -> u16 {
        let mut s = self.next_seq.lock().unwrap_or_else(|e| e.into_inner());
        // 1–65535, wrapping; 0 is reserved for events.
        *s = if *s == u16::MAX { 1 } else { *s + 1 };
        *s
    }

    /// Records a link fault and fails every command still waiting.
    fn fail_link(&self, error: HardwareError) {
        let message = error.to_string();
        self.status.send_modify(|s| {
            s.connected = false;
            s.fault = Some(message);
        });
        self.fail_pending(error);
    }

    /// The link is gone (closed, unplugged, a read or write failed): the
    /// bridge is unpowered (its relays drop at once) or hears no heartbeat
    /// (its watchdog drops them within 300 ms, firmware/pta_bridge). The
    /// status shows them off, as the hardware guarantees, rather than the
    /// last commanded state of a device nobody can reach. A bridge that
    /// still talks but makes no sense (`garbage`, a missed acknowledgement)
    /// keeps its last known relays: nothing guarantees those are off.
    fn link_gone(&self, error: HardwareError) {
        let message = format!(
            "{error}; the bridge drops every relay when it loses power or hears nothing for 300 ms"
        );
        self.status.send_modify(|s| {
            s.connected = false;
            s.fault = Some(message);
            self.relays_dropped(s);
        });
        self.fail_pending(error);
    }

    /// What the bridge does on a watchdog trip, a boot or a power loss:
    /// every relay off, both set-points zero.
    fn relays_dropped(&self, s: &mut TorchStatus) {
        s.pilot = false;
        s.arc = false;
        s.powder = false;
        s.current_code = 0;
        s.current_a = self.tables.current.value(0);
        s.gas_code = 0;
        s.gas_l_per_min = self.tables.gas.value(0);
    }

    fn fail_pending(&self, error: HardwareError) {
        let pending: Vec<_> = self
            .pending
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .drain()
            .collect();
        for (_, tx) in pending {
            let _ = tx.send(Reply::Failed(error.clone()));
        }
    }

    fn garbage(&self, detail: String) -> HardwareError {
        let e = HardwareError::Protocol {
            device: DEVICE,
            detail,
        };
        self.fail_link(e.clone());
        e
    }

    /// Sends `cmd` and waits for its reply; `OK` data on success.
    async fn command(&self, cmd: &str) -> Result<String, HardwareError> {
        let (tx, rx) = oneshot::channel();
        let timeout_ms = self.ack_timeout.as_millis() as u64;
        let mut seq = 0;
        let write = async {
            // The seq is taken under the writer lock, so the bridge sees
            // them in increasing order.
            let mut w = self.writer.lock().await;
            seq = self.next_seq();
            self.pending
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .insert(seq, tx);
            let line = protocol::frame(&format!("{seq} {cmd}"));
            w.write_all(line.as_bytes()).await?;
            w.flush().await
        };
        let outcome = tokio::time::timeout(self.ack_timeout, async {
            write.await.map_err(|e| HardwareError::NotConnected {
                device: DEVICE,
                detail: format!("writing to the bridge failed ({e}); check the USB cable"),
            })?;
            rx.await.map_err(|_| HardwareError::NotConnected {
                device: DEVICE,
                detail: "the bridge link closed".into(),
            })
        })
        .await;
        let reply = match outcome {
            Ok(Ok(reply)) => reply,
            Ok(Err(e)) => {
                self.forget(seq);
                self.link_gone(e.clone());
                return Err(e);
            }
            Err(_) => {
                self.forget(seq);
                let e = HardwareError::Timeout {
                    device: DEVICE,
                    timeout_ms,
                };
                self.status.send_modify(|s| {
                    s.connected = false;
                    s.fault = Some(format!(
                        "the bridge did not acknowledge {cmd} within {timeout_ms} ms; check its USB cable and power"
                    ));
                });
                return Err(e);
            }
        };
        match reply {
            Reply::Ok(data) => {
                self.status.send_if_modified(|s| {
                    let was = s.connected;
                    s.connected = true;
                    !was
                });
                Ok(data)
            }
            Reply::Err(text) => Err(HardwareError::Device {
                device: DEVICE,
                detail: format!("bridge refused {cmd}: {text}"),
            }),
            Reply::Failed(e) => Err(e),
        }
    }

    fn forget(&self, seq: u16) {
        self.pending
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&seq);
    }

    async fn hello(&self) -> Result<String, HardwareError> {
        let version = self.command("HELLO").await?;
        self.status.send_modify(|s| {
            s.connected = true;
            s.watchdog_tripped = false;
            s.fault = None;
        });
        Ok(version)
    }

    async fn set_point(&self, gas: bool, code: u8) -> Result<(), HardwareError> {
        if code > MAX_CODE {
            return Err(HardwareError::Device {
                device: DEVICE,
                detail: format!(
                    "set-point code {code} is outside 0–{MAX_CODE}; check the program's M102/M103 P word"
                ),
            });
        }
        let what = if gas { "GAS" } else { "CURRENT" };
        self.command(&format!("SET {what} {code}")).await?;
        let tables = &self.tables;
        self.status.send_modify(|s| {
            if gas {
                s.gas_code = code;
                s.gas_l_per_min = tables.gas.value(code);
            } else {
                s.current_code = code;
                s.current_a = tables.current.value(code);
            }
        });
        Ok(())
    }

    async fn relay(&self, name: &str, on: bool) -> Result<(), HardwareError> {
        if name == "ARC" && on && self.status.borrow().watchdog_tripped {
            // The bridge would refuse it too (ERR 4); say why here.
            return Err(HardwareError::Interlock(
                "the bridge dropped its relays (watchdog or reboot); it takes ARC 1 only after HELLO (reset the cell)".into(),
            ));
        }
        self.command(&format!("{name} {}", u8::from(on))).await?;
        self.status.send_modify(|s| match name {
            "PILOT" => s.pilot = on,
            "ARC" => s.arc = on,
            _ => s.powder = on,
        });
        Ok(())
    }

    async fn all_off(&self) -> Result<(), HardwareError> {
        // Arc first: it is the one that burns. Every step is tried even if
        // an earlier one failed; the first error is returned.
        let steps = [
            self.relay("ARC", false).await,
            self.relay("PILOT", false).await,
            self.relay("POWDER", false).await,
            self.set_point(false, 0).await,
            self.set_point(true, 0).await,
        ];
        steps.into_iter().collect()
    }

    fn on_line(&self, line: &[u8]) {
        let frame = match protocol::parse(line) {
            Ok(f) => f,
            Err(e) => {
                self.garbage(format!(
                    "'{}' ({e}); check the baud rate (115200) and the firmware",
                    protocol::escape(line)
                ));
                return;
            }
        };
        let kind = frame.words.first().copied().unwrap_or("");
        let rest = frame.words.get(1..).unwrap_or(&[]).join(" ");
        if frame.seq == EVENT_SEQ {
            match kind {
                "EVT" => self.on_event(&rest),
                // A line the bridge could not number (e.g. a bad checksum on
                // our side) is answered with seq 0; its command's own timeout
                // reports it.
                "ERR" => tracing::warn!("bridge: unnumbered error: {rest}"),
                _ => {
                    self.garbage(format!("unexpected line '{}'", protocol::escape(line)));
                }
            }
            return;
        }
        let reply = match kind {
            "OK" => Reply::Ok(rest),
            "ERR" => Reply::Err(rest),
            _ => {
                self.garbage(format!(
                    "reply '{}' is neither OK nor ERR",
                    protocol::escape(line)
                ));
                return;
            }
        };
        let waiting = self
            .pending
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&frame.seq);
        match waiting {
            Some(tx) => {
                let _ = tx.send(reply);
            }
            // A reply after its command timed out: the timeout is reported.
            None => tracing::warn!("bridge: reply to seq {} nobody waits for", frame.seq),
        }
    }

    fn on_event(&self, event: &str) {
        let name = event.split_ascii_whitespace().next().unwrap_or("");
        match name {
            "WATCHDOG" | "BOOT" => {
                self.status.send_modify(|s| {
                    self.relays_dropped(s);
                    s.watchdog_tripped = true;
                });
            }
            _ => tracing::warn!("bridge: unknown event '{event}'"),
        }
    }
}

/// Reads the link until it is lost; then, with `reopen`, opens it again
/// and carries on.
async fn link_loop<T>(inner: Arc<Inner>, read: tokio::io::ReadHalf<T>, reopen: Option<Reopen<T>>)
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let mut read = read;
    loop {
        read_loop(inner.clone(), BufReader::new(read)).await;
        let Some(reopen) = &reopen else { return };
        read = loop {
            tokio::time::sleep(REOPEN_INTERVAL).await;
            match reopen().await {
                Ok(transport) => {
                    let (r, w) = tokio::io::split(transport);
                    *inner.writer.lock().await = Box::new(w);
                    tracing::info!("torch bridge link reopened");
                    break r;
                }
                Err(e) => {
                    // The status says why it is still down (a wrong path, a
                    // missing device), not only that it went down.
                    let why = format!("the bridge link is down: {e}");
                    inner.status.send_if_modified(|s| {
                        let changed = s.connected || s.fault.as_deref() != Some(why.as_str());
                        s.connected = false;
                        s.fault = Some(why.clone());
                        changed
                    });
                    tracing::debug!("torch bridge link still down: {e}");
                }
            }
        };
    }
}

async fn read_loop<R>(inner: Arc<Inner>, mut reader: BufReader<R>)
where
    R: AsyncRead + Unpin,
{
    let mut buf = Vec::with_capacity(MAX_LINE);
    loop {
        match protocol::read_line(&mut reader, &mut buf, MAX_LINE).await {
            Ok(LineRead::Line) => {
                if !buf.iter().all(u8::is_ascii_whitespace) {
                    inner.on_line(&buf);
                }
            }
            Ok(LineRead::TooLong) => {
                inner.garbage(format!(
                    "a line longer than {MAX_LINE} bytes; check the baud rate (115200) and the firmware"
                ));
            }
            Ok(LineRead::Eof) => {
                inner.link_gone(HardwareError::NotConnected {
                    device: DEVICE,
                    detail: "the bridge link closed; check the USB cable".into(),
                });
                return;
            }
            Err(e) => {
                inner.link_gone(HardwareError::NotConnected {
                    device: DEVICE,
                    detail: format!("reading from the bridge failed ({e}); check the USB cable"),
                });
                return;
            }
        }
    }
}

impl Torch for PtaBridge {
    fn status(&self) -> watch::Receiver<TorchStatus> {
        self.inner.status.subscribe()
    }

    fn hello(&self) -> BoxFuture<'_, Result<String, HardwareError>> {
        self.inner.hello().boxed()
    }

    fn set_current(&self, code: u8) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.set_point(false, code).boxed()
    }

    fn set_gas(&self, code: u8) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.set_point(true, code).boxed()
    }

    fn pilot(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.relay("PILOT", on).boxed()
    }

    fn arc(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.relay("ARC", on).boxed()
    }

    fn powder(&self, on: bool) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.relay("POWDER", on).boxed()
    }

    fn all_off(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.inner.all_off().boxed()
    }
}
