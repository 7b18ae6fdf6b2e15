//! The KFLOP and grbl drivers against their simulators over real ptys:
//! the driver opens the pty slave exactly as it opens /dev/kflop.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::future::BoxFuture;
use mend_cell::motion::settings::{Controller, MotionSettings};
use mend_cell::motion::sim::{Fault, SimStats};
use mend_cell::motion::{grbl, grbl_sim, kflop, kflop_sim};
use mend_cell::transport::Endpoint;
use mend_cell::{ActionHandler, AxesPosition, DeviceAction, HardwareError, Motion, MotionState};
use mend_geometry::gcode::{parse_program, Event, GcodeConfig, Program};

/// Tests that measure wall-clock timing run one at a time: on a loaded
/// 2-core box, twenty simulators at once starve each other's pollers.
static TIMING: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

enum Sim {
    Kflop(kflop_sim::KflopSim),
    Grbl(grbl_sim::GrblSim),
}

impl Sim {
    fn position(&self) -> AxesPosition {
        match self {
            Sim::Kflop(s) => s.position(),
            Sim::Grbl(s) => s.position(),
        }
    }
    fn stats(&self) -> SimStats {
        match self {
            Sim::Kflop(s) => s.stats(),
            Sim::Grbl(s) => s.stats(),
        }
    }
    fn buffered(&self) -> usize {
        match self {
            Sim::Kflop(s) => s.with(|m| m.buffered()),
            Sim::Grbl(s) => s.with(|m| m.buffered()),
        }
    }
    fn inject(&self, f: Fault) {
        match self {
            Sim::Kflop(s) => s.inject(f),
            Sim::Grbl(s) => s.inject(f),
        }
    }
    fn unplug(&self) {
        match self {
            Sim::Kflop(s) => s.unplug(),
            Sim::Grbl(s) => s.unplug(),
        }
    }
    fn replug(&self) {
        match self {
            Sim::Kflop(s) => s.replug(),
            Sim::Grbl(s) => s.replug(),
        }
    }
}

struct Cell {
    motion: Arc<dyn Motion>,
    sim: Arc<Sim>,
    _dir: tempfile::TempDir,
}

fn settings(time_scale: f64) -> MotionSettings {
    MotionSettings {
        time_scale,
        status_hz: 50.0,
        // CI boxes are shared: a stall is not a lost link. Link loss by a
        // closed pty is detected at once whatever this is.
        link_timeout_ms: 3000,
        ..MotionSettings::default()
    }
}

async fn start(controller: Controller, s: MotionSettings) -> Cell {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join(match controller {
        Controller::Kflop => "kflop",
        Controller::Grbl => "grbl",
    });
    let connector = Endpoint::Serial {
        path: link.clone(),
        baud: s.baud,
    }
    .connector();
    let (motion, sim): (Arc<dyn Motion>, Sim) = match controller {
        Controller::Kflop => {
            let sim = kflop_sim::start(&s, &link).expect("sim");
            (
                Arc::new(kflop::Kflop::spawn(s, connector).expect("driver")),
                Sim::Kflop(sim),
            )
        }
        Controller::Grbl => {
            let sim = grbl_sim::start(&s, &link).expect("sim");
            (
                Arc::new(grbl::Grbl::spawn(s, connector).expect("driver")),
                Sim::Grbl(sim),
            )
        }
    };
    wait_connected(&*motion, true, Duration::from_secs(5)).await;
    Cell {
        motion,
        sim: Arc::new(sim),
        _dir: dir,
    }
}

async fn wait_connected(motion: &dyn Motion, want: bool, limit: Duration) {
    let mut rx = motion.status();
    let deadline = Instant::now() + limit;
    while rx.borrow_and_update().connected != want {
        assert!(Instant::now() < deadline, "connected never became {want}");
        let _ = tokio::time::timeout(Duration::from_millis(50), rx.changed()).await;
    }
}

fn shared_gcode(name: &str) -> Option<String> {
    let path = mendcell_test_support::shared_data_subdir("gcode")?.join(name);
    match std::fs::read_to_string(&path) {
        Ok(text) => Some(text),
        Err(e) => panic!("{}: {e}", path.display()),
    }
}

/// Records each action with where the simulated machine was and how much
/// motion was still queued when it ran.
#[derive(Default)]
struct Recorder {
    sim: Mutex<Option<Arc<Sim>>>,
    seen: Mutex<Vec<(DeviceAction, AxesPosition, usize)>>,
}

