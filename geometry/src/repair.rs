//! The repair pipeline, once: scan → alignment → damage (`pipeline`,
//! thesis §3.3–3.5) → strategy (the cut, the prepared part and the deposit,
//! §3.6–3.8) → programs → proof on the digital twin (`toolpath`). The
//! command line (`mendcell repair`) runs [`repair`] on one scan; the daemon
//! runs the same stages as separate job steps from stored artifacts, and
//! its prepare step is [`prepare`].
//!
//! A plan whose own checks fail (a damaged point the cut does not reach,
//! deposit shadowed along its access axis, an undercut or a wall steeper
//! than the torch allows, a volume balance off by more than 0.01 %, a mesh
//! that is not closed) is refused here with the reason, before any program
//! exists: programs for a cut that does not remove the damage are no
//! programs at all.

use crate::cloud::PointCloud;
use crate::math::Isometry3;
use crate::mesh::TriMesh;
use crate::pipeline::{self, PipelineError, ScanToDamage};
use crate::strategy::{
    self, PlanChecks, RegionInput, RegionPlan, RepairPlan, StrategyConfig, StrategyError,
};
use crate::toolpath::{self, ToolpathConfig, ToolpathError, ToolpathOutput, ToolpathRegion};

/// Everything the pipeline is configured with.
#[derive(Debug, Clone)]
pub struct Config {
    /// Clean, sample, align and extract (config.toml `[clean]`,
    /// `[sampling]`, `[align]`, `[damage]`).
    pub scan: pipeline::RepairConfig,
    /// The cut (`[strategy]`, with the table).
    pub strategy: StrategyConfig,
    /// The programs and the twin (`[toolpath]`, `[post]`, the table).
    pub toolpath: ToolpathConfig,
}

/// The stages after scan-to-damage, for progress reports and timings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrepareStage {
    Strategy,
    Toolpaths,
}

impl PrepareStage {
    /// The key in report.json's `timings_ms`.
    pub fn name(self) -> &'static str {
        match self {
            PrepareStage::Strategy => "strategy",
            PrepareStage::Toolpaths => "toolpaths",
        }
    }
}

