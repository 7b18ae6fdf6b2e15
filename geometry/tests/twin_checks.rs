//! Every check of the digital twin can fire: a valid pair of programs for a
//! generated pocket passes, and each hand-made fault written into it (or a
//! cell that differs from the one planned for) is counted by the check
//! meant for it.

use mend_geometry::toolpath::cases::{pocket_case, Face, PocketCase, PocketSpec};
use mend_geometry::toolpath::{
    plan_and_verify, verify_programs, ToolpathConfig, ToolpathOutput, VerifyReport,
};

fn planned() -> (PocketCase, ToolpathConfig, ToolpathOutput) {
    let case = pocket_case(Face::Top, &PocketSpec::default());
    let cfg = ToolpathConfig::default();
    let out = plan_and_verify(
        &case.prepared,
        std::slice::from_ref(&case.region),
        &case.stock,
        &cfg,
    )
    .expect("plan");
    assert!(
        out.verify.failures().is_empty(),
        "{:?}",
        out.verify.failures()
    );
    if let Some(dir) = std::env::var_os("MENDCELL_DUMP_PROGRAMS") {
        let dir = std::path::PathBuf::from(dir);
        std::fs::write(dir.join("mill.nc"), &out.mill_nc).expect("write mill.nc");
        std::fs::write(dir.join("deposit.nc"), &out.deposit_nc).expect("write deposit.nc");
    }
    (case, cfg, out)
}

fn check(case: &PocketCase, cfg: &ToolpathConfig, mill: &str, deposit: &str) -> VerifyReport {
    verify_programs(
        mill,
        deposit,
        &case.prepared,
        std::slice::from_ref(&case.region),
        &case.stock,
        cfg,
    )
    .expect("verify")
    .0
}

/// `program` with `lines` inserted before its last line starting `before`.
fn insert_before(program: &str, before: &str, lines: &str) -> String {
    let at = program
        .lines()
        .collect::<Vec<_>>()
        .iter()
        .rposition(|l| l.starts_with(before))
        .expect("anchor line");
    let mut out: Vec<String> = program.lines().map(str::to_owned).collect();
    out.insert(at, lines.trim_end().to_owned());
    out.join("\n") + "\n"
}

#[test]
fn each_mill_check_fires_on_its_fault() {
    let (case, cfg, out) = planned();
    let (mill, dep) = (&out.mill_nc, &out.deposit_nc);

    // Nothing milled: the whole cut is left.
    let empty = "G21 G90 G94 G17\nG55\nG53 G0 Z150\nM30\n";
    let r = check(&case, &cfg, empty, dep);
    assert!(r.mill.max_leftover_mm > 2.0, "{:?}", r.mill);
    assert!(r.failures().iter().any(|f| f.starts_with("leftover")));

    // A rapid into the part (the spindle is already off there).
    let m = insert_before(mill, "M30", "G0 X150 Y150 Z25\nG0 X150 Y150 Z10");
    let r = check(&case, &cfg, &m, dep);
    assert!(r.mill.rapid_cuts >= 1, "{:?}", r.mill);
    assert!(r.mill.collisions >= 1);

    // A feed into the part after M5.
    let m = insert_before(mill, "M30", "G0 X150 Y150 Z25\nG1 X151 Y150 Z10 F70");
    let r = check(&case, &cfg, &m, dep);
    assert!(r.mill.spindle_off_cuts >= 1, "{:?}", r.mill);

    // A straight plunge with the spindle running.
    let m = insert_before(mill, "M5", "G0 X150 Y150 Z25\nG1 X150 Y150 Z10 F70\nG0 Z25");
    let r = check(&case, &cfg, &m, dep);
    assert!(r.mill.plunges >= 1, "{:?}", r.mill);
    assert!(r.failures().iter().any(|f| f.contains("plunges")));
    assert!(r.mill.max_gouge_mm > 5.0, "and it gouges the floor");

    // The table turning with the tool down among the part.
    let m = insert_before(mill, "M30", "G0 X150 Y150 Z25\nG0 A10 B0\nG0 A0 B0");
    let r = check(&case, &cfg, &m, dep);
    assert!(r.mill.unsafe_table_moves >= 1, "{:?}", r.mill);

    // A move near the part at a table pose no region asked for.
    let m = insert_before(
        mill,
        "M30",
        "G0 A10 B0\nG0 X150 Y150 Z25\nG53 G0 Z150\nG0 A0 B0",
    );
    let r = check(&case, &cfg, &m, dep);
    assert!(r.mill.unplanned_moves >= 1, "{:?}", r.mill);

    // A holder 1 mm above the tip (a short stickout) rubs the pocket's rim.
    let mut short = cfg.clone();
    short.tools[0].stickout_mm = 1.0;
    let r = check(&case, &short, mill, dep);
    assert!(r.mill.holder_collisions >= 1, "{:?}", r.mill);

    // A controller whose G55 sits 0.1 mm low gouges.
    let mut low = cfg.clone();
    low.post.mill_offset_mm = [0.0, 0.0, -0.1];
    let r = check(&case, &low, mill, dep);
    assert!(r.mill.max_gouge_mm > 0.09, "{:?}", r.mill);

    // A move shorter than the controller resolves.
    let m = insert_before(mill, "M5", "G0 X150 Y150 Z25\nG0 X150.0004 Y150 Z25");
    let r = check(&case, &cfg, &m, dep);
    assert_eq!(r.mill_program.short_moves, 1, "{:?}", r.mill_program);
    assert!(r.failures().iter().any(|f| f.contains("shorter than")));

    // The programs as planned pass.
    assert!(check(&case, &cfg, mill, dep).failures().is_empty());
}

#[test]
fn each_deposit_check_fires_on_its_fault() {
    let (case, cfg, out) = planned();
    let (mill, dep) = (&out.mill_nc, &out.deposit_nc);

    // The arc struck and left on through a rapid to the end.
    let d = insert_before(dep, "M30", "M100 (arc on)\nG0 X151 Y151 Z40");
    let r = check(&case, &cfg, mill, &d);
    assert!(r.deposit.arc_on_rapids >= 1, "{:?}", r.deposit);
    assert!(r.deposit.arc_left_on);
    assert!(!r.failures().is_empty());

    // A table move with the torch down.
    let d = insert_before(
        dep,
        "M30",
        "G0 X150 Y150 Z30\nG0 A0 B10\nG53 G0 Z150\nG0 A0 B0",
    );
    let r = check(&case, &cfg, mill, &d);
    assert!(r.deposit.unsafe_moves >= 1, "{:?}", r.deposit);

    // Beads half as wide as planned leave gaps.
    let mut thin = cfg.clone();
    thin.deposit.bead_width_mm /= 2.0;
    let r = check(&case, &thin, mill, dep);
    assert!(r.deposit.coverage < 0.95, "{:?}", r.deposit);
    assert!(r.failures().iter().any(|f| f.starts_with("coverage")));

    // A short block in the deposit program.
    let d = insert_before(dep, "M30", "G0 X150 Y150 Z40\nG0 X150 Y150.0005 Z40");
    let r = check(&case, &cfg, mill, &d);
    assert_eq!(r.deposit_program.short_moves, 1, "{:?}", r.deposit_program);
}