impl ActionHandler for Recorder {
    fn act(&self, action: DeviceAction) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(async move {
            let sim = self.sim.lock().unwrap().clone();
            if let Some(sim) = sim {
                // Let the machine move on if it could (it must not).
                tokio::time::sleep(Duration::from_millis(20)).await;
                let p = sim.position();
                self.seen.lock().unwrap().push((action, p, sim.buffered()));
            }
            Ok(())
        })
    }
}

fn close(a: &AxesPosition, b: &mend_geometry::gcode::Position, tol: f64) -> bool {
    (a.x - b.x).abs() < tol
        && (a.y - b.y).abs() < tol
        && (a.z - b.z).abs() < tol
        && (a.a - b.a).abs() < tol
        && (a.b - b.b).abs() < tol
}

/// A time scale that runs `program` in about `wall_s` seconds.
fn scale_for(program: &Program, wall_s: f64) -> f64 {
    (program.stats(5000.0).estimated_time_s / wall_s).max(1.0)
}

async fn streams_a_shared_program(controller: Controller) {
    let Some(text) = shared_gcode("kmotion/DynoMotion.ngc") else {
        return;
    };
    let program = parse_program(&text, &GcodeConfig::default()).expect("parses");
    let moves = program.moves().count() as u64;
    let last = *program.moves().last().expect("has moves");
    // A small KFLOP buffer and a long look-ahead: segment count, not time,
    // limits the buffer, so flow control is exercised on every segment.
    let s = MotionSettings {
        kflop_buffer_segments: 32,
        kflop_lookahead_s: 30.0,
        ..settings(scale_for(&program, 1.5))
    };
    let cell = start(controller, s).await;
    let recorder = Recorder::default();
    let report = tokio::time::timeout(
        Duration::from_secs(60),
        cell.motion.run_program(&program, &recorder),
    )
    .await
    .expect("finishes")
    .expect("runs");
    assert_eq!(report.moves, moves);
    let p = cell.sim.position();
    assert!(
        close(&p, &last.end, 1e-3),
        "ended at {p:?}, program ends at {:?}",
        last.end
    );
    let stats = cell.sim.stats();
    assert!(!stats.overrun, "buffer overrun");
    assert!(stats.bad_commands.is_empty(), "{:?}", stats.bad_commands);
    // Every non-degenerate move reached the controller as at least one segment.
    let nonzero = program
        .moves()
        .filter(|m| m.start.linear_distance(&m.end) > 1e-9)
        .count() as u64;
    assert!(
        stats.executed >= nonzero,
        "{} executed < {nonzero}",
        stats.executed
    );
    // Filled to the brim, never past it.
    assert!(
        stats.max_fill <= stats.capacity && stats.max_fill + 2 >= stats.capacity,
        "max fill {} of {}",
        stats.max_fill,
        stats.capacity
    );
    assert!(report.lines_sent >= nonzero);
}

