//! The PTA bridge driver against its simulator, the scanner shim
//! client against the simulated shim, and the cell's interlocks and fault
//! handling (arc off strictly before motion stops).
//!
//! Bridge and cell tests run on Tokio's paused clock, so heartbeats, the
//! 300 ms watchdog, ack timeouts and gas flow times are exact and not at the
//! mercy of a loaded CI box. Shim tests use real loopback sockets.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::FutureExt;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::sync::{broadcast, watch};

use mend_cell::cell::{Cell, CellConfig, CellError, ProgramKind};
use mend_cell::events::DeviceEvent;
use mend_cell::fakes::{FakeMotion, FakeScanner};
use mend_cell::scanner::client::ShimClient;
use mend_cell::scanner::sim::{ShimFault, SimPart, SimShim, SimShimState, SimTable};
use mend_cell::torch::bridge::PtaBridge;
use mend_cell::torch::protocol;
use mend_cell::torch::sim::{BridgeFault, BridgeSim, SIM_VERSION};
use mend_cell::torch::TorchTables;
use mend_cell::{
    HardwareError, Motion, MotionState, ProgramReport, RawView, ScanRequest, Scanner,
    ScannerStatus, Torch,
};
use mend_geometry::synth::scan::{default_scene, PosedScene, ScannerModel, Surface};
use mend_geometry::synth::{standard_case, DamageCase, PartKind};

const ACK: Duration = Duration::from_millis(150);

/// Polls `cond` every 5 ms (of the test clock) for at most `limit`.
async fn wait_for(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = tokio::time::Instant::now() + limit;
    while tokio::time::Instant::now() < end {
        if cond() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    cond()
}

async fn bridge_pair() -> (PtaBridge, BridgeSim) {
    let (host, sim) = BridgeSim::duplex();
    let bridge = PtaBridge::connect(host, TorchTables::default(), ACK)
        .await
        .expect("the simulated bridge answers HELLO");
    (bridge, sim)
}

fn commands(sim: &BridgeSim) -> Vec<String> {
    sim.log()
        .into_iter()
        .filter_map(|l| {
            let f = protocol::parse(l.line.as_bytes()).ok()?;
            Some(f.words.join(" "))
        })
        .collect()
}

// ------------------------------------------------------------ bridge

/// Raw protocol against the simulator: one line out, one line back.
struct Raw {
    write: tokio::io::WriteHalf<tokio::io::DuplexStream>,
    read: BufReader<tokio::io::ReadHalf<tokio::io::DuplexStream>>,
}

impl Raw {
    async fn line(&mut self) -> String {
        let mut s = String::new();
        self.read.read_line(&mut s).await.unwrap();
        let f = protocol::parse(s.trim_end().as_bytes()).expect("bridge frames are valid");
        format!("{} {}", f.seq, f.words.join(" "))
    }

    async fn send_raw(&mut self, line: &str) -> String {
        self.write.write_all(line.as_bytes()).await.unwrap();
        self.line().await
    }

    async fn cmd(&mut self, body: &str) -> String {
        self.send_raw(&protocol::frame(body)).await
    }
}

fn raw_sim() -> (Raw, BridgeSim) {
    let (host, sim) = BridgeSim::duplex();
    let (read, write) = tokio::io::split(host);
    (
        Raw {
            write,
            read: BufReader::new(read),
        },
        sim,
    )
}

#[tokio::test(start_paused = true)]
async fn sim_bridge_refuses_arc_after_boot_and_watchdog_until_hello() {
    let (mut raw, sim) = raw_sim();
    assert_eq!(raw.line().await, "0 EVT BOOT");
    assert_eq!(raw.cmd("1 PILOT 1").await, "1 OK");
    assert!(raw.cmd("2 ARC 1").await.starts_with("2 ERR 4"));
    assert!(!sim.state().arc);
    assert_eq!(raw.cmd("3 HELLO").await, format!("3 OK {SIM_VERSION}"));
    assert_eq!(raw.cmd("4 ARC 1").await, "4 OK");
    assert!(sim.state().arc);
    // No valid line for 300 ms: everything off, reported, ARC 1 refused.
    tokio::time::sleep(Duration::from_millis(310)).await;
    assert_eq!(raw.line().await, "0 EVT WATCHDOG");
    let s = sim.state();
    assert!(!s.arc && !s.pilot && !s.powder && s.tripped);
    assert_eq!(s.watchdog_trips, 1);
    assert_eq!(raw.cmd("5 PILOT 1").await, "5 OK");
    assert!(raw.cmd("6 ARC 1").await.starts_with("6 ERR 4"));
    assert_eq!(raw.cmd("7 HELLO").await, format!("7 OK {SIM_VERSION}"));
    assert_eq!(raw.cmd("8 ARC 1").await, "8 OK");
}

#[tokio::test(start_paused = true)]
async fn sim_bridge_rejects_bad_lines_and_changes_nothing() {
    let (mut raw, sim) = raw_sim();
    raw.line().await; // BOOT
    raw.cmd("1 HELLO").await;
    let good = protocol::frame("2 SET CURRENT 10");
    let corrupted = good.replace("10", "60");
    assert!(raw.send_raw(&corrupted).await.starts_with("2 ERR 1"));
    assert!(raw.send_raw("3 PILOT 1\n").await.starts_with("3 ERR 1"));
    assert!(raw.cmd("4 FLY 1").await.starts_with("4 ERR 2"));
    assert!(raw.cmd("5 SET GAS 64").await.starts_with("5 ERR 3"));
    assert!(
        raw.cmd("6 ARC 1").await.starts_with("6 ERR 5"),
        "arc without pilot"
    );
    assert_eq!(sim.state().current_code, 0);
    assert!(!sim.state().pilot);
    assert_eq!(raw.cmd("7 SET CURRENT 10").await, "7 OK");
    assert_eq!(raw.cmd("8 STATUS").await, "8 OK 0 0 0 10 0 0");
}

#[tokio::test(start_paused = true)]
async fn heartbeat_keeps_the_simulated_bridge_armed() {
    let (bridge, sim) = bridge_pair().await;
    bridge.pilot(true).await.unwrap();
    bridge.arc(true).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = sim.state();
    assert!(s.pilot && s.arc, "{s:?}");
    assert_eq!(s.watchdog_trips, 0);
    let beats = commands(&sim).iter().filter(|c| *c == "HB").count();
    assert!((28..=32).contains(&beats), "{beats} heartbeats in 3 s");
    assert!(bridge.status().borrow().connected);
    // Sequence numbers: 1, 2, 3… in the order sent, never 0.
    let seqs: Vec<u16> = sim
        .log()
        .iter()
        .map(|l| protocol::parse(l.line.as_bytes()).unwrap().seq)
        .collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1) && seqs[0] == 1);
    // The host goes away: the bridge drops everything within 300 ms.
    drop(bridge);
    tokio::time::sleep(Duration::from_millis(320)).await;
    let s = sim.state();
    assert!(!s.pilot && !s.arc && s.tripped, "{s:?}");
}

