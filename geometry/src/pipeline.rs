//! The scan-to-damage sequence (thesis chapter 3, §3.3–3.5) as one pure
//! function: clean → sample the nominal, and beside it the global
//! alignment → extract → fine alignment without the damage → extract
//! again. No clock: the caller times the stages through the `on_stage`
//! callback; `Stage::Sample` covers the sampling and the global alignment
//! (they run at once), `Stage::Align` is empty, `Stage::Realign` is the
//! fine alignment and the final extraction.

use crate::cloud::filter::{
    bright_enough, crop, dense_enough, largest_component, point_spacing, WorkVolume,
};
use crate::cloud::normals::estimate_normals;
use crate::cloud::sampling::{sample_uniform, sample_with_spacing};
use crate::cloud::{PointCloud, PointIndex};
use crate::damage::{self, Damage, DamageConfig};
use crate::math::Point3;
use crate::mesh::TriMesh;
use crate::registration::{self, AlignConfig, AlignError, Alignment};

/// Cleaning settings (config.toml `[clean]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CleanConfig {
    pub work_volume: WorkVolume,
    /// Points darker than this RGB norm (0–1) are the black fixture.
    pub min_rgb_norm: f64,
    /// Outlier test: at least `outlier_min_neighbours` within this radius
    /// (mm; 0 = 3× the scan spacing).
    pub outlier_radius_mm: f64,
    pub outlier_min_neighbours: usize,
    /// Flood-fill link length (mm; 0 = 2.5× the scan spacing).
    pub flood_radius_mm: f64,
    /// Neighbours for normal estimation when the scan has none.
    pub normal_neighbours: usize,
}

impl Default for CleanConfig {
    fn default() -> Self {
        CleanConfig {
            work_volume: WorkVolume {
                min_z_mm: 0.2,
                max_z_mm: 400.0,
                table_centre: Point3::new(150.0, 150.0, 0.0),
                reach_radius_mm: 200.0,
            },
            min_rgb_norm: 0.35,
            outlier_radius_mm: 0.0,
            outlier_min_neighbours: 4,
            flood_radius_mm: 0.0,
            normal_neighbours: 12,
        }
    }
}

/// Settings of the whole sequence.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RepairConfig {
    pub clean: CleanConfig,
    pub sampling: SamplingConfig,
    pub align: AlignConfig,
    pub damage: DamageConfig,
}

/// Nominal sampling (config.toml `[sampling]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplingConfig {
    /// Spacing of the nominal samples relative to the scan spacing.
    pub spacing_factor: f64,
    /// Never more samples than this.
    pub max_points: usize,
    pub seed: u64,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        SamplingConfig {
            spacing_factor: 1.0,
            max_points: 400_000,
            seed: 1,
        }
    }
}

/// The stages, in order, for progress reports and timings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Clean,
    Sample,
    Align,
    Extract,
    Realign,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Clean => "clean",
            Stage::Sample => "sample",
            Stage::Align => "align",
            Stage::Extract => "extract",
            Stage::Realign => "realign",
        }
    }
}

/// What cleaning removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanStats {
    pub input: usize,
    pub after_crop: usize,
    pub after_colour: usize,
    pub after_outliers: usize,
    pub kept: usize,
}

