//! Motion controllers: the KFLOP and grbl drivers, their
//! simulators, and what they share — turning a parsed program into runs of
//! planned straight blocks separated by the events that must wait for the
//! motion queue to drain (device M-codes, spindle, dwell, pause, end).
//!
//! Both drivers are generic over a byte [`Transport`](super::transport::Transport)
//! opened by a connector they call again after a link loss, publish
//! [`MotionStatus`] at `motion.status_hz`, and implement [`Motion`].

pub mod grbl;
#[cfg(feature = "sim")]
pub mod grbl_sim;
pub mod kflop;
#[cfg(feature = "sim")]
pub mod kflop_sim;
pub mod plan;
pub mod settings;
#[cfg(feature = "sim")]
pub mod sim;

use std::time::Instant;

use mend_geometry::gcode::{flatten_arcs, CanonicalMove, Event, Program};

use super::{HardwareError, MotionStatus};
use plan::Block;
use settings::MotionSettings;

/// One step of a program as a controller runs it.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Straight blocks (arcs already flattened) that start and end at rest.
    Run(Vec<Block>),
    /// Anything but a move: runs after the motion before it has finished.
    Sync(Event),
}

/// A program cut into steps, plus its canonical move count.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    pub steps: Vec<Step>,
    pub moves: u64,
}

/// Cuts `program` into runs of blocks and synchronising events.
pub fn prepare(program: &Program, settings: &MotionSettings) -> Result<Prepared, HardwareError> {
    let mut steps = Vec::new();
    let mut pending: Vec<CanonicalMove> = Vec::new();
    let mut moves = 0u64;
    let flush = |pending: &mut Vec<CanonicalMove>, steps: &mut Vec<Step>| {
        if pending.is_empty() {
            return Ok(());
        }
        let flat = flatten_arcs(pending, settings.arc_tolerance_mm).map_err(|e| {
            HardwareError::Device {
                device: "motion",
                detail: format!("cannot turn arcs into segments: {e}"),
            }
        })?;
        let blocks: Vec<Block> = flat
            .iter()
            .filter_map(|m| Block::new(m.start, m.end, m.feed_mm_per_min, m.line, settings))
            .collect();
        pending.clear();
        if !blocks.is_empty() {
            steps.push(Step::Run(blocks));
        }
        Ok::<(), HardwareError>(())
    };
    for event in &program.events {
        match event {
            Event::Move(m) => {
                moves += 1;
                pending.push(*m);
            }
            // Coolant is not wired on this cell; it needs no stop.
            Event::Coolant { .. } => {}
            other => {
                flush(&mut pending, &mut steps)?;
                steps.push(Step::Sync(other.clone()));
            }
        }
    }
    flush(&mut pending, &mut steps)?;
    Ok(Prepared { steps, moves })
}

/// The program's first move must start where the machine is: a program
/// parsed for another start point would make the controller jump (KFLOP
/// segments carry their start) or cut in the wrong place.
pub(crate) fn check_start(
    device: &'static str,
    prepared: &Prepared,
    machine: &super::AxesPosition,
) -> Result<(), HardwareError> {
    let Some(first) = prepared.steps.iter().find_map(|s| match s {
        Step::Run(blocks) => blocks.first(),
        Step::Sync(_) => None,
    }) else {
        return Ok(());
    };
    let p = first.start;
    let off = (p.x - machine.x)
        .abs()
        .max((p.y - machine.y).abs())
        .max((p.z - machine.z).abs())
        .max((p.a - machine.a).abs())
        .max((p.b - machine.b).abs());
    if off > 0.01 {
        return Err(HardwareError::Device {
            device,
            detail: format!(
                "the program starts at X{:.3} Y{:.3} Z{:.3} A{:.3} B{:.3} but the machine is at \
                 X{:.3} Y{:.3} Z{:.3} A{:.3} B{:.3}: interpret it with the machine position as \
                 its start (GcodeConfig::start)",
                p.x, p.y, p.z, p.a, p.b, machine.x, machine.y, machine.z, machine.a, machine.b
            ),
        });
    }
    Ok(())
}

/// How well the streamer kept the controller fed, for `mendcell bench`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamStats {
    /// When the controller started executing the last run.
    pub exec_started: Option<Instant>,
    /// When the last line of the last run was handed to the transport.
    pub last_sent: Option<Instant>,
    /// Controller lines sent.
    pub lines_sent: u64,
    /// Times the controller's buffer ran dry mid-run (KFLOP `ExecTime` < 0).
    pub starved: u64,
}

