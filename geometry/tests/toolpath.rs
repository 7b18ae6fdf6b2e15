//! Issue 5's bars on generated pocket cases: a box with a worn dent, the
//! pocket with walls flared 18° in its top face and in a side face (a table
//! pitch of 90°), planned, posted, read back and simulated.

use mend_geometry::gcode::{self, Event, MoveKind};
use mend_geometry::toolpath::cases::{pocket_case, Face, PocketCase, PocketSpec};
use mend_geometry::toolpath::{
    plan_and_verify, verify_programs, ToolpathConfig, ToolpathError, ToolpathOutput,
};

fn run(case: &PocketCase, cfg: &ToolpathConfig) -> ToolpathOutput {
    plan_and_verify(
        &case.prepared,
        std::slice::from_ref(&case.region),
        &case.stock,
        cfg,
    )
    .unwrap()
}

fn assert_bars(name: &str, case: &PocketCase, out: &ToolpathOutput, cfg: &ToolpathConfig) {
    let v = &out.verify;
    println!("{name}: {}", serde_json_like(out));
    assert!(v.failures().is_empty(), "{name}: {:?}", v.failures());
    assert!(
        v.mill.max_gouge_mm <= 0.02,
        "{name}: gouge {}",
        v.mill.max_gouge_mm
    );
    assert!(
        v.mill.max_leftover_mm <= cfg.mill.step_down_mm,
        "{name}: leftover {}",
        v.mill.max_leftover_mm
    );
    assert_eq!(v.mill.collisions, 0, "{name}");
    assert_eq!(v.mill.plunges, 0, "{name}");
    assert!(
        v.deposit.coverage >= 0.99,
        "{name}: coverage {}",
        v.deposit.coverage
    );
    // The program removes what the scan shows above the prepared part: the
    // pocket less the dent, less the terraces a z-level step leaves.
    let expected = case.pocket_volume_mm3 - case.dent_volume_mm3;
    let removed = v.mill.removed_mm3;
    assert!(
        removed > 0.95 * expected && removed < 1.02 * expected,
        "{name}: removed {removed:.1} mm³, expected about {expected:.1}"
    );
    // The beads fill the deposit volume as sampled.
    assert!(
        (v.deposit.deposit_volume_mm3 - case.pocket_volume_mm3).abs()
            < 0.03 * case.pocket_volume_mm3
    );
    assert!(v.est_time_s > 0.0 && v.est_time_s.is_finite());
}

fn serde_json_like(out: &ToolpathOutput) -> String {
    format!(
        "{:?} mill {:?} deposit {:?}",
        out.verify, out.mill, out.deposit
    )
}

#[test]
fn top_face_pocket_meets_every_bar() {
    let case = pocket_case(Face::Top, &PocketSpec::default());
    assert!(case.prepared.topology().is_watertight());
    assert!(case.region.deposit.topology().is_watertight());
    let cfg = ToolpathConfig::default();
    let out = run(&case, &cfg);
    assert_bars("top", &case, &out, &cfg);
    assert!(out.mill_nc.contains("G0 A0 B0"));
}

#[test]
fn side_face_pocket_needs_the_table_and_meets_every_bar() {
    let case = pocket_case(Face::Side, &PocketSpec::default());
    assert!(case.prepared.topology().is_watertight());
    assert!(case.prepared.signed_volume() > 0.0);
    let cfg = ToolpathConfig::default();
    let out = run(&case, &cfg);
    assert_bars("side", &case, &out, &cfg);
    // The table pitches to 90° at safe height before anything cuts.
    let lines: Vec<&str> = out.mill_nc.lines().collect();
    let table = lines
        .iter()
        .position(|l| l.starts_with("G0 A0 B90"))
        .expect("table move");
    assert!(
        lines[table - 1].starts_with("G53 G0 Z"),
        "{}",
        lines[table - 1]
    );
    assert!(out.deposit_nc.contains("G0 A0 B90"));
}