/// Why the sequence stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error("the scan has {points} points after {step}; check the crop box and colour threshold in config.toml ([clean])")]
    TooFewAfterCleaning { points: usize, step: &'static str },
    #[error("the nominal mesh has no area; check the STL")]
    EmptyNominal,
    #[error(transparent)]
    Align(#[from] AlignError),
    #[error(transparent)]
    Nominal(#[from] damage::NominalSurfaceError),
}

/// Keeps the flagged entries of both the cloud and its source indices.
fn keep(cloud: &PointCloud, source: &mut Vec<usize>, flags: &[bool]) -> PointCloud {
    let mut k = flags.iter();
    source.retain(|_| *k.next().unwrap_or(&false));
    cloud.filter_by(flags)
}

/// Cleans a merged scan in F0 (thesis §3.3.1) and gives it normals. Also
/// returns, for each kept point, its index in `raw`.
pub fn clean(
    raw: &PointCloud,
    config: &CleanConfig,
) -> Result<(PointCloud, Vec<usize>, CleanStats), PipelineError> {
    const MIN: usize = 200;
    let mut stats = CleanStats {
        input: raw.len(),
        ..Default::default()
    };
    let mut source: Vec<usize> = (0..raw.len()).collect();
    let cropped = keep(raw, &mut source, &crop(raw, &config.work_volume));
    stats.after_crop = cropped.len();
    if cropped.len() < MIN {
        return Err(PipelineError::TooFewAfterCleaning {
            points: cropped.len(),
            step: "cropping",
        });
    }
    let bright = keep(
        &cropped,
        &mut source,
        &bright_enough(&cropped, config.min_rgb_norm),
    );
    stats.after_colour = bright.len();
    if bright.len() < MIN {
        return Err(PipelineError::TooFewAfterCleaning {
            points: bright.len(),
            step: "the colour filter",
        });
    }
    let index = PointIndex::new(&bright.points);
    let spacing = point_spacing(&bright.points, &index).unwrap_or(0.5);
    let radius = if config.outlier_radius_mm > 0.0 {
        config.outlier_radius_mm
    } else {
        3.0 * spacing
    };
    let dense = keep(
        &bright,
        &mut source,
        &dense_enough(
            &bright.points,
            &index,
            radius,
            config.outlier_min_neighbours,
        ),
    );
    stats.after_outliers = dense.len();
    if dense.len() < MIN {
        return Err(PipelineError::TooFewAfterCleaning {
            points: dense.len(),
            step: "outlier removal",
        });
    }
    let index = PointIndex::new(&dense.points);
    let flood = if config.flood_radius_mm > 0.0 {
        config.flood_radius_mm
    } else {
        2.5 * spacing
    };
    let mut part = keep(
        &dense,
        &mut source,
        &largest_component(&dense.points, &index, flood),
    );
    stats.kept = part.len();
    if part.len() < MIN {
        return Err(PipelineError::TooFewAfterCleaning {
            points: part.len(),
            step: "the flood fill",
        });
    }
    if part.normals.is_none() {
        let index = PointIndex::new(&part.points);
        part.normals = Some(estimate_normals(
            &part.points,
            &index,
            config.normal_neighbours,
        ));
    }
    Ok((part, source, stats))
}

/// Everything the sequence produced.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanToDamage {
    pub clean_scan: PointCloud,
    /// For each clean point, its index in the raw scan.
    pub clean_source: Vec<usize>,
    pub clean_stats: CleanStats,
    /// Samples of the nominal in its own frame Fn, with normals.
    pub nominal_samples: PointCloud,
    /// The final alignment (fine ICP on every scan point, damage excluded).
    pub alignment: Alignment,
    /// The first, damage-inclusive alignment: the global search, refined on
    /// the medium-voxel scan.
    pub first_alignment: Alignment,
    pub damage: Damage,
    pub scan_spacing_mm: f64,
}

/// The damaged points of a scan, as the damage cloud artifact carries them.
#[derive(Debug, Clone)]
pub struct DamagedPoints {
    /// The damaged clean-scan points (F0, mm), with their normals and colours.
    pub cloud: PointCloud,
    /// Each point's damage region id.
    pub region: Vec<i32>,
    /// Each point's depth below the nominal, in whole micrometres (positive:
    /// material missing), integer so a PLY reader needs no float property.
    pub depth_um: Vec<i32>,
}

impl ScanToDamage {
    /// The points the extraction assigned to a damage region.
    pub fn damaged_points(&self) -> DamagedPoints {
        let damaged: Vec<usize> = (0..self.clean_scan.len())
            .filter(|&i| self.damage.region_of[i].is_some())
            .collect();
        DamagedPoints {
            cloud: self.clean_scan.select(&damaged),
            region: damaged
                .iter()
                .map(|&i| self.damage.region_of[i].map_or(-1, |r| r as i32))
                .collect(),
            depth_um: damaged
                .iter()
                .map(|&i| {
                    (-self.damage.signed_distance_mm[i] * 1000.0)
                        .round()
                        .clamp(i32::MIN as f64, i32::MAX as f64) as i32
                })
                .collect(),
        }
    }
}

/// Runs clean → (sample ‖ global alignment) → extract → fine alignment
/// without the damage → extract.
pub fn scan_to_damage(
    nominal: &TriMesh,
    raw_scan: &PointCloud,
    config: &RepairConfig,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<ScanToDamage, PipelineError> {
    on_stage(Stage::Clean);
    let (clean_scan, clean_source, clean_stats) = clean(raw_scan, &config.clean)?;
    let index = PointIndex::new(&clean_scan.points);
    let spacing = point_spacing(&clean_scan.points, &index).unwrap_or(0.5);

    on_stage(Stage::Sample);
    let area = nominal.area();
    if area.is_nan() || area <= 0.0 {
        return Err(PipelineError::EmptyNominal);
    }
    // Yuksel's elimination is one thread; the global search runs beside it
    // on uniform samples of the nominal (point-to-plane needs the surface and
    // its normals, not an even spread), one at the coarse voxel's density and
    // one at the medium voxel's.
    let guide = |voxel_mm: f64| {
        let n = (area / (0.5 * voxel_mm).powi(2)).ceil() as usize;
        sample_uniform(
            nominal,
            n.clamp(1, config.sampling.max_points.max(1)),
            config.sampling.seed,
        )
    };
    let (nominal_samples, first) = rayon::join(
        || {
            sample_with_spacing(
                nominal,
                spacing * config.sampling.spacing_factor,
                config.sampling.max_points,
                config.sampling.seed,
            )
        },
        || {
            registration::search(
                &clean_scan.points,
                &guide(config.align.coarse_voxel_mm),
                &guide(config.align.medium_voxel_mm),
                &config.align,
            )
        },
    );
    let first = first?;

    let surface = damage::NominalSurface::new(nominal)?;

    // The search above is the alignment's global part; what is left is the
    // fine pass on every point, after the damage is known (Stage::Realign).
    on_stage(Stage::Align);

    on_stage(Stage::Extract);
    let first_damage = damage::extract(
        &clean_scan,
        &surface,
        &first.machine_from_nominal,
        &nominal_samples,
        &config.damage,
    );

    // Damaged points bias ICP towards the damage; align again without them.
    on_stage(Stage::Realign);
    let keep: Vec<bool> = first_damage.region_of.iter().map(Option::is_none).collect();
    let alignment = registration::refine(
        &clean_scan.points,
        &keep,
        &nominal_samples,
        &first.machine_from_nominal,
        &config.align,
    )?;
    let damage = damage::extract(
        &clean_scan,
        &surface,
        &alignment.machine_from_nominal,
        &nominal_samples,
        &config.damage,
    );
    Ok(ScanToDamage {
        clean_scan,
        clean_source,
        clean_stats,
        nominal_samples,
        alignment,
        first_alignment: first,
        damage,
        scan_spacing_mm: spacing,
    })
}

/// The nominal's rotational symmetry (for the report's `symmetry`): when it
/// has one, an alignment's rotation is right up to it, since every
/// equivalent pose places the same surface.
pub fn nominal_symmetry(nominal: &TriMesh) -> Result<registration::Symmetry, PipelineError> {
    let surface = damage::NominalSurface::new(nominal)?;
    let samples = sample_uniform(nominal, 4000, 7);
    Ok(registration::symmetry::detect(
        nominal,
        &surface,
        &samples.points,
    ))
}
