//! A structured-light scanner (Photoneo PhoXi-like) looking at the part on the
//! rotary table: a pinhole grid of rays, cast against the damaged part and the
//! fixture plate posed at table angles (a, b), with depth noise along the ray,
//! dropout at grazing incidence and reflection outliers.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use super::damage::DamagedPart;
use super::SynthError;
use crate::cloud::PointCloud;
use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3, Vector3};

/// The scanner's optics and noise. The frame Fs is the camera's: +z along
/// the optical axis, +x to the right of the image, +y down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScannerModel {
    /// Standard deviation of the depth error along each ray, mm.
    pub depth_sigma_mm: f64,
    /// Beyond this angle between the ray and the surface normal, points drop
    /// out with a probability rising linearly…
    pub grazing_dropout_start_deg: f64,
    /// …to all of them at this angle.
    pub grazing_dropout_end_deg: f64,
    /// Share of returned points that are reflection outliers.
    pub outlier_fraction: f64,
    /// Outliers are displaced along the ray by this much, mm (min, max).
    pub outlier_offset_mm: (f64, f64),
    /// Noise on the estimated normals, degrees (per component, about).
    pub normal_sigma_deg: f64,
    pub columns: usize,
    pub rows: usize,
    pub horizontal_fov_deg: f64,
    pub vertical_fov_deg: f64,
    /// Nothing beyond this is measured, mm.
    pub max_range_mm: f64,
}

impl Default for ScannerModel {
    /// A PhoXi M at half resolution (1032 × 772): its 790 × 616 mm scan area
    /// at 650 mm gives the field of view.
    fn default() -> Self {
        ScannerModel {
            depth_sigma_mm: 0.3,
            grazing_dropout_start_deg: 70.0,
            grazing_dropout_end_deg: 85.0,
            outlier_fraction: 0.005,
            outlier_offset_mm: (2.0, 30.0),
            normal_sigma_deg: 2.0,
            columns: 1032,
            rows: 772,
            horizontal_fov_deg: 2.0 * (395.0f64 / 650.0).atan().to_degrees(),
            vertical_fov_deg: 2.0 * (308.0f64 / 650.0).atan().to_degrees(),
            max_range_mm: 1200.0,
        }
    }
}

impl ScannerModel {
    /// Full 2064 × 1544 frames (3.2 M rays).
    pub fn full_frames() -> ScannerModel {
        ScannerModel {
            columns: 2064,
            rows: 1544,
            ..ScannerModel::default()
        }
    }

    /// The same optics with no noise, no outliers and no dropout, so the
    /// points lie exactly on the surfaces.
    pub fn noiseless(self) -> ScannerModel {
        ScannerModel {
            depth_sigma_mm: 0.0,
            grazing_dropout_start_deg: 90.0,
            grazing_dropout_end_deg: 90.0,
            outlier_fraction: 0.0,
            normal_sigma_deg: 0.0,
            ..self
        }
    }

