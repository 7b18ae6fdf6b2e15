//! `mendcell toolpath`: offline planning from files, the four outputs, and
//! clear refusals of bad input.

use std::process::Command;

fn mendcell() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mendcell"));
    cmd.env_remove("MENDCELL_CONFIG");
    cmd
}

#[test]
fn demo_case_then_the_same_inputs_from_files_give_verified_programs() {
    let dir = tempfile::tempdir().unwrap();
    let demo = dir.path().join("demo");
    let out = mendcell()
        .current_dir(dir.path())
        .args(["toolpath", "--demo", "side", "--job", "job-3", "--out"])
        .arg(&demo)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for name in [
        "mill.nc",
        "deposit.nc",
        "verify.json",
        "verify_mill.ply",
        "prepared.stl",
        "deposit_1.stl",
        "stock.ply",
    ] {
        assert!(demo.join(name).is_file(), "{name} missing");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demo.join("verify.json")).unwrap()).unwrap();
    for key in ["max_gouge_mm", "max_leftover_mm", "collisions"] {
        assert!(json["mill"][key].is_number(), "mill.{key}: {json}");
    }
    for key in ["coverage", "overfill_mm3"] {
        assert!(json["deposit"][key].is_number(), "deposit.{key}: {json}");
    }
    assert!(json["est_time_s"].as_f64().unwrap() > 0.0);
    assert!(json["deposit"]["coverage"].as_f64().unwrap() >= 0.99);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demo.join("toolpath_report.json")).unwrap())
            .unwrap();
    assert_eq!(report["toolpaths"]["mill"]["file"], "mill.nc");
    assert!(report["toolpaths"]["deposit"]["moves"].as_u64().unwrap() > 100);
    assert_eq!(report["verification"], json);
    let mill = std::fs::read_to_string(demo.join("mill.nc")).unwrap();
    assert!(mill.contains("job job-3"));

    // The same inputs through the file readers.
    let again = dir.path().join("again");
    let region = format!("1:0:90:0,1,0:{}", demo.join("deposit_1.stl").display());
    let out = mendcell()
        .current_dir(dir.path())
        .arg("toolpath")
        .arg("--prepared")
        .arg(demo.join("prepared.stl"))
        .args(["--region", &region, "--stock"])
        .arg(demo.join("stock.ply"))
        .arg("--out")
        .arg(&again)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("0 collisions"), "{stdout}");

    // The wrong table pose for that region is refused with the reason.
    let wrong = format!("1:0:0:0,1,0:{}", demo.join("deposit_1.stl").display());
    let out = mendcell()
        .current_dir(dir.path())
        .arg("toolpath")
        .arg("--prepared")
        .arg(demo.join("prepared.stl"))
        .args(["--region", &wrong, "--stock"])
        .arg(demo.join("stock.ply"))
        .arg("--out")
        .arg(dir.path().join("wrong"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("access axis"), "{stderr}");

    let out = mendcell()
        .args([
            "toolpath",
            "--prepared",
            "p.stl",
            "--region",
            "1:0:x:0,0,1:d.stl",
            "--stock",
            "s.ply",
            "--out",
        ])
        .arg(dir.path().join("bad"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not a number"));
}
