//! Merging raw views into the machine frame (thesis §3.2, DESIGN.md
//! "Frames"): `point_in_machine = posed_from_home(a,b)^-1 · machine_from_scanner
//! · point_in_scanner`, then, when asked, multi-view refinement: each view is
//! registered by point-to-plane ICP onto the union of the others, round by
//! round with the first view held fixed (the thesis traced its 0.2–0.3 mm
//! errors to calibration drift; refinement absorbs a calibration that is off
//! by a fraction of a degree and millimetre).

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

/// Merges views; see the module notes. Copies every view; to merge views
/// read one at a time without holding them all, use [`MergeBuilder`].
pub fn merge_views(
    views: &[View],
    table: &TableKinematics,
    machine_from_scanner: &Isometry3,
    config: &MergeConfig,
) -> Merged {
    let mut builder = MergeBuilder::new(table, machine_from_scanner, config);
    builder.reserve(views.iter().map(|v| v.cloud_in_scanner.len()).sum());
    for v in views {
        builder.push(v.clone());
    }
    builder.finish()
}

/// Merges views one by one as they are read, so six full frames never sit
/// in memory twice (issue 3: six 3.2M-point frames within 2 GB): each view
/// is moved into F0 in place and appended, and only its thinned copy is kept
/// for refinement, whose corrections are applied to the merged points at the
/// end.
pub struct MergeBuilder<'a> {
    table: &'a TableKinematics,
    machine_from_scanner: &'a Isometry3,
    config: &'a MergeConfig,
    cloud: PointCloud,
    kinematic: Vec<Isometry3>,
    /// Thinned copies in the scanner frame, with normals (refinement only).
    thin: Vec<PointCloud>,
    view_ranges: Vec<std::ops::Range<usize>>,
}

impl<'a> MergeBuilder<'a> {
    pub fn new(
        table: &'a TableKinematics,
        machine_from_scanner: &'a Isometry3,
        config: &'a MergeConfig,
    ) -> MergeBuilder<'a> {
        MergeBuilder {
            table,
            machine_from_scanner,
            config,
            cloud: PointCloud::default(),
            kinematic: Vec::new(),
            thin: Vec::new(),
            view_ranges: Vec::new(),
        }
    }

    /// Room for `points` more points (when the total is known up front).
    pub fn reserve(&mut self, points: usize) {
        self.cloud.points.reserve(points);
    }

    /// Adds one view, taking its cloud.
    pub fn push(&mut self, view: View) {
        let pose =
            self.table
                .home_from_scanner(self.machine_from_scanner, view.alpha_deg, view.beta_deg);
        let mut cloud = view.cloud_in_scanner;
        if self.config.refine {
            let mut c = voxel_downsample(&cloud, self.config.refine_voxel_mm);
            if c.normals.is_none() {
                let index = PointIndex::new(&c.points);
                c.normals = Some(estimate_normals(&c.points, &index, 12));
            }
            self.thin.push(c);
        }
        cloud.transform(&pose);
        let start = self.cloud.points.len();
        if start == 0 {
            let reserved = self.cloud.points.capacity();
            self.cloud = cloud;
            self.cloud
                .points
                .reserve(reserved.saturating_sub(self.cloud.points.len()));
        } else {
            self.cloud.extend(&cloud);
        }
        self.view_ranges.push(start..self.cloud.points.len());
        self.kinematic.push(pose);
    }

    /// Refines (when configured) and returns the merged cloud.
    pub fn finish(self) -> Merged {
        let MergeBuilder {
            config,
            mut cloud,
            kinematic,
            thin,
            view_ranges,
            ..
        } = self;
        let machine_from_view = if config.refine && kinematic.len() > 1 {
            refine(&thin, kinematic.clone(), config)
        } else {
            kinematic.clone()
        };
        let mut corrections = Vec::with_capacity(kinematic.len());
        for ((refined, k), range) in machine_from_view.iter().zip(&kinematic).zip(&view_ranges) {
            if refined == k {
                corrections.push((0.0, 0.0));
                continue;
            }
            let delta = refined * k.inverse();
            {
                for p in &mut cloud.points[range.clone()] {
                    *p = delta * *p;
                }
                if let Some(normals) = &mut cloud.normals {
                    for n in &mut normals[range.clone()] {
                        *n = delta.rotation * *n;
                    }
                }
            }
            let probe = nalgebra::Point3::from(Vector3::new(100.0, 0.0, 0.0));
            corrections.push((
                (delta * probe - probe).norm(),
                delta.rotation.angle().to_degrees(),
            ));
        }
        Merged {
            cloud,
            machine_from_view,
            corrections,
            view_ranges,
        }
    }
}

/// Multi-view refinement: round by round, each view but the first is
/// registered by point-to-plane ICP onto the union of the others.
fn refine(
    thin: &[PointCloud],
    mut machine_from_view: Vec<Isometry3>,
    config: &MergeConfig,
) -> Vec<Isometry3> {
    for _ in 0..config.rounds {
        for i in 1..thin.len() {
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
    machine_from_view
}