#[tokio::test]
async fn kflop_streams_a_shared_program_to_its_end() {
    streams_a_shared_program(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_streams_a_shared_program_to_its_end() {
    streams_a_shared_program(Controller::Grbl).await;
}

async fn actions_wait_for_motion(controller: Controller) {
    let Some(text) = shared_gcode("kmotion/TESTCURVEOFTERROR3DEG.NC") else {
        return;
    };
    // The program's M100 plus our own M104 / M119 between feed moves.
    let text = text.replacen("X5. F400.", "X5. F400.\nM104\nG1 X5.2\nM119 P2", 1);
    let program = parse_program(&text, &GcodeConfig::default()).expect("parses");
    // Where the machine must be for each action: the end of the move before it.
    let mut expected = Vec::new();
    let mut last = mend_geometry::gcode::Position::ZERO;
    for e in &program.events {
        match e {
            Event::Move(m) => last = m.end,
            Event::Action { code, .. } => expected.push((*code, last)),
            _ => {}
        }
    }
    assert_eq!(
        expected.iter().map(|(c, _)| *c).collect::<Vec<_>>(),
        vec![100, 104, 119]
    );
    let cell = start(controller, settings(scale_for(&program, 1.5))).await;
    let recorder = Recorder::default();
    *recorder.sim.lock().unwrap() = Some(cell.sim.clone());
    tokio::time::timeout(
        Duration::from_secs(60),
        cell.motion.run_program(&program, &recorder),
    )
    .await
    .expect("finishes")
    .expect("runs");
    let seen = recorder.seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 3);
    for ((action, at, queued), (code, want)) in seen.iter().zip(&expected) {
        assert_eq!(action.code, *code);
        assert_eq!(*queued, 0, "M{code} ran with motion still queued");
        assert!(
            close(at, want, 1e-3),
            "M{code} ran at {at:?}, its preceding move ends at {want:?}"
        );
    }
    assert_eq!(seen[2].0.p, Some(2.0));
}

#[tokio::test]
async fn kflop_device_actions_run_after_the_moves_before_them() {
    actions_wait_for_motion(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_device_actions_run_after_the_moves_before_them() {
    actions_wait_for_motion(Controller::Grbl).await;
}

/// 40 mm along X in 0.5 mm steps at 600 mm/min: 4 s of machine time.
fn long_program() -> Program {
    let mut text = String::from("G21 G90 G1 F600\n");
    for i in 1..=80 {
        text.push_str(&format!("X{:.1}\n", i as f64 * 0.5));
    }
    parse_program(&text, &GcodeConfig::default()).expect("parses")
}

async fn wait_until(limit: Duration, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !f() {
        assert!(
            Instant::now() < deadline,
            "condition not reached in {limit:?}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

async fn hold_resume_abort(controller: Controller) {
    let cell = start(controller, settings(2.0)).await;
    let program = Arc::new(long_program());
    let motion = cell.motion.clone();
    let p2 = program.clone();
    let run = tokio::spawn(async move {
        let recorder = Recorder::default();
        motion.run_program(&p2, &recorder).await
    });
    let sim = cell.sim.clone();
    wait_until(Duration::from_secs(5), || sim.position().x > 2.0).await;
    cell.motion.feed_hold().await.expect("hold");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let held = cell.sim.position().x;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        (cell.sim.position().x - held).abs() < 1e-6,
        "moved during hold"
    );
    assert!(held < 40.0);
    let mut status = cell.motion.status();
    wait_until(Duration::from_secs(1), || {
        status.borrow_and_update().state == MotionState::Hold
    })
    .await;
    cell.motion.resume().await.expect("resume");
    wait_until(Duration::from_secs(2), || sim.position().x > held + 1.0).await;
    cell.motion.abort().await.expect("abort");
    let result = tokio::time::timeout(Duration::from_secs(3), run)
        .await
        .expect("run ends")
        .expect("joins");
    assert!(matches!(result, Err(HardwareError::Aborted)), "{result:?}");
    let stopped = cell.sim.position().x;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        (cell.sim.position().x - stopped).abs() < 1e-6,
        "still moving after abort"
    );
    assert!(stopped < 40.0, "abort came after the end");
    assert_eq!(cell.sim.buffered(), 0, "buffer not flushed");
}

#[tokio::test]
async fn kflop_feed_hold_resume_and_abort() {
    hold_resume_abort(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_feed_hold_resume_and_abort() {
    hold_resume_abort(Controller::Grbl).await;
}

async fn unplug_mid_program(controller: Controller) {
    let _serial = TIMING.lock().await;
    let cell = start(controller, settings(2.0)).await;
    let program = Arc::new(long_program());
    let motion = cell.motion.clone();
    let p2 = program.clone();
    let run = tokio::spawn(async move {
        let recorder = Recorder::default();
        let r = motion.run_program(&p2, &recorder).await;
        (r, Instant::now())
    });
    let sim = cell.sim.clone();
    wait_until(Duration::from_secs(5), || sim.position().x > 1.0).await;
    let pulled = Instant::now();
    cell.sim.unplug();
    let (result, ended) = tokio::time::timeout(Duration::from_secs(2), run)
        .await
        .expect("run ends")
        .expect("joins");
    assert!(
        matches!(result, Err(HardwareError::NotConnected { .. })),
        "{result:?}"
    );
    let took = ended.duration_since(pulled);
    assert!(took < Duration::from_millis(300), "took {took:?}");
    assert!(!cell.motion.status().borrow().connected);
    cell.sim.replug();
    wait_connected(&*cell.motion, true, Duration::from_secs(3)).await;
    // And it works again: position may be lost (grbl: ALARM:3, reset in
    // motion), so the operator homes first.
    cell.motion.home().await.expect("home after reconnect");
    cell.motion
        .jog('Y', 1.0, 600.0)
        .await
        .expect("jog after reconnect");
    assert!((cell.sim.position().y - 1.0).abs() < 1e-3);
}

#[tokio::test]
async fn kflop_unplugged_link_fails_the_program_within_300ms_and_reconnects() {
    unplug_mid_program(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_unplugged_link_fails_the_program_within_300ms_and_reconnects() {
    unplug_mid_program(Controller::Grbl).await;
}

async fn fault_mid_program(controller: Controller, fault: Fault) -> HardwareError {
    fault_mid_program_on(controller, fault).await.1
}

async fn fault_mid_program_on(controller: Controller, fault: Fault) -> (Cell, HardwareError) {
    let cell = start(controller, settings(2.0)).await;
    let program = Arc::new(long_program());
    let motion = cell.motion.clone();
    let p2 = program.clone();
    let run = tokio::spawn(async move {
        let recorder = Recorder::default();
        motion.run_program(&p2, &recorder).await
    });
    let sim = cell.sim.clone();
    wait_until(Duration::from_secs(5), || sim.position().x > 1.0).await;
    cell.sim.inject(fault);
    let result = tokio::time::timeout(Duration::from_secs(8), run)
        .await
        .expect("run ends")
        .expect("joins");
    (cell, result.expect_err("the fault fails the program"))
}

/// After an alarm the machine refuses programs until it is homed.
async fn alarm_then_home(controller: Controller) -> HardwareError {
    let (cell, e) = fault_mid_program_on(controller, Fault::Alarm).await;
    let mut status = cell.motion.status();
    wait_until(Duration::from_secs(1), || {
        status.borrow_and_update().state == MotionState::Alarm
    })
    .await;
    let refused = cell
        .motion
        .run_program(&long_program(), &Recorder::default())
        .await;
    assert!(
        matches!(refused, Err(HardwareError::Alarm(_))),
        "{refused:?}"
    );
    cell.motion.home().await.expect("homing clears the alarm");
    wait_until(Duration::from_secs(1), || {
        status.borrow_and_update().state == MotionState::Idle
    })
    .await;
    cell.motion
        .run_program(&long_program(), &Recorder::default())
        .await
        .expect("runs after homing");
    e
}

#[tokio::test]
async fn kflop_alarm_fails_the_program() {
    let e = alarm_then_home(Controller::Kflop).await;
    assert!(matches!(e, HardwareError::Alarm(_)), "{e:?}");
}

#[tokio::test]
async fn grbl_alarm_fails_the_program() {
    let e = alarm_then_home(Controller::Grbl).await;
    assert!(
        matches!(&e, HardwareError::Alarm(t) if t.contains("ALARM:1")),
        "{e:?}"
    );
}

#[tokio::test]
async fn kflop_silent_controller_is_a_lost_link() {
    let e = fault_mid_program(Controller::Kflop, Fault::Silent(true)).await;
    assert!(matches!(e, HardwareError::NotConnected { .. }), "{e:?}");
}

#[tokio::test]
async fn grbl_silent_controller_is_a_lost_link() {
    let e = fault_mid_program(Controller::Grbl, Fault::Silent(true)).await;
    assert!(matches!(e, HardwareError::NotConnected { .. }), "{e:?}");
}

#[tokio::test]
async fn kflop_garbage_reply_is_a_protocol_error() {
    let e = fault_mid_program(Controller::Kflop, Fault::Garbage).await;
    assert!(matches!(e, HardwareError::Protocol { .. }), "{e:?}");
}

#[tokio::test]
async fn grbl_garbage_status_is_a_protocol_error() {
    let e = fault_mid_program(Controller::Grbl, Fault::Garbage).await;
    assert!(matches!(e, HardwareError::Protocol { .. }), "{e:?}");
}

async fn jog_and_home(controller: Controller) {
    let cell = start(controller, settings(5.0)).await;
    cell.motion.jog('X', 5.0, 1200.0).await.expect("jog");
    cell.motion.jog('A', -30.0, 1800.0).await.expect("jog A");
    let p = cell.sim.position();
    assert!(
        (p.x - 5.0).abs() < 1e-3 && (p.a + 30.0).abs() < 1e-2,
        "{p:?}"
    );
    let mut status = cell.motion.status();
    wait_until(Duration::from_secs(1), || {
        let s = status.borrow_and_update();
        (s.position.x - 5.0).abs() < 1e-3 && s.state == MotionState::Idle
    })
    .await;
    assert!(cell.motion.jog('Q', 1.0, 100.0).await.is_err());
    cell.motion.home().await.expect("home");
    let p = cell.sim.position();
    assert!(p.x.abs() < 1e-3 && p.a.abs() < 1e-2, "{p:?}");
}

#[tokio::test]
async fn kflop_jog_and_home() {
    jog_and_home(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_jog_and_home() {
    jog_and_home(Controller::Grbl).await;
}

async fn refuses_a_program_that_starts_elsewhere(controller: Controller) {
    let cell = start(controller, settings(5.0)).await;
    cell.motion.jog('X', 3.0, 1200.0).await.expect("jog");
    // Let a status report show the new position (grbl reports by polling).
    tokio::time::sleep(Duration::from_millis(100)).await;
    let program = long_program(); // interpreted from X0
    let e = cell
        .motion
        .run_program(&program, &Recorder::default())
        .await
        .expect_err("refused");
    assert!(e.to_string().contains("GcodeConfig::start"), "{e}");
    assert!((cell.sim.position().x - 3.0).abs() < 1e-3, "it moved");
    let from_here = parse_program(
        "G21 G90 G1 F600 X4\n",
        &GcodeConfig {
            start: mend_geometry::gcode::Position::new(3.0, 0.0, 0.0, 0.0, 0.0),
            ..GcodeConfig::default()
        },
    )
    .expect("parses");
    cell.motion
        .run_program(&from_here, &Recorder::default())
        .await
        .expect("runs from where the machine is");
    assert!((cell.sim.position().x - 4.0).abs() < 1e-3);
}

#[tokio::test]
async fn kflop_refuses_a_program_that_starts_elsewhere() {
    refuses_a_program_that_starts_elsewhere(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_refuses_a_program_that_starts_elsewhere() {
    refuses_a_program_that_starts_elsewhere(Controller::Grbl).await;
}

async fn publishes_status_at_10hz(controller: Controller) {
    let _serial = TIMING.lock().await;
    // Polled at 20 Hz so that >= 10 updates a second still holds on a
    // loaded CI box (the shipped default is 10 Hz).
    let mut s = settings(1.0);
    s.status_hz = 20.0;
    let cell = start(controller, s).await;
    let mut rx = cell.motion.status();
    let program = Arc::new(long_program());
    let motion = cell.motion.clone();
    let run = tokio::spawn(async move {
        let recorder = Recorder::default();
        motion.run_program(&program, &recorder).await
    });
    // Count position updates over one second of motion.
    let t0 = Instant::now();
    let mut updates = 0;
    let mut last = rx.borrow_and_update().position;
    let mut lines = Vec::new();
    while t0.elapsed() < Duration::from_millis(1000) {
        if tokio::time::timeout(Duration::from_millis(200), rx.changed())
            .await
            .is_ok()
        {
            let s = rx.borrow_and_update().clone();
            if s.position != last {
                updates += 1;
                last = s.position;
            }
            lines.extend(s.program_line);
        }
    }
    cell.motion.abort().await.expect("abort");
    let _ = run.await;
    assert!(updates >= 10, "{updates} position updates in 1 s");
    assert!(lines.iter().any(|l| *l > 1), "no program line published");
}

#[tokio::test]
async fn kflop_publishes_status_at_10hz() {
    publishes_status_at_10hz(Controller::Kflop).await;
}

#[tokio::test]
async fn grbl_publishes_status_at_10hz() {
    publishes_status_at_10hz(Controller::Grbl).await;
}

#[tokio::test]
async fn the_default_settings_give_a_simulated_kflop_that_moves() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = MotionSettings {
        time_scale: 5.0,
        link_timeout_ms: 3000,
        ..MotionSettings::default()
    };
    let setup = mend_cell::motion::from_settings(&s, dir.path()).expect("setup");
    assert!(matches!(
        setup.sim,
        Some(mend_cell::motion::SimController::Kflop(_))
    ));
    wait_connected(&*setup.motion, true, Duration::from_secs(5)).await;
    setup.motion.jog('Z', -2.0, 600.0).await.expect("jog");
    let Some(mend_cell::motion::SimController::Kflop(sim)) = &setup.sim else {
        unreachable!()
    };
    assert!((sim.position().z + 2.0).abs() < 1e-3);
    let bad = MotionSettings {
        kind: mend_cell::motion::settings::MotionKind::Kflop,
        device: "tcp:nohost".to_owned(),
        ..MotionSettings::default()
    };
    let e = mend_cell::motion::from_settings(&bad, dir.path())
        .err()
        .expect("bad device refused");
    assert!(e.to_string().contains("tcp:HOST:PORT"), "{e}");
}
