//! The tool table: per tool number, the length offset `G43 H…` applies and
//! the diameter `G41/G42 D…` compensates for (RS274/NGC v3, 3.9; LinuxCNC
//! "tool table").

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// One tool, mm.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tool {
    /// Tool length offset along Z, mm: the spindle sits this much higher to
    /// put the tool tip at the programmed Z.
    pub length_mm: f64,
    /// X offset (lathe-style tools), mm; `G43` applies it as LinuxCNC does.
    pub x_offset_mm: f64,
    /// Cutter diameter, mm (cutter radius compensation uses half of it).
    pub diameter_mm: f64,
}

/// Tools by number.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ToolTable(pub BTreeMap<u32, Tool>);

impl ToolTable {
    /// The tool numbered `number`, if the table has it.
    pub fn get(&self, number: u32) -> Option<Tool> {
        self.0.get(&number).copied()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn insert(&mut self, number: u32, tool: Tool) {
        self.0.insert(number, tool);
    }
}