    fn validate(&self) -> Result<(), SynthError> {
        let check = |ok: bool, name, value: f64, expected| {
            if ok {
                Ok(())
            } else {
                Err(SynthError::InvalidParameter {
                    name,
                    value,
                    expected,
                })
            }
        };
        let s = self;
        check(
            s.depth_sigma_mm.is_finite() && s.depth_sigma_mm >= 0.0,
            "scanner depth_sigma_mm",
            s.depth_sigma_mm,
            "a standard deviation ≥ 0 mm",
        )?;
        check(
            (0.0..=90.0).contains(&s.grazing_dropout_start_deg),
            "scanner grazing_dropout_start_deg",
            s.grazing_dropout_start_deg,
            "an angle in 0–90°",
        )?;
        check(
            (s.grazing_dropout_start_deg..=90.0).contains(&s.grazing_dropout_end_deg),
            "scanner grazing_dropout_end_deg",
            s.grazing_dropout_end_deg,
            "an angle between the dropout start and 90°",
        )?;
        check(
            (0.0..=1.0).contains(&s.outlier_fraction),
            "scanner outlier_fraction",
            s.outlier_fraction,
            "a fraction in 0–1",
        )?;
        let (lo, hi) = s.outlier_offset_mm;
        check(
            lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi,
            "scanner outlier_offset_mm",
            lo,
            "0 ≤ min ≤ max mm",
        )?;
        check(
            s.normal_sigma_deg.is_finite() && s.normal_sigma_deg >= 0.0,
            "scanner normal_sigma_deg",
            s.normal_sigma_deg,
            "an angle ≥ 0°",
        )?;
        check(
            (1..=20_000).contains(&s.columns) && (1..=20_000).contains(&s.rows),
            "scanner columns × rows",
            (s.columns * s.rows) as f64,
            "1–20000 columns and rows",
        )?;
        for (name, v) in [
            ("scanner horizontal_fov_deg", s.horizontal_fov_deg),
            ("scanner vertical_fov_deg", s.vertical_fov_deg),
        ] {
            check(v > 0.0 && v < 170.0, name, v, "a field of view in 0–170°")?;
        }
        check(
            s.max_range_mm.is_finite() && s.max_range_mm > 0.0,
            "scanner max_range_mm",
            s.max_range_mm,
            "a positive range in mm",
        )
    }

    /// The unit ray through pixel (column, row), in Fs.
    pub fn ray_direction(&self, column: usize, row: usize) -> Vector3 {
        let tx = (self.horizontal_fov_deg / 2.0).to_radians().tan();
        let ty = (self.vertical_fov_deg / 2.0).to_radians().tan();
        let u = (column as f64 + 0.5) / self.columns as f64 * 2.0 - 1.0;
        let v = (row as f64 + 0.5) / self.rows as f64 * 2.0 - 1.0;
        Vector3::new(u * tx, v * ty, 1.0).normalize()
    }
}

/// The part on the table and the scanner above it.
#[derive(Debug, Clone)]
pub struct ScanScene {
    pub part: DamagedPart,
    /// The part's pose with the table at home.
    pub machine_from_nominal: Isometry3,
    pub table: TableKinematics,
    pub machine_from_scanner: Isometry3,
    /// The fixture plate: a black square at the table's z = 0 (at home),
    /// centred on the yaw axis, moving with the table.
    pub plate_half_size_mm: f64,
    /// When set, the scanner sees this material (F0 with the table at home,
    /// as the programs left it) instead of `part`.
    pub stock: Option<std::sync::Arc<crate::stock::Stock>>,
}

/// A pose of `nominal` on the plate with the table at home: yawed by
/// `yaw_deg` about z, tilted by `tilt_deg` about x (a part on shims), centred
/// over the yaw axis shifted by `offset_xy_mm`, and lifted so its lowest
/// vertex touches the plate.
pub fn part_pose_on_plate(
    part: &DamagedPart,
    table: &TableKinematics,
    yaw_deg: f64,
    tilt_deg: f64,
    offset_xy_mm: [f64; 2],
) -> Isometry3 {
    let rotation =
        nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_deg.to_radians())
            * nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    let lowest = part
        .nominal()
        .vertices
        .iter()
        .map(|v| (rotation * v).z)
        .fold(f64::INFINITY, f64::min);
    let lowest = if lowest.is_finite() { lowest } else { 0.0 };
    let c = table.yaw_axis_point;
    let translation = Vector3::new(c.x + offset_xy_mm[0], c.y + offset_xy_mm[1], c.z - lowest);
    Isometry3::from_parts(translation.into(), rotation)
}

