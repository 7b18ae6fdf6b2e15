//! Merging raw views into the machine frame (thesis §3.2, DESIGN.md
//! "Frames"): `point_in_machine = posed_from_home(a,b)^-1 · machine_from_scanner
//! · point_in_scanner`, then, when asked, multi-view refinement: each view is
//! registered by point-to-plane ICP onto the union of the others, round by
//! round with the first view held fixed (the thesis traced its 0.2–0.3 mm
//! errors to calibration drift; refinement absorbs a calibration that is off
//! by a fraction of a degree and millimetre).

use rayon::prelude::*;

use super::icp::{icp_point_to_plane, IcpConfig, Target};
use crate::cloud::filter::voxel_downsample;
use crate::cloud::normals::estimate_normals;
use crate::cloud::{PointCloud, PointIndex};
use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Vector3};

/// One raw view: the scanner's cloud and the table angles it was taken at.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub alpha_deg: f64,
    pub beta_deg: f64,
    pub cloud_in_scanner: PointCloud,
}

/// Merge settings (config.toml `[merge]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MergeConfig {
    /// Refine the views against each other (multi-view ICP).
    pub refine: bool,
    /// Voxel for the refinement clouds (mm).
    pub refine_voxel_mm: f64,
    /// Refinement rounds over all views.
    pub rounds: usize,
    pub icp: IcpConfig,
}

impl Default for MergeConfig {
    fn default() -> Self {
        MergeConfig {
            refine: false,
            refine_voxel_mm: 1.0,
            rounds: 3,
            icp: IcpConfig {
                max_correspondence_mm: 3.0,
                tukey_scale_mm: 1.5,
                min_scale_mm: 0.3,
                max_iterations: 30,
                ..IcpConfig::default()
            },
        }
    }
}

/// The merged cloud and what refinement changed.
#[derive(Debug, Clone, PartialEq)]
pub struct Merged {
    /// All views in F0, table at home.
    pub cloud: PointCloud,
    /// Per view: `machine_from_view`, the transform applied (kinematics and refinement).
    pub machine_from_view: Vec<Isometry3>,
    /// Per view: how far refinement moved it (mm at 100 mm from the origin, and degrees).
    pub corrections: Vec<(f64, f64)>,
    /// Index range of each view in `cloud.points`.
    pub view_ranges: Vec<std::ops::Range<usize>>,
}

/// Merges views; see the module notes.
pub fn merge_views(
    views: &[View],
    table: &TableKinematics,
    machine_from_scanner: &Isometry3,
    config: &MergeConfig,
) -> Merged {
    let mut machine_from_view: Vec<Isometry3> = views
        .iter()
        .map(|v| table.home_from_scanner(machine_from_scanner, v.alpha_deg, v.beta_deg))
        .collect();
    let kinematic = machine_from_view.clone();

    if config.refine && views.len() > 1 {
        // Thinned copies in the scanner frame, with normals, for ICP.
        let thin: Vec<PointCloud> = views
            .par_iter()
            .map(|v| {
                let mut c = voxel_downsample(&v.cloud_in_scanner, config.refine_voxel_mm);
                if c.normals.is_none() {
                    let index = PointIndex::new(&c.points);
                    c.normals = Some(estimate_normals(&c.points, &index, 12));
                }
                c
            })
            .collect();
        for _ in 0..config.rounds {
            for i in 1..views.len() {
                let mut others = PointCloud::default();
                for (j, c) in thin.iter().enumerate() {
                    if j != i {
                        let mut moved = c.clone();
                        moved.transform(&machine_from_view[j]);
                        others.extend(&moved);
                    }
                }
                let Some(normals) = others.normals.as_deref() else {
                    continue;
                };
                let index = PointIndex::new(&others.points);
                let target = Target {
                    points: &others.points,
                    normals,
                    index: &index,
                };
                let result =
                    icp_point_to_plane(&thin[i].points, &target, machine_from_view[i], &config.icp);
                if result.inlier_fraction > 0.2 && result.rms_mm.is_finite() {
                    machine_from_view[i] = result.target_from_source;
                }
            }
        }
    }

    let corrections = machine_from_view
        .iter()
        .zip(&kinematic)
        .map(|(refined, k)| {
            let delta = refined * k.inverse();
            let probe = Vector3::new(100.0, 0.0, 0.0);
            (
                (delta * nalgebra::Point3::from(probe) - nalgebra::Point3::from(probe)).norm(),
                delta.rotation.angle().to_degrees(),
            )
        })
        .collect();

    let total: usize = views.iter().map(|v| v.cloud_in_scanner.len()).sum();
    let mut cloud = PointCloud::default();
    cloud.points.reserve(total);
    let mut view_ranges = Vec::with_capacity(views.len());
    for (v, pose) in views.iter().zip(&machine_from_view) {
        let mut c = v.cloud_in_scanner.clone();
        c.transform(pose);
        let start = cloud.points.len();
        cloud.extend(&c);
        view_ranges.push(start..cloud.points.len());
    }
    Merged {
        cloud,
        machine_from_view,
        corrections,
        view_ranges,
    }
}
