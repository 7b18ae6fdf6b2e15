//! `[strategy]` (config.toml): the repair strategy's tools, margin, grid and
//! table limits. Defaults are the geometry crate's `StrategyConfig` (one
//! source of truth); ranges are checked there, and its errors name the key.

use serde::{Deserialize, Serialize};

use mend_geometry::strategy::{StrategyConfig, ToolConfig};

use crate::scan_settings::TableSettings;

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct StrategySettings {
    pub mill_diameter_mm: f64,
    pub mill_flute_length_mm: f64,
    pub holder_diameter_mm: f64,
    pub nozzle_diameter_mm: f64,
    pub torch_body_half_width_mm: f64,
    pub torch_body_height_mm: f64,
    pub torch_standoff_mm: f64,
    pub min_wall_deg: f64,
    pub margin_mm: f64,
    pub grid_mm: f64,
    pub search_grid_mm: f64,
    pub search_tilt_deg: f64,
    pub pitch_min_deg: f64,
    pub pitch_max_deg: f64,
    pub max_grid_nodes: usize,
    pub max_hole_edges: usize,
}

impl Default for StrategySettings {
    fn default() -> Self {
        let c = StrategyConfig::default();
        let t = c.tool;
        StrategySettings {
            mill_diameter_mm: t.mill_diameter_mm,
            mill_flute_length_mm: t.mill_flute_length_mm,
            holder_diameter_mm: t.holder_diameter_mm,
            nozzle_diameter_mm: t.nozzle_diameter_mm,
            torch_body_half_width_mm: t.torch_body_half_width_mm,
            torch_body_height_mm: t.torch_body_height_mm,
            torch_standoff_mm: t.torch_standoff_mm,
            min_wall_deg: t.min_wall_deg,
            margin_mm: c.margin_mm,
            grid_mm: c.grid_mm,
            search_grid_mm: c.search_grid_mm,
            search_tilt_deg: c.search_tilt_deg,
            pitch_min_deg: c.pitch_min_deg,
            pitch_max_deg: c.pitch_max_deg,
            max_grid_nodes: c.max_grid_nodes,
            max_hole_edges: c.max_hole_edges,
        }
    }
}

impl StrategySettings {
    /// The geometry configuration, with the table calibration of `[table]`.
    pub fn config(&self, table: &TableSettings) -> StrategyConfig {
        StrategyConfig {
            tool: ToolConfig {
                mill_diameter_mm: self.mill_diameter_mm,
                mill_flute_length_mm: self.mill_flute_length_mm,
                holder_diameter_mm: self.holder_diameter_mm,
                nozzle_diameter_mm: self.nozzle_diameter_mm,
                torch_body_half_width_mm: self.torch_body_half_width_mm,
                torch_body_height_mm: self.torch_body_height_mm,
                torch_standoff_mm: self.torch_standoff_mm,
                min_wall_deg: self.min_wall_deg,
            },
            margin_mm: self.margin_mm,
            grid_mm: self.grid_mm,
            search_grid_mm: self.search_grid_mm,
            search_tilt_deg: self.search_tilt_deg,
            pitch_min_deg: self.pitch_min_deg,
            pitch_max_deg: self.pitch_max_deg,
            table: table.kinematics(),
            max_grid_nodes: self.max_grid_nodes,
            max_hole_edges: self.max_hole_edges,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_geometry_defaults() {
        let c = StrategySettings::default().config(&TableSettings::default());
        assert_eq!(c, StrategyConfig::default());
    }

    #[test]
    fn a_bad_value_is_reported_with_its_key() {
        let s: StrategySettings = toml::from_str("mill_diameter_mm = -4.0").expect("parses");
        let err = s.config(&TableSettings::default()).cut_shape().unwrap_err();
        assert!(
            err.to_string().contains("strategy.mill_diameter_mm"),
            "{err}"
        );
        assert!(toml::from_str::<StrategySettings>("mill_diameter = 4.0").is_err());
    }
}