/// The scanner `distance_mm` from `target` (F0), on the −y side, its optical
/// axis `from_vertical_deg` off the vertical, image x along machine +x.
pub fn scanner_looking_at(target: &Point3, distance_mm: f64, from_vertical_deg: f64) -> Isometry3 {
    let e = from_vertical_deg.to_radians();
    let towards_scanner = Vector3::new(0.0, -e.sin(), e.cos());
    let z = -towards_scanner;
    let x = Vector3::x();
    let y = z.cross(&x);
    let rotation =
        nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        (target + towards_scanner * distance_mm).coords.into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The default cell: table axes at (150, 150, 0), the part yawed 20° on the
/// plate's centre, the scanner 500 mm from a point 20 mm above the table
/// centre looking down 35° from vertical; a 300 mm plate.
pub fn default_scene(part: DamagedPart) -> ScanScene {
    let table = TableKinematics::default();
    let machine_from_nominal = part_pose_on_plate(&part, &table, 20.0, 0.0, [3.0, -2.0]);
    let target = table.yaw_axis_point + Vector3::new(0.0, 0.0, 20.0);
    ScanScene {
        part,
        machine_from_nominal,
        table,
        machine_from_scanner: scanner_looking_at(&target, 500.0, 35.0),
        plate_half_size_mm: 150.0,
        stock: None,
    }
}

/// Six views, yaw 0, 60, …, 300, each with the table pitched −20° (towards
/// the scanner on the −y side), so every face but the base is seen within
/// ~55° of its normal at least once.
pub fn default_scan_plan() -> Vec<(f64, f64)> {
    (0..6).map(|i| (60.0 * i as f64, -20.0)).collect()
}

/// What a simulated point really is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PointTruth {
    /// On the part; `damaged` when on a removal-solid boundary.
    Part {
        damaged: bool,
    },
    Plate,
    /// A reflection: displaced along its ray off any surface.
    Outlier,
}

/// One simulated frame.
#[derive(Debug, Clone)]
pub struct SimView {
    pub alpha_deg: f64,
    pub beta_deg: f64,
    /// Points, normals, colours and confidence in the scanner frame Fs.
    pub cloud_in_scanner: PointCloud,
    /// One entry per point.
    pub truth: Vec<PointTruth>,
}

impl SimView {
    /// The view as the merge takes it (its angles and cloud; the ground
    /// truth stays behind).
    pub fn into_view(self) -> crate::registration::merge::View {
        crate::registration::merge::View {
            alpha_deg: self.alpha_deg,
            beta_deg: self.beta_deg,
            cloud_in_scanner: self.cloud_in_scanner,
        }
    }
}

/// Which surface a ray met.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Part { damaged: bool },
    Plate,
}

/// The noiseless hit of a scanner ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneHit {
    /// Distance from the scanner, mm.
    pub t: f64,
    pub point_in_scanner: Point3,
    /// The surface's outward normal (for the plate: the side facing the ray).
    pub normal_in_scanner: Vector3,
    pub surface: Surface,
}

/// The scene with the table at (a, b), seen from the scanner.
#[derive(Debug, Clone, Copy)]
pub struct PosedScene<'a> {
    scene: &'a ScanScene,
    pub home_from_scanner: Isometry3,
    pub nominal_from_scanner: Isometry3,
}

