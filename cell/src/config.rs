//! The sections of config.toml the cell reads. Each is defined beside the
//! code that uses it (`[motion]` in `motion/settings.rs`, `[torch]` in
//! `torch/`, `[scanner]` in `scanner/`, `[cell]` in `cell.rs`, `[sim]` in
//! `sim_settings.rs`); the daemon's `Settings` embeds them and hands them over
//! as one [`CellSections`], with the two values the cell takes from other
//! sections.

use std::time::Duration;

use mend_geometry::gcode::GcodeConfig;
use mend_geometry::kinematics::TableKinematics;

use crate::cell::{CellConfig, CellSettings, DeviceAddresses};
use crate::motion::settings::{Controller, MotionKind, MotionSettings};
use crate::scanner::{ScannerKind, ScannerSettings};
use crate::sim_settings::SimSettings;
use crate::torch::{TorchKind, TorchSettings};

/// Everything the cell is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct CellSections {
    pub motion: MotionSettings,
    pub torch: TorchSettings,
    pub scanner: ScannerSettings,
    pub cell: CellSettings,
    pub sim: SimSettings,
    /// `[table]` as kinematics: what a real cell merges views with until a
    /// calibration is stored.
    pub table: TableKinematics,
    /// `[toolpath.mill] tool`: the cutter in the spindle. The cell has no
    /// tool changer, so an M6 must ask for this one.
    pub spindle_tool: u32,
}

impl Default for CellSections {
    fn default() -> Self {
        CellSections {
            motion: MotionSettings::default(),
            torch: TorchSettings::default(),
            scanner: ScannerSettings::default(),
            cell: CellSettings::default(),
            sim: SimSettings::default(),
            table: TableKinematics::default(),
            spindle_tool: 1,
        }
    }
}

impl CellSections {
    /// Checks `[torch]`, `[scanner]` and `[cell]` (the daemon calls it when
    /// it validates config.toml): key, value, what is expected.
    pub fn check(&self) -> Result<(), (&'static str, String, &'static str)> {
        self.torch.tables()?;
        self.scanner.check()?;
        self.cell.check()
    }

    /// Everything the cell needs besides its devices; `Err` names the bad key.
    pub fn cell_config(&self) -> Result<CellConfig, (&'static str, String, &'static str)> {
        self.check()?;
        Ok(CellConfig {
            cell: self.cell.clone(),
            tables: self.torch.tables()?,
            pre_flow: Duration::from_secs_f64(self.torch.pre_flow_s),
            post_flow: Duration::from_secs_f64(self.torch.post_flow_s),
            scan: self.scanner.request(),
            gcode: GcodeConfig::default(),
            addresses: self.addresses(),
            spindle_tool: self.spindle_tool,
        })
    }

    /// Where config.toml puts each device.
    pub fn addresses(&self) -> DeviceAddresses {
        DeviceAddresses {
            motion_in_process: self.motion.kind == MotionKind::Sim,
            motion_protocol: match self.motion.protocol() {
                Controller::Kflop => "kflop",
                Controller::Grbl => "grbl",
            }
            .to_owned(),
            motion_device: self.motion.device.clone(),
            torch_in_process: self.torch.kind == TorchKind::Sim,
            torch_device: self.torch.device.clone(),
            scanner_in_process: self.scanner.kind == ScannerKind::Sim,
            scanner_url: self.scanner.url.clone(),
            scanner_sim_world: self.scanner.sim_world,
        }
    }
}