#[tokio::test(start_paused = true)]
async fn driver_speaks_physical_units_and_checks_codes() {
    let (bridge, sim) = bridge_pair().await;
    bridge.set_current(10).await.unwrap();
    bridge.set_gas(63).await.unwrap();
    let st = bridge.status().borrow().clone();
    assert_eq!((st.current_code, st.current_a), (10, 10.0));
    assert!((st.gas_l_per_min - 6.3).abs() < 1e-9);
    assert_eq!(sim.state().current_code, 10);
    let sent = commands(&sim).len();
    assert!(matches!(
        bridge.set_current(64).await,
        Err(HardwareError::Device { .. })
    ));
    assert_eq!(
        commands(&sim)
            .iter()
            .filter(|c| c.starts_with("SET"))
            .count(),
        2,
        "an out-of-range code is never sent ({sent} lines before)"
    );
    let reported = bridge.query_status().await.unwrap();
    assert_eq!(reported.current_code, 10);
    assert_eq!(reported.gas_code, 63);
    // The bridge's refusal is an error, and the status does not change.
    let e = bridge.arc(true).await.unwrap_err();
    assert!(e.to_string().contains("pilot"), "{e}");
    assert!(!bridge.status().borrow().arc);
}

#[tokio::test(start_paused = true)]
async fn silent_bridge_times_out_and_marks_the_link() {
    let (bridge, sim) = bridge_pair().await;
    sim.set_fault(BridgeFault::Silent);
    let e = bridge.pilot(true).await.unwrap_err();
    assert_eq!(
        e,
        HardwareError::Timeout {
            device: "torch",
            timeout_ms: 150
        }
    );
    let st = bridge.status().borrow().clone();
    assert!(!st.connected);
    assert!(st.fault.unwrap().contains("did not acknowledge"));
    // Its own watchdog drops everything.
    tokio::time::sleep(Duration::from_millis(320)).await;
    assert!(sim.state().tripped);
}

#[tokio::test(start_paused = true)]
async fn garbage_and_bad_checksums_are_protocol_errors() {
    for fault in [BridgeFault::Garbage, BridgeFault::BadChecksum] {
        let (bridge, sim) = bridge_pair().await;
        sim.set_fault(fault);
        let e = bridge.powder(true).await.unwrap_err();
        assert!(
            matches!(
                e,
                HardwareError::Protocol {
                    device: "torch",
                    ..
                }
            ),
            "{fault:?}: {e:?}"
        );
        let st = bridge.status().borrow().clone();
        assert!(!st.connected);
        assert!(st.fault.unwrap().contains("garbage"));
        assert!(
            !st.powder,
            "an unconfirmed command does not change the status"
        );
        // Clean again: HELLO restores the link and clears the fault.
        sim.set_fault(BridgeFault::None);
        bridge.hello().await.unwrap();
        let st = bridge.status().borrow().clone();
        assert!(st.connected && st.fault.is_none());
    }
}

