//! The real `mendcell` binary: exit codes, one line per file, useful help.

use std::process::Command;

fn mendcell() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mendcell"));
    // Never pick up a developer's config from the environment.
    cmd.env_remove("MENDCELL_CONFIG");
    cmd
}

fn write(dir: &std::path::Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

const GOOD_PLY: &str = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n0 5 2\n3 0 1 2\n";

#[test]
fn inspect_prints_one_line_per_file_and_exits_0_when_all_load() {
    let dir = tempfile::tempdir().unwrap();
    let ply = write(dir.path(), "tri.ply", GOOD_PLY.as_bytes());
    let out = mendcell()
        .current_dir(dir.path())
        .arg("inspect")
        .arg(&ply)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    assert!(lines[0].contains("PLY ascii"), "{stdout}");
    assert!(lines[0].contains("vertex 3 (x y z)"), "{stdout}");
    assert!(
        lines[0].contains("size 10.00 x 5.000 x 2.000 mm"),
        "{stdout}"
    );
    assert!(
        lines[0].contains("not watertight (3 boundary edges)"),
        "{stdout}"
    );
}

#[test]
fn inspect_reports_each_bad_file_and_exits_1_without_panicking() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.ply", GOOD_PLY.as_bytes());
    let truncated = write(
        dir.path(),
        "cut.ply",
        &GOOD_PLY.as_bytes()[..GOOD_PLY.len() - 12],
    );
    let garbage = write(dir.path(), "noise.stl", &[0xAB; 37]);
    let missing = dir.path().join("missing.ply");
    let out = mendcell()
        .current_dir(dir.path())
        .arg("inspect")
        .args([&good, &truncated, &garbage, &missing])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 4, "{stdout}");
    assert!(lines[0].contains("good.ply: PLY"), "{stdout}");
    assert!(
        lines[1].starts_with("error: ") && lines[1].contains("cut.ply: line"),
        "{stdout}"
    );
    assert!(
        lines[2].starts_with("error: ") && lines[2].contains("noise.stl"),
        "{stdout}"
    );
    assert!(
        lines[3].starts_with("error: ") && lines[3].contains("cannot read the file"),
        "{stdout}"
    );
    assert!(
        out.stderr.is_empty(),
        "no panic output: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn help_explains_every_subcommand() {
    let out = mendcell().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for sub in ["inspect", "serve", "demo", "repair", "merge", "sim"] {
        assert!(help.contains(sub), "--help lists {sub}: {help}");
    }
    assert!(help.contains("millimetres"), "{help}");
    let expectations = [
        ("inspect", "watertight"),
        ("serve", "--bind"),
        ("demo", "bundled part"),
        ("repair", "--nominal"),
        ("merge", "--plan"),
        ("sim", "simulated cell"),
    ];
    for (sub, needle) in expectations {
        let out = mendcell().args([sub, "--help"]).output().unwrap();
        assert!(out.status.success(), "{sub} --help: {out:?}");
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(
            text.contains(needle),
            "{sub} --help mentions {needle}: {text}"
        );
    }
}