pub(crate) fn not_connected(device: &'static str, detail: impl Into<String>) -> HardwareError {
    HardwareError::NotConnected {
        device,
        detail: detail.into(),
    }
}

/// The status a driver shows while it has no link.
pub(crate) fn disconnected(previous: &MotionStatus) -> MotionStatus {
    MotionStatus {
        connected: false,
        state: super::MotionState::Disconnected,
        position: previous.position,
        ..MotionStatus::default()
    }
}

/// A simulator started for `kind = "sim"`; keep it alive as long as the driver.
#[cfg(feature = "sim")]
pub enum SimController {
    Kflop(kflop_sim::KflopSim),
    Grbl(grbl_sim::GrblSim),
}

#[cfg(feature = "sim")]
impl SimController {
    /// Reads the simulated table angles (a, b) in degrees, live.
    pub fn table_reader(&self) -> crate::scanner::sim::TableReader {
        match self {
            SimController::Kflop(sim) => {
                let read = sim.position_reader();
                std::sync::Arc::new(move || {
                    let p = read();
                    (p.a, p.b)
                })
            }
            SimController::Grbl(sim) => {
                let read = sim.position_reader();
                std::sync::Arc::new(move || {
                    let p = read();
                    (p.a, p.b)
                })
            }
        }
    }
}

/// The motion controller config.toml describes, and its simulator when
/// `kind = "sim"`.
pub struct MotionSetup {
    pub motion: std::sync::Arc<dyn super::Motion>,
    #[cfg(feature = "sim")]
    pub sim: Option<SimController>,
}

/// Builds the motion controller from `[motion]`: a driver for the real
/// device, or a simulator on a pty (linked at `run_dir/motion-sim`) with the
/// driver opening it like a serial port. Needs a tokio runtime.
pub fn from_settings(
    settings: &MotionSettings,
    run_dir: &std::path::Path,
) -> Result<MotionSetup, HardwareError> {
    use super::transport::Endpoint;
    use settings::{Controller, MotionKind};
    let device_error = |detail: String| HardwareError::Device {
        device: "motion",
        detail,
    };
    let controller = settings.protocol();
    #[cfg(feature = "sim")]
    let mut sim = None;
    let endpoint = match settings.kind {
        MotionKind::Kflop | MotionKind::Grbl => Endpoint::parse(&settings.device, settings.baud)
            .map_err(|e| device_error(format!("motion.{e}")))?,
        #[cfg(not(feature = "sim"))]
        MotionKind::Sim => {
            let _ = run_dir;
            return Err(crate::no_simulators("motion"));
        }
        #[cfg(feature = "sim")]
        MotionKind::Sim => {
            let link = run_dir.join("motion-sim");
            let started = match controller {
                Controller::Kflop => kflop_sim::start(settings, &link).map(SimController::Kflop),
                Controller::Grbl => grbl_sim::start(settings, &link).map(SimController::Grbl),
            }
            .map_err(|e| {
                device_error(format!(
                    "cannot start the motion simulator at {}: {e}",
                    link.display()
                ))
            })?;
            sim = Some(started);
            Endpoint::Serial {
                path: link,
                baud: settings.baud,
            }
        }
    };
    let motion: std::sync::Arc<dyn super::Motion> = match controller {
        Controller::Kflop => {
            std::sync::Arc::new(kflop::Kflop::spawn(settings.clone(), endpoint.connector())?)
        }
        Controller::Grbl => {
            std::sync::Arc::new(grbl::Grbl::spawn(settings.clone(), endpoint.connector())?)
        }
    };
    Ok(MotionSetup {
        motion,
        #[cfg(feature = "sim")]
        sim,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_program_that_starts_elsewhere_is_refused_in_one_readable_sentence() {
        let program = mend_geometry::gcode::parse_program(
            "G21 G90\nG1 X10 Y0 Z0 F600\n",
            &mend_geometry::gcode::GcodeConfig::default(),
        )
        .expect("valid program");
        let prepared = prepare(&program, &MotionSettings::default()).expect("prepared");
        let machine = crate::AxesPosition {
            x: 50.0,
            ..Default::default()
        };
        let err = check_start("motion", &prepared, &machine).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("but the machine is at X50.000"), "{text}");
        assert!(!text.contains("  "), "a gap in the message: {text:?}");
        // And a program that starts where the machine is runs.
        let here = crate::AxesPosition::default();
        check_start("motion", &prepared, &here).expect("starts at the machine");
    }
}