#[tokio::test(start_paused = true)]
async fn bridge_reboot_drops_outputs_and_needs_hello() {
    let (bridge, sim) = bridge_pair().await;
    bridge.pilot(true).await.unwrap();
    sim.reboot();
    let mut status = bridge.status();
    assert!(
        wait_for(Duration::from_millis(50), || status
            .borrow_and_update()
            .watchdog_tripped)
        .await
    );
    assert!(!bridge.status().borrow().pilot);
    bridge.pilot(true).await.unwrap();
    assert!(bridge
        .arc(true)
        .await
        .unwrap_err()
        .to_string()
        .contains("HELLO"));
    bridge.hello().await.unwrap();
    bridge.arc(true).await.unwrap();
    assert!(sim.state().arc);
}

#[tokio::test(start_paused = true)]
async fn driver_reopens_a_lost_link_and_needs_hello_after() {
    // Every open reaches a freshly booted bridge (an Arduino resets when
    // its USB port is opened).
    let bridges: Arc<Mutex<Vec<BridgeSim>>> = Arc::default();
    let plugged = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let open = {
        let bridges = bridges.clone();
        let plugged = plugged.clone();
        move || {
            let bridges = bridges.clone();
            let plugged = plugged.clone();
            async move {
                if !plugged.load(std::sync::atomic::Ordering::SeqCst) {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "unplugged",
                    ));
                }
                let (host, sim) = BridgeSim::duplex();
                bridges.lock().unwrap().push(sim);
                Ok(host)
            }
            .boxed()
        }
    };
    let first = open().await.unwrap();
    let bridge = PtaBridge::with_reopen(first, Box::new(open), TorchTables::default(), ACK);
    bridge.hello().await.unwrap();
    bridge.pilot(true).await.unwrap();
    bridge.arc(true).await.unwrap();
    assert!(bridge.status().borrow().arc);
    // Unplug: the link closes.
    plugged.store(false, std::sync::atomic::Ordering::SeqCst);
    bridges.lock().unwrap().clear();
    let mut status = bridge.status();
    assert!(
        wait_for(Duration::from_millis(50), || !status
            .borrow_and_update()
            .connected)
        .await
    );
    assert!(bridge
        .status()
        .borrow()
        .fault
        .as_deref()
        .unwrap()
        .contains("link closed"));
    // An unplugged bridge is unpowered or its watchdog drops the relays:
    // the status does not keep showing a burning arc nobody can reach.
    let st = bridge.status().borrow().clone();
    assert!(!st.arc && !st.pilot && !st.powder, "{st:?}");
    assert!(
        st.fault.as_deref().unwrap().contains("drops every relay"),
        "{st:?}"
    );
    assert!(bridge.pilot(true).await.is_err());
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert!(!bridge.status().borrow().connected, "nothing to reopen yet");
    // Plug back in: the driver finds it, the heartbeat gets answers again.
    plugged.store(true, std::sync::atomic::Ordering::SeqCst);
    assert!(
        wait_for(Duration::from_secs(2), || bridge
            .status()
            .borrow()
            .connected)
        .await
    );
    let st = bridge.status().borrow().clone();
    assert!(st.watchdog_tripped && st.fault.is_some(), "{st:?}");
    assert!(bridge.arc(true).await.is_err(), "no arc before HELLO");
    bridge.hello().await.unwrap();
    bridge.pilot(true).await.unwrap();
    bridge.arc(true).await.unwrap();
    assert!(bridges.lock().unwrap()[0].state().arc);
}

// ------------------------------------------------------------ scanner shim

fn small_model() -> ScannerModel {
    ScannerModel {
        columns: 320,
        rows: 240,
        ..ScannerModel::default()
    }
}

async fn shim(part: SimPart) -> (SimShim, ShimClient) {
    let state = SimShimState::new(SimTable::default(), part, small_model(), 7);
    let shim = SimShim::spawn(state).await.unwrap();
    let client = ShimClient::new(&shim.url(), Duration::from_millis(200)).unwrap();
    (shim, client)
}

const REQUEST: ScanRequest = ScanRequest {
    exposure_ms: 20.48,
    laser_power: 2000,
    timeout_ms: 300,
};

/// For each point of the frame: its residual along its ray against the
/// noiseless scene and the surface the ray meets (`None`: it meets nothing).
fn residuals(
    view: &RawView,
    scene: &mend_geometry::synth::ScanScene,
    a: f64,
    b: f64,
) -> Vec<Option<(f64, Surface)>> {
    let ply = mend_geometry::io::read_ply(&view.ply[..], None, "frame").unwrap();
    let posed = PosedScene::new(scene, a, b);
    ply.cloud
        .points
        .iter()
        .map(|p| {
            let t = p.coords.norm();
            let hit = posed.cast(&(p.coords / t), 2000.0)?;
            Some((t - hit.t, hit.surface))
        })
        .collect()
}

fn near(r: &Option<(f64, Surface)>) -> bool {
    r.is_some_and(|(r, _)| r.abs() < 1.5)
}

