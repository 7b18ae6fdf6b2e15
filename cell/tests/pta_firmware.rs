//! The Arduino sketch `firmware/pta_bridge/pta_bridge.ino`, built for the
//! host with g++ and a small Arduino stand-in (`firmware/pta_bridge/host/`),
//! speaks PROTOCOLS.md "PTA bridge" and the Rust driver can drive it: the
//! firmware, not only its Rust simulator, is what these tests hold to the
//! protocol. Relay and PWM writes come back on the stand-in's stderr.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use mend_cell::torch::bridge::PtaBridge;
use mend_cell::torch::protocol;
use mend_cell::torch::TorchTables;
use mend_cell::Torch;

fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware/pta_bridge")
}

/// Builds the sketch for the host into `dir`.
fn build(dir: &Path) -> PathBuf {
    let src = firmware_dir();
    let exe = dir.join("pta_bridge_host");
    let out = Command::new("g++")
        .args(["-std=gnu++11", "-Wall", "-Wextra", "-Werror", "-O1", "-I"])
        .arg(src.join("host"))
        .args(["-include", "Arduino.h", "-x", "c++"])
        .arg(src.join("pta_bridge.ino"))
        .args(["-x", "none"])
        .arg(src.join("host/host_main.cpp"))
        .arg("-o")
        .arg(&exe)
        .output()
        .expect("g++ is needed to build the bridge firmware for the host (apt-get install g++)");
    assert!(
        out.status.success(),
        "the sketch does not build: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    exe
}

/// The firmware running on the host: its serial lines and pin writes.
struct Firmware {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: mpsc::Receiver<String>,
    pins: mpsc::Receiver<String>,
    _dir: tempfile::TempDir,
}

impl Drop for Firmware {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn lines_of(r: impl Read + Send + 'static) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines() {
            let Ok(line) = line else { return };
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    rx
}

impl Firmware {
    fn start() -> Firmware {
        let dir = tempfile::tempdir().unwrap();
        let exe = build(dir.path());
        let mut child = Command::new(exe)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take();
        let lines = lines_of(child.stdout.take().unwrap());
        let pins = lines_of(child.stderr.take().unwrap());
        Firmware {
            child,
            stdin,
            lines,
            pins,
            _dir: dir,
        }
    }

    /// The next reply, checksum checked, as "seq words…".
    fn reply(&self) -> String {
        let line = self
            .lines
            .recv_timeout(Duration::from_secs(3))
            .expect("the firmware answers");
        let f = protocol::parse(line.as_bytes())
            .unwrap_or_else(|e| panic!("'{line}' is not a valid frame: {e}"));
        format!("{} {}", f.seq, f.words.join(" "))
    }

    fn send_raw(&mut self, bytes: &[u8]) -> String {
        let stdin = self.stdin.as_mut().unwrap();
        stdin.write_all(bytes).unwrap();
        stdin.flush().unwrap();
        self.reply()
    }

    fn cmd(&mut self, body: &str) -> String {
        self.send_raw(protocol::frame(body).as_bytes())
    }

    /// Pin writes logged since the last call: (pin, value) in order. The
    /// firmware logs them before it replies, but on another pipe: a short
    /// wait lets them arrive.
    fn pin_writes(&self) -> Vec<(u8, i32)> {
        std::thread::sleep(Duration::from_millis(50));
        self.pins
            .try_iter()
            .filter_map(|l| {
                let mut w = l.split_whitespace().skip(1);
                Some((w.next()?.parse().ok()?, w.next()?.parse().ok()?))
            })
            .collect()
    }
}

const PILOT: u8 = 4;
const ARC: u8 = 5;
const POWDER: u8 = 6;
const CURRENT_PWM: u8 = 9;

/// The last value written to `pin`, if any.
fn last(writes: &[(u8, i32)], pin: u8) -> Option<i32> {
    writes
        .iter()
        .rev()
        .find(|(p, _)| *p == pin)
        .map(|(_, v)| *v)
}

#[test]
fn firmware_speaks_the_bridge_protocol() {
    let mut fw = Firmware::start();
    assert_eq!(fw.reply(), "0 EVT BOOT");
    let boot = fw.pin_writes();
    assert_eq!(last(&boot, ARC), Some(0));
    assert_eq!(last(&boot, PILOT), Some(0));
    // Refused after BOOT until HELLO.
    assert_eq!(fw.cmd("1 PILOT 1"), "1 OK");
    assert!(fw.cmd("2 ARC 1").starts_with("2 ERR 4"));
    assert_eq!(fw.cmd("3 HELLO"), "3 OK pta_bridge 1.0");
    assert_eq!(fw.cmd("4 ARC 1"), "4 OK");
    assert_eq!(last(&fw.pin_writes(), ARC), Some(1));
    // Bad lines: ERR and nothing changes.
    let corrupted = protocol::frame("5 ARC 0").replace("ARC 0", "ARC 9");
    assert!(fw.send_raw(corrupted.as_bytes()).starts_with("5 ERR 1"));
    assert!(fw.send_raw(b"6 ARC 0\n").starts_with("6 ERR 1"));
    assert!(fw.cmd("7 FLY 1").starts_with("7 ERR 2"));
    assert!(fw.cmd("8 SET GAS 64").starts_with("8 ERR 3"));
    assert!(fw.cmd("9 POWDER 2").starts_with("9 ERR 3"));
    let long = format!("{}\n", "A".repeat(150));
    assert!(fw.send_raw(long.as_bytes()).starts_with("0 ERR 6"));
    assert_eq!(fw.cmd("10 STATUS"), "10 OK 1 1 0 0 0 0");
    assert_eq!(last(&fw.pin_writes(), ARC), None, "no pin changed");
    // Set-points through the calibration curve to PWM.
    assert_eq!(fw.cmd("11 SET CURRENT 63"), "11 OK");
    assert_eq!(last(&fw.pin_writes(), CURRENT_PWM), Some(255));
    assert_eq!(fw.cmd("12 SET CURRENT 32"), "12 OK");
    let mid = last(&fw.pin_writes(), CURRENT_PWM).unwrap();
    assert!((100..160).contains(&mid), "code 32 → duty {mid}");
    assert_eq!(fw.cmd("13 POWDER 1"), "13 OK");
    assert_eq!(fw.cmd("14 STATUS"), "14 OK 1 1 1 32 0 0");
    // PILOT 0 takes the arc with it.
    assert_eq!(fw.cmd("15 PILOT 0"), "15 OK");
    assert!(fw.cmd("16 ARC 1").starts_with("16 ERR 5"));
    assert_eq!(fw.cmd("17 PILOT 1"), "17 OK");
    assert_eq!(fw.cmd("18 ARC 1"), "18 OK");
    // Silence: within 300 ms (plus the host's scheduling) everything drops.
    let quiet = Instant::now();
    assert_eq!(fw.reply(), "0 EVT WATCHDOG");
    let after = quiet.elapsed();
    assert!(
        after >= Duration::from_millis(290) && after < Duration::from_millis(600),
        "{after:?}"
    );
    let writes = fw.pin_writes();
    for pin in [ARC, PILOT, POWDER] {
        assert_eq!(last(&writes, pin), Some(0), "pin {pin}");
    }
    assert_eq!(last(&writes, CURRENT_PWM), Some(0));
    assert_eq!(fw.cmd("19 STATUS"), "19 OK 0 0 0 0 0 1");
    assert_eq!(fw.cmd("20 PILOT 1"), "20 OK");
    assert!(fw.cmd("21 ARC 1").starts_with("21 ERR 4"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rust_driver_drives_the_firmware_and_its_heartbeat_keeps_it_armed() {
    let mut fw = Firmware::start();
    // Pump bytes between an in-memory link and the process's pipes.
    let (host, bridge_end) = tokio::io::duplex(4096);
    let (mut from_driver, mut to_driver) = tokio::io::split(bridge_end);
    let mut stdin = fw.stdin.take().unwrap();
    let rt = tokio::runtime::Handle::current();
    let rt2 = rt.clone();
    std::thread::spawn(move || {
        use tokio::io::AsyncReadExt;
        let mut buf = [0u8; 256];
        while let Ok(n) = rt.block_on(from_driver.read(&mut buf)) {
            if n == 0 {
                break;
            }
            if stdin
                .write_all(&buf[..n])
                .and_then(|_| stdin.flush())
                .is_err()
            {
                return;
            }
        }
        // The driver is gone but the bridge stays powered and plugged in:
        // keep its serial input open (closing it ends the host build).
        loop {
            std::thread::park();
        }
    });
    let replies = std::mem::replace(&mut fw.lines, mpsc::channel().1);
    std::thread::spawn(move || {
        use tokio::io::AsyncWriteExt;
        for line in replies {
            let bytes = format!("{line}\n");
            if rt2.block_on(to_driver.write_all(bytes.as_bytes())).is_err() {
                return;
            }
        }
    });
    // The real clock and a real process: a generous ack timeout.
    let bridge = PtaBridge::connect(host, TorchTables::default(), Duration::from_millis(1000))
        .await
        .expect("the firmware answers HELLO");
    bridge.set_current(10).await.unwrap();
    bridge.powder(true).await.unwrap();
    bridge.pilot(true).await.unwrap();
    bridge.arc(true).await.unwrap();
    let st = bridge.status().borrow().clone();
    assert!(st.connected && st.arc && st.current_a == 10.0);
    // Heartbeats keep it armed well past the 300 ms watchdog.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let reported = bridge.query_status().await.unwrap();
    assert!(
        reported.arc && reported.pilot && !reported.watchdog_tripped,
        "{reported:?}"
    );
    assert_eq!(reported.current_code, 10);
    assert_eq!(last(&fw.pin_writes(), ARC), Some(1));
    // The host goes quiet: the firmware drops the arc by itself.
    drop(bridge);
    tokio::time::sleep(Duration::from_millis(700)).await;
    let writes = fw.pin_writes();
    assert_eq!(last(&writes, ARC), Some(0), "{writes:?}");
    assert_eq!(last(&writes, POWDER), Some(0));
}