/// Why the pipeline stopped.
#[derive(Debug, thiserror::Error)]
pub enum RepairError {
    #[error(transparent)]
    ScanToDamage(#[from] PipelineError),
    #[error("the extraction found no damage; there is nothing to repair")]
    NoDamage,
    #[error(transparent)]
    Strategy(#[from] StrategyError),
    /// The plan exists but its own checks fail; no program was made.
    #[error("the repair plan fails its checks, so no program was made: {reason}; see report.json strategy.checks, and change [strategy] or the part's clamping")]
    PlanRefused {
        reason: String,
        /// The refused plan, for the report.
        plan: Box<RepairPlan>,
    },
    #[error(transparent)]
    Toolpath(#[from] ToolpathError),
}

/// The cut and its programs.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub plan: RepairPlan,
    pub toolpaths: ToolpathOutput,
}

/// A whole repair from one scan.
#[derive(Debug, Clone)]
pub struct Repair {
    pub damage: ScanToDamage,
    pub prepared: Prepared,
}

/// `nominal` (its CAD frame Fn) moved into the machine frame F0.
pub fn nominal_in_machine(nominal: &TriMesh, machine_from_nominal: &Isometry3) -> TriMesh {
    TriMesh {
        vertices: nominal
            .vertices
            .iter()
            .map(|p| machine_from_nominal * p)
            .collect(),
        triangles: nominal.triangles.clone(),
    }
}

/// What each failed check says, in words; `None` when the plan passes.
pub fn refusal(checks: &PlanChecks, regions: &[RegionPlan]) -> Option<String> {
    if checks.all_ok {
        return None;
    }
    let mut reasons = Vec::new();
    for r in regions.iter().filter(|r| !r.checks.ok) {
        let c = &r.checks;
        if c.points_in_envelope < c.points {
            reasons.push(format!(
                "region {}: the cut reaches {} of its {} damaged points",
                r.id, c.points_in_envelope, c.points
            ));
        }
        if c.shadowed > 0 {
            reasons.push(format!(
                "region {}: {} of {} deposit points are shadowed along the access axis",
                r.id, c.shadowed, c.reach_samples
            ));
        }
        if c.undercut_faces > 0 {
            reasons.push(format!(
                "region {}: {} cut faces are undercuts",
                r.id, c.undercut_faces
            ));
        }
        if c.min_wall_deg < c.required_wall_deg - 1e-6 {
            reasons.push(format!(
                "region {}: a wall at {:.1}° from the tool axis, the torch needs {:.1}°",
                r.id, c.min_wall_deg, c.required_wall_deg
            ));
        }
        if !c.deposit_watertight {
            reasons.push(format!("region {}: its deposit is not a closed mesh", r.id));
        }
    }
    if !checks.volume_ok {
        reasons.push(format!(
            "volume balance off by {:.4} % (at most 0.01 %)",
            checks.volume_balance_error * 100.0
        ));
    }
    if !checks.prepared_watertight {
        reasons.push("the prepared part is not a closed mesh".into());
    }
    if !checks.deposit_watertight {
        reasons.push("the deposit is not a closed mesh".into());
    }
    if reasons.is_empty() {
        reasons.push("a region check failed".into());
    }
    Some(reasons.join("; "))
}

/// The toolpath regions of a plan: each cut's table pose, access axis and
/// deposit.
pub fn toolpath_regions(plan: &RepairPlan) -> Vec<ToolpathRegion> {
    plan.regions
        .iter()
        .map(|r| ToolpathRegion {
            id: r.id,
            a_deg: r.a_deg,
            b_deg: r.b_deg,
            access_axis: r.access_axis,
            deposit: r.deposit.clone(),
        })
        .collect()
}

/// Strategy → checks → programs → twin, for damage already found:
/// `nominal_in_machine` in F0, the damage `regions` and the cleaned scan
/// (the stock the twin mills) in F0.
pub fn prepare(
    nominal_in_machine: &TriMesh,
    regions: &[RegionInput],
    clean_scan: &PointCloud,
    strategy_config: &StrategyConfig,
    toolpath_config: &ToolpathConfig,
    on_stage: &mut dyn FnMut(PrepareStage),
) -> Result<Prepared, RepairError> {
    if regions.is_empty() {
        return Err(RepairError::NoDamage);
    }
    on_stage(PrepareStage::Strategy);
    let plan = strategy::plan(nominal_in_machine, regions, strategy_config)?;
    if let Some(reason) = refusal(&plan.checks, &plan.regions) {
        return Err(RepairError::PlanRefused {
            reason,
            plan: Box::new(plan),
        });
    }
    on_stage(PrepareStage::Toolpaths);
    let toolpaths = toolpath::plan_and_verify(
        &plan.prepared,
        &toolpath_regions(&plan),
        clean_scan,
        toolpath_config,
    )?;
    Ok(Prepared { plan, toolpaths })
}

/// The whole pipeline on one merged scan in F0: `on_scan` hears the
/// scan-to-damage stages, `on_prepare` the rest.
pub fn repair(
    nominal: &TriMesh,
    scan: &PointCloud,
    config: &Config,
    on_scan: &mut dyn FnMut(pipeline::Stage),
    on_prepare: &mut dyn FnMut(PrepareStage),
) -> Result<Repair, RepairError> {
    let damage = pipeline::scan_to_damage(nominal, scan, &config.scan, on_scan)?;
    let in_machine = nominal_in_machine(nominal, &damage.alignment.machine_from_nominal);
    let regions = strategy::regions_from_damage(&damage.clean_scan, &damage.damage);
    let prepared = prepare(
        &in_machine,
        &regions,
        &damage.clean_scan,
        &config.strategy,
        &config.toolpath,
        on_prepare,
    )?;
    Ok(Repair { damage, prepared })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{Point3, Vector3};

    fn die_plan() -> RepairPlan {
        let die = crate::synth::parts::die(40.0).expect("die");
        let top = die
            .vertices
            .iter()
            .map(|p| p.z)
            .fold(f64::NEG_INFINITY, f64::max);
        let region = RegionInput {
            id: 1,
            points_in_machine: (0..5)
                .map(|i| Point3::new(i as f64 * 0.5, 0.0, top - 0.5))
                .collect(),
            mean_outward_normal: Vector3::z(),
        };
        strategy::plan(&die, &[region], &StrategyConfig::default()).expect("plan")
    }

    #[test]
    fn a_passing_plan_has_no_refusal_and_each_failed_check_is_named() {
        let plan = die_plan();
        assert!(plan.checks.all_ok, "{:?}", plan.checks);
        assert_eq!(refusal(&plan.checks, &plan.regions), None);

        let mut regions = plan.regions.clone();
        regions[0].checks.ok = false;
        regions[0].checks.shadowed = 3;
        regions[0].checks.undercut_faces = 2;
        regions[0].checks.points_in_envelope = regions[0].checks.points - 1;
        let mut checks = plan.checks.clone();
        checks.all_ok = false;
        checks.regions_ok = false;
        checks.volume_ok = false;
        checks.volume_balance_error = 0.02;
        let reason = refusal(&checks, &regions).expect("refused");
        for words in [
            "shadowed along the access axis",
            "cut faces are undercuts",
            "the cut reaches",
            "volume balance off by 2.0000 %",
        ] {
            assert!(reason.contains(words), "{words:?} missing from {reason:?}");
        }
    }

    #[test]
    fn no_damage_is_refused_before_any_strategy() {
        let die = crate::synth::parts::die(40.0).expect("die");
        let mut stages = Vec::new();
        let err = prepare(
            &die,
            &[],
            &PointCloud::default(),
            &StrategyConfig::default(),
            &ToolpathConfig::default(),
            &mut |s| stages.push(s),
        )
        .unwrap_err();
        assert!(matches!(err, RepairError::NoDamage), "{err}");
        assert!(stages.is_empty());
    }
}