impl<'a> PosedScene<'a> {
    pub fn new(scene: &'a ScanScene, alpha_deg: f64, beta_deg: f64) -> PosedScene<'a> {
        // Casting in the part's and plate's own frames is cheaper than moving
        // the mesh: rays move instead.
        let home_from_scanner =
            scene
                .table
                .home_from_scanner(&scene.machine_from_scanner, alpha_deg, beta_deg);
        PosedScene {
            scene,
            home_from_scanner,
            nominal_from_scanner: scene.machine_from_nominal.inverse() * home_from_scanner,
        }
    }

    /// The first surface along the unit ray `dir_in_scanner` from the scanner.
    pub fn cast(&self, dir_in_scanner: &Vector3, max_t: f64) -> Option<SceneHit> {
        // The plate at home is the plane z = z_axis of F0.
        let o_h = Point3::from(self.home_from_scanner.translation.vector);
        let d_h = self.home_from_scanner.rotation * dir_in_scanner;
        let mut best = if let Some(stock) = &self.scene.stock {
            stock
                .cast_ray(&o_h, &d_h, max_t)
                .map(|(t, normal)| SceneHit {
                    t,
                    point_in_scanner: Point3::from(dir_in_scanner * t),
                    normal_in_scanner: self.home_from_scanner.inverse_transform_vector(&normal),
                    surface: Surface::Part { damaged: false },
                })
        } else {
            let o_n = Point3::from(self.nominal_from_scanner.translation.vector);
            let d_n = self.nominal_from_scanner.rotation * dir_in_scanner;
            let part = self.scene.part.cast_ray(&o_n, &d_n, max_t);
            part.map(|h| SceneHit {
                t: h.t,
                point_in_scanner: Point3::from(dir_in_scanner * h.t),
                normal_in_scanner: self
                    .nominal_from_scanner
                    .inverse_transform_vector(&h.normal),
                surface: Surface::Part { damaged: h.damaged },
            })
        };
        let c = self.scene.table.yaw_axis_point;
        if d_h.z != 0.0 {
            let t = (c.z - o_h.z) / d_h.z;
            let p = o_h + d_h * t;
            let half = self.scene.plate_half_size_mm;
            let on_plate = (p.x - c.x).abs() <= half && (p.y - c.y).abs() <= half;
            if t > 0.0 && t <= max_t && on_plate && best.is_none_or(|b| t < b.t) {
                let up = Vector3::z() * -d_h.z.signum();
                best = Some(SceneHit {
                    t,
                    point_in_scanner: Point3::from(dir_in_scanner * t),
                    normal_in_scanner: self.home_from_scanner.inverse_transform_vector(&up),
                    surface: Surface::Plate,
                });
            }
        }
        best
    }
}

/// Mixes a seed with a view or row number into an independent stream seed.
pub(crate) fn mix(seed: u64, k: u64) -> u64 {
    // splitmix64 finaliser
    let mut z = seed ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct SimPoint {
    point: Point3,
    normal: Vector3,
    color: [u8; 3],
    confidence: f32,
    truth: PointTruth,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

fn simulate_ray(
    scanner: &ScannerModel,
    posed: &PosedScene<'_>,
    dir: &Vector3,
    rng: &mut ChaCha8Rng,
) -> Option<SimPoint> {
    let hit = posed.cast(dir, scanner.max_range_mm)?;
    let cos_incidence = -dir.dot(&hit.normal_in_scanner);
    if cos_incidence <= 0.0 {
        return None;
    }
    let incidence_deg = cos_incidence.clamp(-1.0, 1.0).acos().to_degrees();
    let (start, end) = (
        scanner.grazing_dropout_start_deg,
        scanner.grazing_dropout_end_deg,
    );
    if incidence_deg >= end && end < 90.0 {
        return None;
    }
    if incidence_deg > start && end > start {
        let p_drop = (incidence_deg - start) / (end - start);
        if rng.random::<f64>() < p_drop {
            return None;
        }
    }
    let outlier = scanner.outlier_fraction > 0.0 && rng.random::<f64>() < scanner.outlier_fraction;
    let (t, truth) = if outlier {
        let (lo, hi) = scanner.outlier_offset_mm;
        let offset = lo + (hi - lo) * rng.random::<f64>();
        // Inter-reflections mostly lengthen the light path.
        let sign = if rng.random::<f64>() < 0.7 { 1.0 } else { -1.0 };
        (hit.t + sign * offset, PointTruth::Outlier)
    } else {
        let truth = match hit.surface {
            Surface::Part { damaged } => PointTruth::Part { damaged },
            Surface::Plate => PointTruth::Plate,
        };
        (hit.t + scanner.depth_sigma_mm * gauss(rng), truth)
    };
    let sigma_n = scanner.normal_sigma_deg.to_radians();
    let normal = if sigma_n > 0.0 {
        let noise = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sigma_n;
        (hit.normal_in_scanner + noise)
            .try_normalize(1e-12)
            .unwrap_or(hit.normal_in_scanner)
    } else {
        hit.normal_in_scanner
    };
    let (base, spread, signal) = match hit.surface {
        Surface::Part { .. } => ([230.0, 230.0, 225.0], 6.0, 1.0),
        // A black, matt plate returns little light.
        Surface::Plate => ([25.0, 25.0, 25.0], 4.0, 0.35),
    };
    let shade = gauss(rng) * spread;
    let color = base.map(|c: f64| (c + shade).round().clamp(0.0, 255.0) as u8);
    let confidence = if outlier {
        0.05 + 0.35 * rng.random::<f64>()
    } else {
        signal * (0.4 + 0.6 * cos_incidence)
    };
    Some(SimPoint {
        point: Point3::from(dir * t),
        normal,
        color,
        confidence: confidence.clamp(0.0, 1.0) as f32,
        truth,
    })
}

/// Simulates one frame with the table at (`alpha_deg`, `beta_deg`).
/// Deterministic for a given seed (each row has its own random stream).
pub fn simulate_view(
    scene: &ScanScene,
    scanner: &ScannerModel,
    alpha_deg: f64,
    beta_deg: f64,
    seed: u64,
) -> Result<SimView, SynthError> {
    scanner.validate()?;
    for (name, v) in [("table alpha_deg", alpha_deg), ("table beta_deg", beta_deg)] {
        if !v.is_finite() {
            return Err(SynthError::InvalidParameter {
                name,
                value: v,
                expected: "a finite angle in degrees",
            });
        }
    }
    if !(scene.plate_half_size_mm.is_finite() && scene.plate_half_size_mm >= 0.0) {
        return Err(SynthError::InvalidParameter {
            name: "plate_half_size_mm",
            value: scene.plate_half_size_mm,
            expected: "a half size ≥ 0 mm",
        });
    }
    let posed = PosedScene::new(scene, alpha_deg, beta_deg);
    let rows: Vec<Vec<SimPoint>> = (0..scanner.rows)
        .into_par_iter()
        .map(|row| {
            let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, row as u64));
            (0..scanner.columns)
                .filter_map(|col| {
                    let dir = scanner.ray_direction(col, row);
                    simulate_ray(scanner, &posed, &dir, &mut rng)
                })
                .collect()
        })
        .collect();
    let n: usize = rows.iter().map(Vec::len).sum();
    let mut points = Vec::with_capacity(n);
    let mut normals = Vec::with_capacity(n);
    let mut colors = Vec::with_capacity(n);
    let mut confidence = Vec::with_capacity(n);
    let mut truth = Vec::with_capacity(n);
    for p in rows.into_iter().flatten() {
        points.push(p.point);
        normals.push(p.normal);
        colors.push(p.color);
        confidence.push(p.confidence);
        truth.push(p.truth);
    }
    let cloud = PointCloud {
        points,
        normals: Some(normals),
        colors: Some(colors),
        alpha: None,
        confidence: Some(confidence),
    };
    Ok(SimView {
        alpha_deg,
        beta_deg,
        cloud_in_scanner: cloud,
        truth,
    })
}

/// Simulates every view of `plan` (table angles in degrees), each with its
/// own stream derived from `seed`.
pub fn simulate_views(
    scene: &ScanScene,
    scanner: &ScannerModel,
    plan: &[(f64, f64)],
    seed: u64,
) -> Result<Vec<SimView>, SynthError> {
    plan.iter()
        .enumerate()
        .map(|(i, &(a, b))| simulate_view(scene, scanner, a, b, mix(seed, 0x5157_0000 + i as u64)))
        .collect()
}
