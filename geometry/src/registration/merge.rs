//! Merging raw views into the machine frame (thesis §3.2, DESIGN.md
//! "Frames"): `point_in_machine = posed_from_home(a,b)^-1 · machine_from_scanner
//! · point_in_scanner`, then, when asked, multi-view refinement: all views
//! are registered onto each other at once by point-to-plane ICP with the
//! first view held fixed (the thesis traced its 0.2–0.3 mm errors to
//! calibration drift; refinement absorbs a calibration that is off by a
//! fraction of a degree and millimetre).

use nalgebra::{Matrix6, Translation3, UnitQuaternion, Vector6};
use rayon::prelude::*;

use super::icp::{tukey_weight, IcpConfig};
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
    /// Refinement passes: at most `rounds × icp.max_iterations` joint steps,
    /// each pairing every view with every other and moving all of them at
    /// once; fewer when no view moves by more than the ICP tolerances.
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
    /// Per view: `posed_from_home(a, b)` (refinement only).
    posed: Vec<Isometry3>,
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
            posed: Vec::new(),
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
        self.posed
            .push(self.table.posed_from_home(view.alpha_deg, view.beta_deg));
    }

    /// Refines (when configured) and returns the merged cloud.
    pub fn finish(self) -> Merged {
        let MergeBuilder {
            machine_from_scanner,
            config,
            mut cloud,
            kinematic,
            posed,
            thin,
            view_ranges,
            ..
        } = self;
        let machine_from_view = if config.refine && kinematic.len() > 1 {
            refine(&thin, &posed, machine_from_scanner, config)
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

/// Multi-view refinement of the calibration (simultaneous registration as
/// in Neugebauer 1997 and Pulli 1999 §3, with the table's kinematics as the
/// link between the views): every view is `home_from_posed_i · D ·
/// machine_from_scanner`, and one rigid correction D of the calibration,
/// shared by all views, is found so that each thinned point of view i and
/// its nearest point of every other view j (within
/// `icp.max_correspondence_mm`, normals within 60°) agree along the
/// normal: r = n·(T_i p − T_j q), Tukey weights with the adaptive scale of
/// icp.rs, one linear least-squares step per pairing. The result keeps view
/// 0 where the kinematics put it (the whole cloud moves by one rigid offset,
/// which the alignment to the nominal absorbs).
///
/// One correction per view instead (each view registered onto the others,
/// alone or all at once) leaves the views free to slide along walls that
/// only their neighbours see: on the die seen from six yaws the weakest
/// direction of that problem is a group of views sliding sideways, held by
/// ~50 pair weights against ~10⁷ for the strongest, and scanner noise moves
/// the views along it by ~0.09 mm. The drift the thesis traced is in the
/// calibration, which all views share: six unknowns that 10⁵ pairs pin down.
fn refine(
    thin: &[PointCloud],
    posed_from_home: &[Isometry3],
    machine_from_scanner: &Isometry3,
    config: &MergeConfig,
) -> Vec<Isometry3> {
    let n = thin.len();
    let views = |d: &Isometry3| -> Vec<Isometry3> {
        posed_from_home
            .iter()
            .map(|p| p.inverse() * d * machine_from_scanner)
            .collect()
    };
    let identity = Isometry3::identity();
    if n < 2 || thin.iter().any(|c| c.normals.is_none()) {
        return views(&identity);
    }
    let indices: Vec<PointIndex> = thin.iter().map(|c| PointIndex::new(&c.points)).collect();
    // D acts in the posed frame (the calibration's own); its residuals are
    // linearised about the part's centre there, where the rotation and
    // translation columns are of similar size.
    let total: usize = thin.iter().map(PointCloud::len).sum();
    let centre = thin
        .iter()
        .flat_map(|c| c.points.iter().map(|p| (machine_from_scanner * p).coords))
        .fold(Vector3::zeros(), |a, p| a + p)
        / total.max(1) as f64;
    let to_centre = Isometry3::translation(centre.x, centre.y, centre.z);
    let icp = &config.icp;
    let pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
        .collect();
    let mut drift = identity;
    let mut scale = icp.tukey_scale_mm;
    for _ in 0..config.rounds.max(1) * icp.max_iterations.max(1) {
        let machine_from_view = views(&drift);
        let matched: Vec<Vec<Pair>> = pairs
            .par_iter()
            .map(|&(i, j)| {
                pair_up(
                    [&thin[i], &thin[j]],
                    &indices[j],
                    [&machine_from_view[i], &machine_from_view[j]],
                    [&posed_from_home[i], &posed_from_home[j]],
                    &centre,
                    icp.max_correspondence_mm,
                )
            })
            .collect();
        let mut abs: Vec<f64> = matched.iter().flatten().map(|m| m.r.abs()).collect();
        if abs.len() < 6 {
            break;
        }
        if icp.adaptive_scale {
            let mid = abs.len() / 2;
            abs.select_nth_unstable_by(mid, f64::total_cmp);
            scale = (4.685 * 1.4826 * abs[mid]).clamp(icp.min_scale_mm, icp.tukey_scale_mm);
        }
        let (mut h, g) = matched
            .par_iter()
            .flatten()
            .fold(
                || (Matrix6::zeros(), Vector6::zeros()),
                |(h, g), m| {
                    let w = tukey_weight(m.r, scale);
                    (h + w * m.j * m.j.transpose(), g - w * m.r * m.j)
                },
            )
            .reduce(
                || (Matrix6::zeros(), Vector6::zeros()),
                |a, b| (a.0 + b.0, a.1 + b.1),
            );
        // Corrections that move every view alike (about and along the yaw
        // axis, with the table always pitched the same) change no residual:
        // a little damping keeps them at zero.
        let damping = 1e-9 * h.trace().max(1e-12);
        for k in 0..6 {
            h[(k, k)] += damping;
        }
        let Some(xi) = h.cholesky().map(|c| c.solve(&g)) else {
            break;
        };
        let rotation = Vector3::new(xi[0], xi[1], xi[2]);
        let translation = Vector3::new(xi[3], xi[4], xi[5]);
        let update = Isometry3::from_parts(
            Translation3::from(translation),
            UnitQuaternion::from_scaled_axis(rotation),
        );
        drift = to_centre * update * to_centre.inverse() * drift;
        if rotation.norm() < icp.rotation_tolerance_rad
            && translation.norm() < icp.translation_tolerance_mm
        {
            break;
        }
    }
    // View 0 stays where the kinematics put it.
    let machine_from_view = views(&drift);
    let hold = views(&identity)[0] * machine_from_view[0].inverse();
    machine_from_view.iter().map(|t| hold * t).collect()
}

/// A matched pair: its residual (mm) and the residual's derivative with
/// respect to the calibration correction ξ = [ω; t] about the centre.
struct Pair {
    r: f64,
    j: Vector6<f64>,
}

/// Each point of view i (`clouds[0]`, placed by `machine_from_view[0]`)
/// with its nearest point of view j (indexed in its own frame) within
/// `max_mm` and a normal within 60°. With u = posed_from_home · x the
/// point in the calibration's frame and m = R_posed · n the normal there,
/// ∂r/∂ω = (u_p − c) × m_i − (u_q − c) × m_j and ∂r/∂t = m_i − m_j.
fn pair_up(
    clouds: [&PointCloud; 2],
    target_index: &PointIndex,
    machine_from_view: [&Isometry3; 2],
    posed_from_home: [&Isometry3; 2],
    centre: &Vector3,
    max_mm: f64,
) -> Vec<Pair> {
    let [source, target] = clouds;
    let (Some(source_normals), Some(target_normals)) =
        (source.normals.as_deref(), target.normals.as_deref())
    else {
        return Vec::new();
    };
    let target_from_source = machine_from_view[1].inverse() * machine_from_view[0];
    source
        .points
        .iter()
        .zip(source_normals)
        .filter_map(|(p, np)| {
            let (k, d) = target_index.nearest(&(target_from_source * p))?;
            let nq_local = target_normals[k];
            if d > max_mm || (target_from_source.rotation * np).dot(&nq_local) < 0.5 {
                return None;
            }
            let pm = machine_from_view[0] * p;
            let qm = machine_from_view[1] * target.points[k];
            let n = machine_from_view[1].rotation * nq_local;
            let r = (pm - qm).dot(&n);
            let (mi, mj) = (
                posed_from_home[0].rotation * n,
                posed_from_home[1].rotation * n,
            );
            let up = (posed_from_home[0] * pm).coords - centre;
            let uq = (posed_from_home[1] * qm).coords - centre;
            let w = up.cross(&mi) - uq.cross(&mj);
            let t = mi - mj;
            Some(Pair {
                r,
                j: Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z),
            })
        })
        .collect()
}