fn near_share(res: &[Option<(f64, Surface)>]) -> f64 {
    res.iter().filter(|r| near(r)).count() as f64 / res.len() as f64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_shim_frame_parses_and_has_the_scanner_noise() {
    let part = standard_case(PartKind::Die, DamageCase::None).unwrap();
    let scene = default_scene(part);
    let (shim, client) = shim(SimPart::new(scene.clone())).await;
    shim.state.table.set(60.0, -20.0);
    let health = client.health().await.unwrap();
    assert!(health.connected && health.phoxi_control);
    assert!(client.status().borrow().connected);
    let view = client.scan(REQUEST).await.unwrap();
    assert_eq!(view.frame_info["frame_index"], 0);
    assert_eq!(view.frame_info["alpha_deg"], 60.0);
    let ply = mend_geometry::io::read_ply(&view.ply[..], None, "frame").unwrap();
    let cloud = &ply.cloud;
    assert!(cloud.normals.is_some() && cloud.colors.is_some() && cloud.confidence.is_some());
    assert!(cloud.len() > 5_000, "{} points", cloud.len());
    let res = residuals(&view, &scene, 60.0, -20.0);
    let plate = res
        .iter()
        .flatten()
        .filter(|(_, s)| *s == Surface::Plate)
        .count();
    let res: Vec<f64> = res.iter().flatten().map(|(r, _)| *r).collect();
    assert!(plate > 100, "the fixture plate is in view ({plate} points)");
    // Depth noise along the ray: σ = 0.3 mm on the inliers…
    let inliers: Vec<f64> = res.iter().copied().filter(|r| r.abs() < 1.5).collect();
    let n = inliers.len() as f64;
    let mean = inliers.iter().sum::<f64>() / n;
    let sigma = (inliers.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!(mean.abs() < 0.02, "mean residual {mean} mm");
    assert!((0.27..0.33).contains(&sigma), "σ = {sigma} mm");
    // …and reflection outliers, displaced 2–30 mm, about 0.5 % of points.
    let outliers = res.iter().filter(|r| r.abs() > 1.9).count() as f64 / res.len() as f64;
    assert!(
        (0.001..0.02).contains(&outliers),
        "outlier share {outliers}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rescan_after_swapping_the_part_sees_the_new_part() {
    let worn = standard_case(PartKind::Die, DamageCase::None).unwrap();
    let scene = default_scene(worn);
    let part = SimPart::new(scene.clone());
    let (_shim, client) = shim(part.clone()).await;
    // The "prepared" part: a die 6 mm smaller.
    part.set_mesh(mend_geometry::synth::die(34.0).unwrap())
        .unwrap();
    let view = client.scan(REQUEST).await.unwrap();
    let against_new = residuals(&view, &part.scene(), 0.0, 0.0);
    assert!(
        near_share(&against_new) > 0.97,
        "{}",
        near_share(&against_new)
    );
    // The points on the new part's surface are off the old part's.
    let on_new_part: Vec<bool> = against_new
        .iter()
        .map(|r| near(r) && matches!(r, Some((_, Surface::Part { .. }))))
        .collect();
    assert!(on_new_part.iter().filter(|b| **b).count() > 100);
    let against_old = residuals(&view, &scene, 0.0, 0.0);
    assert_eq!(against_old.len(), against_new.len());
    let still_near = against_old
        .iter()
        .zip(&on_new_part)
        .filter(|(r, on)| **on && near(r))
        .count() as f64
        / on_new_part.iter().filter(|b| **b).count() as f64;
    assert!(
        still_near < 0.3,
        "{still_near} of the new part's points fit the old part"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shim_errors_are_typed() {
    let part = SimPart::new(default_scene(
        standard_case(PartKind::Die, DamageCase::None).unwrap(),
    ));
    let (shim, client) = shim(part).await;
    shim.state.set_fault(ShimFault::NotConnected);
    assert!(matches!(
        client.scan(REQUEST).await,
        Err(HardwareError::NotConnected {
            device: "scanner",
            ..
        })
    ));
    assert!(!client.health().await.unwrap().connected);
    assert!(!client.status().borrow().connected);
    shim.state.set_fault(ShimFault::Timeout);
    assert_eq!(
        client.scan(REQUEST).await.unwrap_err(),
        HardwareError::Timeout {
            device: "scanner",
            timeout_ms: 300
        }
    );
    shim.state.set_fault(ShimFault::PhoxiError(-3));
    let e = client.scan(REQUEST).await.unwrap_err();
    assert!(
        matches!(e, HardwareError::Device { .. }) && e.to_string().contains("-3"),
        "{e}"
    );
    // A shim that never answers: the client gives up after timeout + 2 s.
    shim.state.set_fault(ShimFault::Hang);
    let short = ScanRequest {
        timeout_ms: 100,
        ..REQUEST
    };
    assert_eq!(
        client.scan(short).await.unwrap_err(),
        HardwareError::Timeout {
            device: "scanner",
            timeout_ms: 2100
        }
    );
    // Nobody listening at all.
    drop(shim);
    let gone = ShimClient::new("http://127.0.0.1:9", Duration::from_secs(5)).unwrap();
    assert!(matches!(
        gone.scan(REQUEST).await,
        Err(HardwareError::NotConnected { .. })
    ));
}

// ------------------------------------------------------------ cell

struct Fixture {
    /// Copies bytes between the driver's link and the bridge's: abort it to
    /// pull the USB cable.
    cable: tokio::task::JoinHandle<()>,
    cell: Arc<Cell>,
    motion: Arc<FakeMotion>,
    sim: BridgeSim,
    scanner: Arc<FakeScanner>,
    events: broadcast::Receiver<DeviceEvent>,
    views: tokio::sync::mpsc::UnboundedReceiver<mend_cell::cell::CapturedView>,
}

fn config() -> CellConfig {
    let mut settings = mend_cell::config::CellSections::default();
    settings.torch.pre_flow_s = 0.5;
    settings.torch.post_flow_s = 0.8;
    settings.cell_config().unwrap()
}

async fn fixture() -> Fixture {
    let (host, mut cable_host) = tokio::io::duplex(4096);
    let (mut cable_bridge, bridge_end) = tokio::io::duplex(4096);
    let sim = BridgeSim::spawn(bridge_end);
    let cable = tokio::spawn(async move {
        let _ = tokio::io::copy_bidirectional(&mut cable_host, &mut cable_bridge).await;
    });
    let bridge = PtaBridge::connect(host, TorchTables::default(), ACK)
        .await
        .unwrap();
    let motion = FakeMotion::new();
    let (status, _) = watch::channel(ScannerStatus::default());
    let scanner = Arc::new(FakeScanner::new(status));
    let (tx, events) = broadcast::channel(64);
    let (cell, views) = Cell::new(
        motion.clone(),
        Arc::new(bridge),
        scanner.clone(),
        config(),
        tx.into(),
    );
    assert!(cell.snapshot().borrow().estop, "the cell starts latched");
    cell.reset("test").await.unwrap();
    Fixture {
        cable,
        cell: Arc::new(cell),
        motion,
        sim,
        scanner,
        events,
        views,
    }
}

/// A deposition program whose arc strikes at once and burns for a while.
fn deposition_program(moves: usize) -> String {
    let mut p = String::from("G21 G90\nM106\nM103 P20\nM102 P10\nM104\nM100\n");
    for i in 0..moves {
        p.push_str(&format!("G1 X{} F600\n", i + 1));
    }
    p.push_str("M101\nM105\nM107\nM30\n");
    p
}

type Run = tokio::task::JoinHandle<Result<ProgramReport, CellError>>;

async fn arc_burning(f: &Fixture) -> Run {
    let cell = f.cell.clone();
    let run = tokio::spawn(async move {
        cell.run_program(
            "job-1/deposit.nc",
            Some(1),
            &deposition_program(500),
            ProgramKind::Deposit,
        )
        .await
    });
    assert!(
        wait_for(Duration::from_secs(2), || f.sim.state().arc).await,
        "arc never struck"
    );
    let snap = f.cell.snapshot();
    assert!(wait_for(Duration::from_millis(200), || snap.borrow().torch.arc).await);
    let s = snap.borrow().clone();
    assert!(
        s.deposition_armed
            && s.program.as_deref() == Some("job-1/deposit.nc")
            && s.job_id == Some(1)
    );
    run
}

/// The instant the bridge received (heard or not) the first `ARC 0` after
/// the last `ARC 1`.
fn arc_off_at(sim: &BridgeSim) -> std::time::Instant {
    let log = sim.log();
    let is = |l: &mend_cell::torch::sim::ReceivedLine, words: [&str; 2]| {
        protocol::parse(l.line.as_bytes())
            .map(|f| f.words == words)
            .unwrap_or(false)
    };
    let struck = log
        .iter()
        .rposition(|l| is(l, ["ARC", "1"]))
        .expect("the arc was struck");
    log[struck..]
        .iter()
        .find(|l| is(l, ["ARC", "0"]))
        .map(|l| l.at)
        .expect("ARC 0 was sent after the arc was struck")
}

async fn next_fault(events: &mut broadcast::Receiver<DeviceEvent>) -> (String, String) {
    loop {
        match tokio::time::timeout(Duration::from_secs(5), events.recv()).await {
            Ok(Ok(DeviceEvent::Fault { device, message })) => return (device, message),
            Ok(Ok(_)) => continue,
            other => panic!("no fault event: {other:?}"),
        }
    }
}

/// After a fault: arc off strictly before motion stopped, everything off,
/// latched, the program failed.
async fn assert_safe(f: &Fixture, run: Run) {
    let abort = f.motion.first("abort").expect("motion was stopped");
    assert!(
        arc_off_at(&f.sim) < abort,
        "ARC 0 must reach the bridge before motion stops"
    );
    assert!(run.await.unwrap().is_err(), "the program fails");
    // A deaf bridge only drops the arc by its own watchdog (≤ 300 ms).
    assert!(wait_for(Duration::from_millis(400), || !f.sim.state().arc).await);
    let snap = f.cell.snapshot();
    assert!(
        wait_for(Duration::from_millis(300), || {
            let s = snap.borrow();
            s.estop && !s.deposition_armed && s.program.is_none()
        })
        .await
    );
}

#[tokio::test(start_paused = true)]
async fn estop_turns_the_arc_off_before_motion_stops() {
    let mut f = fixture().await;
    let run = arc_burning(&f).await;
    f.cell.estop("operator").await;
    loop {
        match f.events.recv().await.unwrap() {
            DeviceEvent::EStop { by } => {
                assert_eq!(by, "operator");
                break;
            }
            _ => continue,
        }
    }
    assert_safe(&f, run).await;
    let s = f.sim.state();
    assert!(!s.pilot && !s.powder && s.current_code == 0);
    // Nothing re-arms by itself: no motion, no program until a reset.
    assert!(matches!(
        f.cell.jog('X', 1.0, 100.0).await,
        Err(HardwareError::Interlock(_))
    ));
    assert!(f.cell.resume().await.is_err());
    let e = f
        .cell
        .run_program("m.nc", None, "G1 X1 F100\n", ProgramKind::Mill)
        .await
        .unwrap_err();
    assert!(e.to_string().contains("reset"), "{e}");
    f.cell.reset("operator").await.unwrap();
    f.cell
        .run_program("m.nc", None, "G1 X1 F100\n", ProgramKind::Mill)
        .await
        .unwrap();
}

#[tokio::test(start_paused = true)]
async fn controller_alarm_and_link_loss_turn_the_arc_off_before_motion_stops() {
    for link_loss in [false, true] {
        let mut f = fixture().await;
        let run = arc_burning(&f).await;
        f.motion.status.send_modify(|s| {
            if link_loss {
                s.connected = false;
                s.state = MotionState::Disconnected;
            } else {
                s.state = MotionState::Alarm;
                s.alarm = Some("following error axis 2".into());
            }
        });
        let (device, message) = next_fault(&mut f.events).await;
        assert_eq!(device, "motion");
        let expected = if link_loss {
            "lost the link"
        } else {
            "following error axis 2"
        };
        assert!(message.contains(expected), "{message}");
        assert_safe(&f, run).await;
        // No reset while the controller is in alarm or gone.
        assert!(f.cell.reset("operator").await.is_err());
    }
}

#[tokio::test(start_paused = true)]
async fn bridge_garbage_is_a_fault_and_a_safe_state() {
    let mut f = fixture().await;
    let run = arc_burning(&f).await;
    f.sim.set_fault(BridgeFault::Garbage);
    let (device, message) = next_fault(&mut f.events).await;
    assert_eq!(device, "torch");
    assert!(message.contains("garbage"), "{message}");
    assert_safe(&f, run).await;
}

#[tokio::test(start_paused = true)]
async fn silent_bridge_is_a_fault_and_its_watchdog_drops_the_arc() {
    let mut f = fixture().await;
    let run = arc_burning(&f).await;
    let silent_at = tokio::time::Instant::now();
    f.sim.set_fault(BridgeFault::Silent);
    // The bridge hears nothing: its own watchdog drops the arc in 300 ms…
    assert!(wait_for(Duration::from_millis(310), || !f.sim.state().arc).await);
    let (device, message) = next_fault(&mut f.events).await;
    assert_eq!(device, "torch");
    assert!(message.contains("did not acknowledge"), "{message}");
    assert!(message.contains("arc off not confirmed"), "{message}");
    assert_safe(&f, run).await;
    assert!(f.sim.state().watchdog_trips >= 1);
    // …and the host stops motion once the heartbeat and then ARC 0 went
    // unacknowledged (2 × 150 ms, plus up to one heartbeat period).
    let stopped = f.motion.first_on_test_clock("abort").unwrap() - silent_at;
    assert!(
        stopped <= Duration::from_millis(420),
        "motion stopped after {stopped:?}"
    );
}

/// The cell has no tool changer: `T1 M6` for the mounted cutter passes,
/// any other tool stops the program before it moves.
#[tokio::test(start_paused = true)]
async fn a_tool_change_must_name_the_mounted_cutter() {
    let f = fixture().await;
    f.cell
        .run_program("m.nc", None, "T1 M6\nG1 X1 F600\n", ProgramKind::Mill)
        .await
        .unwrap();
    let e = f
        .cell
        .run_program("m.nc", None, "T2 M6\nG1 X2 F600\n", ProgramKind::Mill)
        .await
        .unwrap_err();
    assert!(
        matches!(e, CellError::Hardware(HardwareError::Interlock(_))),
        "{e:?}"
    );
    assert!(e.to_string().contains("holds T1"), "{e}");
    assert_eq!(f.motion.status.borrow().position.x, 1.0, "T2 program moved");
}

#[tokio::test(start_paused = true)]
async fn arc_before_pilot_is_refused() {
    let mut f = fixture().await;
    let e = f
        .cell
        .run_program(
            "d.nc",
            None,
            "M106\nM100\nG1 X1 F600\n",
            ProgramKind::Deposit,
        )
        .await
        .unwrap_err();
    assert!(
        matches!(e, CellError::Hardware(HardwareError::Interlock(_))),
        "{e:?}"
    );
    assert!(e.to_string().contains("before M104"), "{e}");
    assert!(!commands(&f.sim).iter().any(|c| c == "ARC 1"));
    let (device, _) = next_fault(&mut f.events).await;
    assert_eq!(device, "cell");
}

#[tokio::test(start_paused = true)]
async fn arc_outside_a_deposition_program_is_refused() {
    let f = fixture().await;
    let e = f
        .cell
        .run_program(
            "m.nc",
            None,
            "M106\nM104\nM100\nG1 X1 F600\n",
            ProgramKind::Mill,
        )
        .await
        .unwrap_err();
    assert!(
        e.to_string().contains("outside a deposition program"),
        "{e}"
    );
    let sent = commands(&f.sim);
    assert!(
        !sent.iter().any(|c| c == "ARC 1" || c == "PILOT 1"),
        "{sent:?}"
    );
    assert!(f.motion.first("abort").is_some());
}

#[tokio::test(start_paused = true)]
async fn gas_pre_flow_and_post_flow_are_kept() {
    let f = fixture().await;
    f.cell
        .run_program(
            "d.nc",
            Some(3),
            &deposition_program(3),
            ProgramKind::Deposit,
        )
        .await
        .unwrap();
    let log = f.sim.log();
    // The last of each: the reset before the program sent ARC 0 and POWDER 0 too.
    let at = |cmd: &str| {
        log.iter()
            .rev()
            .find(|l| {
                protocol::parse(l.line.as_bytes())
                    .map(|fr| fr.words.join(" ") == cmd)
                    .unwrap_or(false)
            })
            .map(|l| l.sim_time)
            .unwrap_or_else(|| panic!("{cmd} never sent"))
    };
    let pre = at("ARC 1") - at("POWDER 1");
    let post = at("POWDER 0") - at("ARC 0");
    assert!(
        pre >= Duration::from_millis(500) && pre < Duration::from_millis(600),
        "{pre:?}"
    );
    assert!(
        post >= Duration::from_millis(800) && post < Duration::from_millis(900),
        "{post:?}"
    );
    assert!(at("PILOT 1") < at("ARC 1"));
    let s = f.sim.state();
    assert!(!s.arc && !s.pilot && !s.powder);
    assert!(
        !f.cell.snapshot().borrow().estop,
        "a clean run leaves the cell armed"
    );
    // Gas off while the arc burns is refused.
    let e = f
        .cell
        .run_program(
            "d.nc",
            None,
            "M106\nM104\nM100\nM107\n",
            ProgramKind::Deposit,
        )
        .await
        .unwrap_err();
    assert!(e.to_string().contains("while the arc burns"), "{e}");
}

#[tokio::test(start_paused = true)]
async fn scanner_timeout_and_503_are_faults_and_a_safe_state() {
    for error in [
        HardwareError::Timeout {
            device: "scanner",
            timeout_ms: 10_000,
        },
        HardwareError::NotConnected {
            device: "scanner",
            detail: "the shim has no PhoXi".into(),
        },
    ] {
        let mut f = fixture().await;
        *f.scanner.answer.lock().unwrap() = Err(error.clone());
        let e = f
            .cell
            .run_program(
                "s.nc",
                Some(2),
                "G0 A30 B-20\nM119\nG0 A60\nM119\n",
                ProgramKind::Mill,
            )
            .await
            .unwrap_err();
        assert_eq!(e, CellError::Hardware(error.clone()));
        let (device, message) = next_fault(&mut f.events).await;
        assert_eq!(device, "scanner");
        assert!(message.contains(&error.to_string()), "{message}");
        assert!(f.motion.first("abort").is_some());
        assert!(f.cell.snapshot().borrow().estop);
        assert!(f.views.try_recv().is_err(), "no view stored");
    }
}

#[tokio::test(start_paused = true)]
async fn m119_hands_the_view_over_with_the_table_angles() {
    let mut f = fixture().await;
    f.cell
        .run_program(
            "s.nc",
            Some(4),
            "G0 A30 B-20\nM119\nG0 A90\nM119\nM30\n",
            ProgramKind::Mill,
        )
        .await
        .unwrap();
    let first = f.views.try_recv().unwrap();
    let second = f.views.try_recv().unwrap();
    assert_eq!(
        (first.alpha_deg, first.beta_deg, first.line),
        (30.0, -20.0, 2)
    );
    assert_eq!(
        (second.alpha_deg, second.beta_deg, second.line),
        (90.0, -20.0, 4)
    );
    assert_eq!(first.job_id, Some(4));
    assert_eq!(first.program, "s.nc");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn m119_through_the_simulated_devices_renders_the_table_pose() {
    let scene = default_scene(standard_case(PartKind::Die, DamageCase::None).unwrap());
    let mut settings = mend_cell::config::CellSections::default();
    settings.scanner.sim_columns = 320;
    settings.scanner.sim_rows = 240;
    settings.scanner.health_interval_ms = 200;
    // A real clock on a loaded CI box: a generous ack timeout.
    settings.torch.ack_timeout_ms = 1000;
    let devices = mend_cell::runtime::start_sim_devices(&settings, scene.clone())
        .await
        .unwrap();
    let motion = FakeMotion::new();
    let _follow = devices.table.follow(motion.status());
    let (tx, _events) = broadcast::channel(64);
    let (cell, mut views) = Cell::new(
        motion.clone(),
        Arc::new(devices.torch),
        Arc::new(devices.scanner),
        settings.cell_config().unwrap(),
        tx.into(),
    );
    cell.reset("test").await.unwrap();
    cell.run_program(
        "scan.nc",
        Some(5),
        "G0 A120 B-20\nM119\n",
        ProgramKind::Mill,
    )
    .await
    .unwrap();
    let v = views.recv().await.unwrap();
    assert_eq!((v.alpha_deg, v.beta_deg), (120.0, -20.0));
    assert_eq!(v.view.frame_info["alpha_deg"], 120.0);
    let near = near_share(&residuals(&v.view, &scene, 120.0, -20.0));
    assert!(near > 0.97, "the frame is the scene at (120, -20): {near}");
    assert!(client_connected_soon(&cell).await);
    assert!(
        !devices.bridge.state().tripped,
        "greeted, and the heartbeat keeps it so"
    );
    drop(devices.shim);
}

async fn client_connected_soon(cell: &Cell) -> bool {
    let snap = cell.snapshot();
    wait_for(Duration::from_secs(2), || snap.borrow().scanner.connected).await
}

#[tokio::test(start_paused = true)]
async fn snapshot_merges_the_device_statuses_at_status_hz() {
    let f = fixture().await;
    let snap = f.cell.snapshot();
    let t0 = snap.borrow().time_ms;
    f.motion.status.send_modify(|s| {
        s.position.a = 45.0;
        s.feed_mm_per_min = 600.0;
    });
    f.cell.torch().set_current(20).await.unwrap();
    // One period of a 10 Hz publisher.
    tokio::time::sleep(Duration::from_millis(110)).await;
    let s = snap.borrow().clone();
    assert_eq!(s.motion.position.a, 45.0);
    assert_eq!(s.torch.current_code, 20);
    assert_eq!(s.torch.current_a, 20.0);
    assert!(s.torch.connected && !s.estop);
    assert_eq!(s.kind, "sim");
    assert!(s.time_ms >= t0);
}

#[tokio::test(start_paused = true)]
async fn unplugged_bridge_mid_program_is_a_fault_and_the_arc_drops() {
    let mut f = fixture().await;
    let run = arc_burning(&f).await;
    let unplugged = tokio::time::Instant::now();
    f.cable.abort();
    let (device, message) = next_fault(&mut f.events).await;
    assert_eq!(device, "torch");
    assert!(message.contains("link closed"), "{message}");
    // Motion stops at once (ARC 0 cannot be sent: the link is gone)…
    let stopped = f.motion.first_on_test_clock("abort").unwrap() - unplugged;
    assert!(stopped < Duration::from_millis(50), "{stopped:?}");
    assert!(run.await.unwrap().is_err());
    // …and the bridge, still powered, drops the arc within 300 ms.
    assert!(wait_for(Duration::from_millis(305), || !f.sim.state().arc).await);
    let dropped = tokio::time::Instant::now() - unplugged;
    assert!(
        dropped <= Duration::from_millis(305),
        "arc dropped {dropped:?} after the unplug"
    );
    assert!(f.cell.snapshot().borrow().estop);
    assert!(
        f.cell.reset("operator").await.is_err(),
        "no reset without the bridge"
    );
}

/// The daemon runs these from axum handlers and spawned job tasks.
#[tokio::test(start_paused = true)]
async fn cell_futures_are_send() {
    fn send<F: std::future::Future + Send>(_: F) {}
    let f = fixture().await;
    send(f.cell.reset("a"));
    send(f.cell.estop("a"));
    send(f.cell.run_program("p", None, "", ProgramKind::Mill));
    send(f.cell.jog('X', 1.0, 1.0));
    send(f.cell.home());
    send(f.cell.feed_hold());
    send(f.cell.resume());
}

#[tokio::test(start_paused = true)]
async fn feed_hold_puts_the_arc_out_and_resume_strikes_it_again() {
    let f = fixture().await;
    let run = arc_burning(&f).await;
    f.cell.feed_hold().await.unwrap();
    assert!(!f.sim.state().arc, "no arc on a standing torch");
    let hold = f.motion.first("feed_hold").unwrap();
    assert!(arc_off_at(&f.sim) < hold, "arc off before the hold");
    assert!(
        f.sim.state().pilot && f.sim.state().powder,
        "pilot and gas stay on"
    );
    f.cell.resume().await.unwrap();
    assert!(f.sim.state().arc);
    let strikes = commands(&f.sim).iter().filter(|c| *c == "ARC 1").count();
    assert_eq!(strikes, 2);
    f.cell.estop("test").await;
    assert!(run.await.unwrap().is_err());
}
