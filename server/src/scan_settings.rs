//! Settings of the scan-to-damage steps: config.toml sections `[table]`,
//! `[merge]`, `[clean]`, `[sampling]`, `[align]` and `[damage]`. Defaults are
//! the geometry crate's (one source of truth); these types add serde and the
//! unit-suffixed names used at the boundary.

use serde::{Deserialize, Serialize};

use mend_geometry::cloud::filter::WorkVolume;
use mend_geometry::damage::DamageConfig;
use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::Point3;
use mend_geometry::pipeline::{CleanConfig, RepairConfig, SamplingConfig};
use mend_geometry::registration::merge::MergeConfig;
use mend_geometry::registration::{AlignConfig, IcpConfig};

/// `[table]`: rotary-table calibration (thesis §3.2.2), F0 at home, mm.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TableSettings {
    pub t_alpha_mm: [f64; 3],
    pub yaw_axis: [f64; 3],
    pub t_beta_mm: [f64; 3],
    pub pitch_axis: [f64; 3],
}

impl Default for TableSettings {
    fn default() -> Self {
        let k = TableKinematics::default();
        TableSettings {
            t_alpha_mm: k.yaw_axis_point.coords.into(),
            yaw_axis: k.yaw_axis_direction.into(),
            t_beta_mm: k.pitch_axis_point.coords.into(),
            pitch_axis: k.pitch_axis_direction.into(),
        }
    }
}

impl TableSettings {
    pub fn kinematics(&self) -> TableKinematics {
        TableKinematics::from_axes(
            self.t_alpha_mm,
            self.yaw_axis,
            self.t_beta_mm,
            self.pitch_axis,
        )
    }
}

/// `[merge]`: combining raw views.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MergeSettings {
    pub refine: bool,
    pub refine_voxel_mm: f64,
    pub rounds: usize,
}

impl Default for MergeSettings {
    fn default() -> Self {
        let m = MergeConfig::default();
        MergeSettings {
            refine: m.refine,
            refine_voxel_mm: m.refine_voxel_mm,
            rounds: m.rounds,
        }
    }
}

impl MergeSettings {
    pub fn config(&self) -> MergeConfig {
        MergeConfig {
            refine: self.refine,
            refine_voxel_mm: self.refine_voxel_mm,
            rounds: self.rounds,
            ..MergeConfig::default()
        }
    }
}

/// `[clean]`: cropping and filtering the merged scan.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CleanSettings {
    pub min_z_mm: f64,
    pub max_z_mm: f64,
    pub reach_radius_mm: f64,
    pub min_rgb_norm: f64,
    pub outlier_radius_mm: f64,
    pub outlier_min_neighbours: usize,
    pub flood_radius_mm: f64,
    pub normal_neighbours: usize,
}

impl Default for CleanSettings {
    fn default() -> Self {
        let c = CleanConfig::default();
        CleanSettings {
            min_z_mm: c.work_volume.min_z_mm,
            max_z_mm: c.work_volume.max_z_mm,
            reach_radius_mm: c.work_volume.reach_radius_mm,
            min_rgb_norm: c.min_rgb_norm,
            outlier_radius_mm: c.outlier_radius_mm,
            outlier_min_neighbours: c.outlier_min_neighbours,
            flood_radius_mm: c.flood_radius_mm,
            normal_neighbours: c.normal_neighbours,
        }
    }
}

/// `[sampling]`: the nominal's surface samples.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingSettings {
    pub spacing_factor: f64,
    pub max_points: usize,
    pub seed: u64,
}

impl Default for SamplingSettings {
    fn default() -> Self {
        let s = SamplingConfig::default();
        SamplingSettings {
            spacing_factor: s.spacing_factor,
            max_points: s.max_points,
            seed: s.seed,
        }
    }
}

/// `[align]`: placing the nominal on the scan.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignSettings {
    pub coarse_voxel_mm: f64,
    pub medium_voxel_mm: f64,
    pub yaw_steps: usize,
    pub max_rms_mm: f64,
    pub min_inlier_fraction: f64,
    pub max_correspondence_mm: f64,
    pub tukey_scale_mm: f64,
    pub max_iterations: usize,
}

