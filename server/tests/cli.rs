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
        ("demo", "generated test part"),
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
fn unbuilt_subcommands_say_so_and_fail() {
    for sub in ["serve", "repair", "merge", "sim"] {
        let out = mendcell().arg(sub).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{sub}");
        let stderr = String::from_utf8(out.stderr).unwrap();
        assert!(
            stderr.contains("not available in this build yet"),
            "{sub}: {stderr}"
        );
    }
}

#[test]
fn demo_writes_and_reads_back_a_part() {
    let dir = tempfile::tempdir().unwrap();
    let out = mendcell()
        .current_dir(dir.path())
        .args(["demo", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(stdout.contains("watertight, volume 24000 mm^3"), "{stdout}");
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