#[test]
fn sim_names_the_address_it_cannot_listen_on() {
    let dir = tempfile::tempdir().unwrap();
    let out = mendcell()
        .args(["sim", "--scanner-bind", "not-an-address", "--dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("cannot listen on --scanner-bind not-an-address"),
        "{stderr}"
    );
}

#[test]
fn demo_writes_and_reads_back_a_part() {
    let dir = tempfile::tempdir().unwrap();
    let out = mendcell()
        .current_dir(dir.path())
        .args(["demo", "--offline", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(stdout.contains("watertight, volume 24000 mm^3"), "{stdout}");
    assert!(stdout.contains("aligned with no initial guess"), "{stdout}");
    assert!(stdout.contains("damage region 0:"), "{stdout}");
    assert!(dir.path().join("block_40x30x20.stl").is_file());
}

#[test]
fn a_bad_config_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(
        dir.path(),
        "bad.toml",
        b"[io]\nstl_weld_tolerance_mm = -1\n",
    );
    let ply = write(dir.path(), "tri.ply", GOOD_PLY.as_bytes());
    let out = mendcell()
        .arg("--config")
        .arg(&config)
        .arg("inspect")
        .arg(&ply)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("bad.toml: io.stl_weld_tolerance_mm = -1 is out of range"),
        "{stderr}"
    );
}

#[test]
fn repair_and_merge_name_what_is_missing() {
    let out = mendcell().arg("repair").output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("repair needs --nominal PART.stl, --out DIR"),
        "{stderr}"
    );
    let dir = tempfile::tempdir().unwrap();
    let out = mendcell()
        .args(["merge", "--plan"])
        .arg(dir.path().join("missing.json"))
        .arg("--out")
        .arg(dir.path().join("m.ply"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("cannot read scan plan") && stderr.contains("missing.json"),
        "{stderr}"
    );
}

#[test]
fn synth_then_repair_writes_the_outputs_and_finds_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case");
    let status = mendcell()
        .args([
            "synth", "--part", "die", "--damage", "cavity", "--seed", "5", "--out",
        ])
        .arg(&case)
        .status()
        .unwrap();
    assert!(status.success());
    let merged = dir.path().join("merged.ply");
    let out = mendcell()
        .args(["merge", "--plan"])
        .arg(case.join("plan.json"))
        .arg("--out")
        .arg(&merged)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let result = dir.path().join("result");
    let out = mendcell()
        .args(["repair", "--nominal"])
        .arg(case.join("nominal.stl"))
        .arg("--scan")
        .arg(&merged)
        .arg("--out")
        .arg(&result)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "scan_clean.ply",
        "damage.ply",
        "report.json",
        "prepared.stl",
        "deposit.stl",
        "mill.nc",
        "deposit.nc",
        "verify.json",
        "verify_mill.ply",
    ] {
        assert!(result.join(f).is_file(), "{f}");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(result.join("report.json")).unwrap()).unwrap();
    // Toolpaths and the twin's proof (issue 5), in report.json too.
    assert_eq!(report["toolpaths"]["mill"]["file"], "mill.nc");
    assert!(report["toolpaths"]["mill"]["moves"].as_u64().unwrap() > 0);
    assert!(
        report["toolpaths"]["deposit"]["est_time_s"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    let verification = &report["verification"];
    assert_eq!(verification["pass"], true, "{verification:#}");
    assert_eq!(verification["mill"]["collisions"], 0);
    assert!(verification["deposit"]["coverage"].as_f64().unwrap() >= 0.99);
    // The repair strategy (issue 4): volumes that balance, one checked cut.
    let v = &report["volumes"];
    let (nominal, prepared, deposit) = (
        v["nominal_mm3"].as_f64().unwrap(),
        v["prepared_mm3"].as_f64().unwrap(),
        v["deposit_mm3"].as_f64().unwrap(),
    );
    assert!(
        (prepared + deposit - nominal).abs() <= 1e-4 * nominal,
        "{v}"
    );
    assert!(deposit > 0.0);
    let cut = &report["damage"]["regions"][0];
    assert!(cut["table"]["a_deg"].as_f64().is_some(), "{cut}");
    assert!(cut["checks"]["ok"].as_bool().unwrap(), "{cut}");
    let id = cut["cut_id"].as_u64().unwrap();
    assert!(result.join(format!("deposit_region_{id}.stl")).is_file());
    let deposit_stl = mend_geometry::io::read_stl_file(&result.join("deposit.stl"), 0.0).unwrap();
    assert!(deposit_stl.mesh.topology().is_watertight());
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(case.join("truth.json")).unwrap()).unwrap();
    // The translation matches the truth (4x4 row-major, within 0.05 mm; the
    // die's origin is on its symmetry axis, so translation is unambiguous).
    for r in 0..3 {
        let est = report["machine_from_nominal"][r][3].as_f64().unwrap();
        let tru = truth["machine_from_nominal"][r][3].as_f64().unwrap();
        assert!((est - tru).abs() < 0.05, "row {r}: {est} vs {tru}");
    }
    assert!(report["alignment"]["rms_mm"].as_f64().unwrap() < 0.3);
    assert!(report["alignment"]["inlier_fraction"].as_f64().unwrap() > 0.95);
    let regions = report["damage"]["regions"].as_array().unwrap();
    assert_eq!(regions.len(), 1, "{report}");
    let volume = regions[0]["volume_mm3"].as_f64().unwrap();
    let missing = truth["missing_volume_mm3"].as_f64().unwrap();
    assert!(
        volume > 0.3 * missing && volume < 1.5 * missing,
        "estimated {volume} vs true {missing} mm^3"
    );
    for key in ["clean", "sample", "align", "extract", "total"] {
        assert!(report["timings_ms"][key].as_f64().is_some(), "timing {key}");
    }
    // damage.ply carries the region id and the depth of every point.
    let damage = mend_geometry::io::read_ply_file(&result.join("damage.ply")).unwrap();
    let vertex = damage.header.element("vertex").unwrap();
    for name in ["region", "depth_um"] {
        assert!(
            vertex.properties.iter().any(|p| p.name == name),
            "no {name}: {vertex:?}"
        );
    }
    assert_eq!(
        damage.cloud.len() as u64,
        report["damage"]["points"].as_u64().unwrap()
    );
}