impl Default for AlignSettings {
    fn default() -> Self {
        let a = AlignConfig::default();
        AlignSettings {
            coarse_voxel_mm: a.coarse_voxel_mm,
            medium_voxel_mm: a.medium_voxel_mm,
            yaw_steps: a.yaw_steps,
            max_rms_mm: a.max_rms_mm,
            min_inlier_fraction: a.min_inlier_fraction,
            max_correspondence_mm: a.icp.max_correspondence_mm,
            tukey_scale_mm: a.icp.tukey_scale_mm,
            max_iterations: a.icp.max_iterations,
        }
    }
}

/// `[damage]`: classification of the missing material (thesis §3.5).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DamageSettings {
    pub depth_threshold_mm: f64,
    pub logistic_width_mm: f64,
    pub probability_threshold: f64,
    pub smoothing_radius_mm: f64,
    pub normal_deviation_deg: f64,
    pub normal_seed_depth_mm: f64,
    pub grow_normal_deviation_deg: f64,
    pub grow_depth_mm: f64,
    pub min_region_points: usize,
    pub min_region_depth_mm: f64,
    pub max_distance_mm: f64,
}

impl Default for DamageSettings {
    fn default() -> Self {
        let d = DamageConfig::default();
        DamageSettings {
            depth_threshold_mm: d.depth_threshold_mm,
            logistic_width_mm: d.logistic_width_mm,
            probability_threshold: d.probability_threshold,
            smoothing_radius_mm: d.smoothing_radius_mm,
            normal_deviation_deg: d.normal_deviation_deg,
            normal_seed_depth_mm: d.normal_seed_depth_mm,
            grow_normal_deviation_deg: d.grow_normal_deviation_deg,
            grow_depth_mm: d.grow_depth_mm,
            min_region_points: d.min_region_points,
            min_region_depth_mm: d.min_region_depth_mm,
            max_distance_mm: d.max_distance_mm,
        }
    }
}

/// The geometry configuration of the whole scan-to-damage sequence.
pub fn repair_config(
    table: &TableSettings,
    clean: &CleanSettings,
    sampling: &SamplingSettings,
    align: &AlignSettings,
    damage: &DamageSettings,
) -> RepairConfig {
    RepairConfig {
        clean: CleanConfig {
            work_volume: WorkVolume {
                min_z_mm: clean.min_z_mm,
                max_z_mm: clean.max_z_mm,
                table_centre: Point3::from(table.t_alpha_mm),
                reach_radius_mm: clean.reach_radius_mm,
            },
            min_rgb_norm: clean.min_rgb_norm,
            outlier_radius_mm: clean.outlier_radius_mm,
            outlier_min_neighbours: clean.outlier_min_neighbours,
            flood_radius_mm: clean.flood_radius_mm,
            normal_neighbours: clean.normal_neighbours,
        },
        sampling: SamplingConfig {
            spacing_factor: sampling.spacing_factor,
            max_points: sampling.max_points,
            seed: sampling.seed,
        },
        align: AlignConfig {
            coarse_voxel_mm: align.coarse_voxel_mm,
            medium_voxel_mm: align.medium_voxel_mm,
            yaw_steps: align.yaw_steps,
            max_rms_mm: align.max_rms_mm,
            min_inlier_fraction: align.min_inlier_fraction,
            icp: IcpConfig {
                max_correspondence_mm: align.max_correspondence_mm,
                tukey_scale_mm: align.tukey_scale_mm,
                max_iterations: align.max_iterations,
                ..AlignConfig::default().icp
            },
        },
        damage: DamageConfig {
            depth_threshold_mm: damage.depth_threshold_mm,
            logistic_width_mm: damage.logistic_width_mm,
            probability_threshold: damage.probability_threshold,
            smoothing_radius_mm: damage.smoothing_radius_mm,
            normal_deviation_deg: damage.normal_deviation_deg,
            normal_seed_depth_mm: damage.normal_seed_depth_mm,
            grow_normal_deviation_deg: damage.grow_normal_deviation_deg,
            grow_depth_mm: damage.grow_depth_mm,
            min_region_points: damage.min_region_points,
            min_region_depth_mm: damage.min_region_depth_mm,
            max_distance_mm: damage.max_distance_mm,
        },
    }
}