#[test]
fn programs_follow_the_dialect_and_read_back() {
    let case = pocket_case(Face::Top, &PocketSpec::default());
    let mut cfg = ToolpathConfig {
        job: "job-7".to_owned(),
        ..ToolpathConfig::default()
    };
    cfg.post.mill_offset_mm = [10.0, -5.0, 2.0];
    let out = run(&case, &cfg);
    assert!(
        out.verify.failures().is_empty(),
        "{:?}",
        out.verify.failures()
    );
    let mill = &out.mill_nc;
    assert!(mill.starts_with("(mendcell mill program: job job-7)"));
    for word in [
        "G21 G90",
        "G55",
        "M108",
        "T1 M6",
        "M3 S21000",
        "(region 1",
        "M5",
        "M30",
    ] {
        assert!(mill.contains(word), "mill.nc lacks {word}");
    }
    let dep = &out.deposit_nc;
    for word in ["G59", "M109", "G4 P20", "(region 1", "M30"] {
        assert!(dep.contains(word), "deposit.nc lacks {word}");
    }
    let gc = cfg.gcode_config();
    let program = gcode::parse_program(mill, &gc).unwrap();
    // Feeds come from the tool table; no straight plunge into the part.
    let tool = cfg.mill_tool().unwrap();
    for m in program.moves() {
        if let Some(f) = m.feed_mm_per_min {
            assert!(
                f == tool.feed_mm_per_min || f == tool.plunge_mm_per_min,
                "line {}: F{f}",
                m.line
            );
        }
    }
    // The fixture offset is applied: program X is machine X - 10, so the
    // machine path is where the twin (reading with the same offsets) found
    // no gouge; the raw numbers are shifted.
    let first_feed = program.moves().find(|m| m.kind == MoveKind::Feed).unwrap();
    assert!(
        first_feed.end.x > 130.0 && first_feed.end.x < 170.0,
        "{:?}",
        first_feed.end
    );
    // Arc-on and arc-off order, as in PROTOCOLS.md.
    let program = gcode::parse_program(dep, &gc).unwrap();
    let codes: Vec<u32> = program
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Action { code, .. } => Some(*code),
            _ => None,
        })
        .collect();
    // Clearance unit down first, then per bead: gas set-point, gas on
    // (pre-flow dwell), pilot, current, arc ... arc off, (post-flow) gas
    // off, pilot off — the order the cell's interlocks accept.
    assert_eq!(codes[0], 109, "{codes:?}");
    for bead in codes[1..].chunks(8) {
        assert_eq!(bead, &[103, 106, 104, 102, 100, 101, 107, 105], "{codes:?}");
    }
    // The arc is off on every rapid.
    let mut arc = false;
    for e in &program.events {
        match e {
            Event::Action { code: 100, .. } => arc = true,
            Event::Action { code: 101, .. } => arc = false,
            Event::Move(m) if m.kind == MoveKind::Rapid => assert!(!arc, "line {}", m.line),
            _ => {}
        }
    }
    // M102 P40: 40 A at 1 A per code.
    assert!(dep.contains("M102 P40"));
}

#[test]
fn the_twin_catches_a_wrong_fixture_offset_and_thin_beads() {
    let case = pocket_case(Face::Top, &PocketSpec::default());
    let cfg = ToolpathConfig::default();
    let out = run(&case, &cfg);
    let regions = std::slice::from_ref(&case.region);
    // The controller's G55 is 0.1 mm lower than the post assumed.
    let mut low = cfg.clone();
    low.post.mill_offset_mm = [0.0, 0.0, -0.1];
    let (report, _, _) = verify_programs(
        &out.mill_nc,
        &out.deposit_nc,
        &case.prepared,
        regions,
        &case.stock,
        &low,
    )
    .unwrap();
    assert!(report.mill.max_gouge_mm > 0.09, "{:?}", report.mill);
    assert!(!report.failures().is_empty());
    // Beads half as wide as planned leave gaps.
    let mut thin = cfg.clone();
    thin.deposit.bead_width_mm /= 2.0;
    let (report, _, _) = verify_programs(
        &out.mill_nc,
        &out.deposit_nc,
        &case.prepared,
        regions,
        &case.stock,
        &thin,
    )
    .unwrap();
    assert!(report.deposit.coverage < 0.95, "{:?}", report.deposit);
    // Unchanged config: the same programs pass.
    let (report, cloud, dev) = verify_programs(
        &out.mill_nc,
        &out.deposit_nc,
        &case.prepared,
        regions,
        &case.stock,
        &cfg,
    )
    .unwrap();
    assert!(report.failures().is_empty());
    assert_eq!(cloud.len(), dev.len());
    assert!(cloud.len() > 1000);
}

