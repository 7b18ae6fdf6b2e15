//! `[tools]`: the cell's tool table, as config.toml gives it.

use mend_geometry::gcode::{Tool, ToolTable};
use serde::{Deserialize, Serialize};

/// `[tools]` in config.toml: the cell's tool table. `G43 H<n>` applies tool
/// n's length, `G41/G42 D<n>` its radius; a program's `G10 L1/L10/L11`
/// changes its own copy only.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToolsSettings {
    /// One entry per tool; an empty table accepts any T word.
    pub table: Vec<ToolSetting>,
}

/// One tool of `[tools] table`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ToolSetting {
    /// Tool number (T, H and D words).
    pub number: u32,
    /// Length offset, mm (the spindle sits this much higher under G43).
    #[serde(default)]
    pub length_mm: f64,
    /// Cutter diameter, mm.
    #[serde(default)]
    pub diameter_mm: f64,
    /// X offset, mm (lathe-style tools).
    #[serde(default)]
    pub x_offset_mm: f64,
}

impl ToolsSettings {
    /// The interpreter's table, or what is wrong with `[tools]`.
    pub fn tool_table(&self) -> Result<ToolTable, String> {
        let mut table = ToolTable::default();
        for t in &self.table {
            let valid = t.length_mm.is_finite()
                && t.x_offset_mm.is_finite()
                && t.diameter_mm.is_finite()
                && t.diameter_mm >= 0.0;
            if !valid {
                return Err(format!(
                    "[tools] tool {}: length_mm and x_offset_mm must be numbers and diameter_mm ≥ 0",
                    t.number
                ));
            }
            if table.get(t.number).is_some() {
                return Err(format!(
                    "[tools] lists tool {} twice; keep one entry per number",
                    t.number
                ));
            }
            table.insert(
                t.number,
                Tool {
                    length_mm: t.length_mm,
                    x_offset_mm: t.x_offset_mm,
                    diameter_mm: t.diameter_mm,
                },
            );
        }
        Ok(table)
    }
}