#[test]
fn bad_inputs_get_typed_errors() {
    let case = pocket_case(Face::Side, &PocketSpec::default());
    let cfg = ToolpathConfig::default();
    // The side pocket without its table move: the tool would come from above.
    let mut wrong = case.region.clone();
    wrong.b_deg = 0.0;
    let e = plan_and_verify(&case.prepared, &[wrong], &case.stock, &cfg).unwrap_err();
    assert!(matches!(e, ToolpathError::AxisMismatch { .. }), "{e}");
    assert!(e.to_string().contains("90.00°"), "{e}");
    let mut open = case.region.clone();
    open.deposit.triangles.pop();
    let e = plan_and_verify(&case.prepared, &[open], &case.stock, &cfg).unwrap_err();
    assert!(matches!(e, ToolpathError::BadDeposit { .. }), "{e}");
    let e = plan_and_verify(&case.prepared, &[], &case.stock, &cfg).unwrap_err();
    assert_eq!(e, ToolpathError::NoRegions);
    let mut nan = case.region.clone();
    nan.deposit.vertices[0].x = f64::NAN;
    let e = plan_and_verify(&case.prepared, &[nan], &case.stock, &cfg).unwrap_err();
    assert!(matches!(e, ToolpathError::NotFinite { .. }), "{e}");
    let mut deep = cfg.clone();
    deep.mill.step_down_mm = 0.5;
    let e = plan_and_verify(
        &case.prepared,
        std::slice::from_ref(&case.region),
        &case.stock,
        &deep,
    )
    .unwrap_err();
    assert!(e.to_string().contains("step_down_mm"), "{e}");
    let mut hot = cfg.clone();
    hot.deposit.arc_current_a = 80.0;
    let e = plan_and_verify(
        &case.prepared,
        std::slice::from_ref(&case.region),
        &case.stock,
        &hot,
    )
    .unwrap_err();
    assert!(e.to_string().contains("0 to 63"), "{e}");
}

/// The real case, as the daemon's prepare step makes it: the generated die
/// with a cavity in its top face, scanned (six noisy views with outliers),
/// merged, cleaned, aligned and extracted by the pipeline, cut by the
/// strategy, then planned and proved with the cleaned scan as the stock.
/// Before the fix the twin refused it: the scan's noise above the nominal
/// counted as stock, and the floor pass finished only the lowest of the
/// cut's many cone floors, leaving ~0.3–0.5 mm on the others.
#[test]
fn a_scanned_die_cavity_from_the_pipeline_meets_every_bar() {
    use mend_geometry::mesh::TriMesh;
    use mend_geometry::pipeline::{scan_to_damage, RepairConfig};
    use mend_geometry::registration::merge::{merge_views, MergeConfig, View};
    use mend_geometry::strategy::{self, StrategyConfig};
    use mend_geometry::synth::{
        default_scan_plan, default_scene, simulate_views, standard_case, DamageCase, DamageKind,
        PartKind, ScannerModel,
    };
    use mend_geometry::toolpath::ToolpathRegion;

    let damaged = standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity)).expect("case");
    let scene = default_scene(damaged);
    let views: Vec<View> =
        simulate_views(&scene, &ScannerModel::default(), &default_scan_plan(), 1)
            .expect("simulate")
            .into_iter()
            .map(mend_geometry::synth::SimView::into_view)
            .collect();
    let merged = merge_views(
        &views,
        &scene.table,
        &scene.machine_from_scanner,
        &MergeConfig::default(),
    );
    let nominal = scene.part.nominal().clone();
    let result = scan_to_damage(
        &nominal,
        &merged.cloud,
        &RepairConfig::default(),
        &mut |_| {},
    )
    .expect("pipeline");
    let regions = strategy::regions_from_damage(&result.clean_scan, &result.damage);
    assert!(!regions.is_empty(), "the pipeline found the cavity");
    let m = result.alignment.machine_from_nominal;
    let nominal_f0 = TriMesh {
        vertices: nominal.vertices.iter().map(|p| m * p).collect(),
        triangles: nominal.triangles.clone(),
    };
    let config = StrategyConfig {
        table: scene.table,
        ..StrategyConfig::default()
    };
    let plan = strategy::plan(&nominal_f0, &regions, &config).expect("plan");
    let regions: Vec<ToolpathRegion> = plan
        .regions
        .iter()
        .map(|r| ToolpathRegion {
            id: r.id,
            a_deg: r.a_deg,
            b_deg: r.b_deg,
            access_axis: r.access_axis,
            deposit: r.deposit.clone(),
        })
        .collect();
    let cfg = ToolpathConfig {
        table: scene.table,
        ..ToolpathConfig::default()
    };
    let out = plan_and_verify(&plan.prepared, &regions, &result.clean_scan, &cfg).expect("plan");
    let v = &out.verify;
    println!("scanned die cavity: {}", serde_json_like(&out));
    assert!(v.failures().is_empty(), "{:?}", v.failures());
    assert!(v.mill.removed_mm3 > 0.0, "the mill removes the cut");
}
