//! `mendcell gcode check` through the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn mendcell() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mendcell"));
    // Never pick up a developer's config from the environment.
    cmd.env_remove("MENDCELL_CONFIG");
    cmd
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn check(dir: &Path, args: &[&Path], extra: &[&str]) -> (Output, Vec<String>) {
    let out = mendcell()
        .current_dir(dir)
        .args(["gcode", "check"])
        .args(extra)
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8(out.stdout.clone()).unwrap();
    let lines = stdout.lines().map(str::to_owned).collect();
    (out, lines)
}

/// 50 mm rapid (0.6 s at 5000 mm/min) and 40 mm at 600 mm/min (4 s).
const GOOD: &str = "%\nG21 G90\nG0 X30 Y40\nG1 X30 Y0 F600\nM2\n%\n";
const BAD_ARC: &str = "G21\nG0 X-10 Y0\nG2 X10.35 Y0 I10 F100\nM2\n";

#[test]
fn gcode_check_reports_each_file_and_exits_1_on_any_error() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.ngc", GOOD);
    let bad = write(dir.path(), "bad.ngc", BAD_ARC);
    let missing = dir.path().join("missing.ngc");
    let (out, lines) = check(dir.path(), &[&good, &bad, &missing], &[]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert_eq!(lines.len(), 3, "{lines:?}");
    assert_eq!(
        lines[0],
        format!(
            "{}: OK (2 moves, feed 40.0 mm, rapid 50.0 mm, est 4.6 s)",
            good.display()
        )
    );
    assert_eq!(
        lines[1],
        format!(
            "{}: line 3: G2 arc end point is 0.350 mm off the circle through the start point; check I/J/K",
            bad.display()
        )
    );
    assert!(
        lines[2].starts_with(&format!("{}: cannot read the file", missing.display())),
        "{}",
        lines[2]
    );
}

#[test]
fn gcode_check_exits_0_when_all_programs_are_ok() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.ngc", GOOD);
    let inch = write(dir.path(), "inch.nc", "G20 G0 X1\nM30\n");
    let (out, lines) = check(dir.path(), &[&good, &inch], &[]);
    assert!(out.status.success(), "{out:?}");
    assert_eq!(lines.len(), 2);
    assert!(
        lines[1].ends_with("OK (1 moves, feed 0.0 mm, rapid 25.4 mm, est 0.3 s)"),
        "{}",
        lines[1]
    );
}

#[test]
fn gcode_check_moves_lists_machine_coordinates() {
    let dir = tempfile::tempdir().unwrap();
    let prog = write(
        dir.path(),
        "moves.ngc",
        "G20 G0 X1 Y2 A90\nG1 Z-0.5 F10\nG2 X2 Y2 I0.5 J0 B-15\nM30\n",
    );
    let (out, lines) = check(dir.path(), &[&prog], &["--moves"]);
    assert!(out.status.success(), "{out:?}");
    assert_eq!(
        lines[1..],
        [
            "rapid 25.4000 50.8000 0.0000 90.0000 0.0000 -",
            "feed 25.4000 50.8000 -12.7000 90.0000 0.0000 254.0000",
            "arc 50.8000 50.8000 -12.7000 90.0000 -15.0000 254.0000",
        ]
    );
}

#[test]
fn gcode_check_names_the_line_of_unsupported_features() {
    let dir = tempfile::tempdir().unwrap();
    let prog = write(dir.path(), "sub.ngc", "G0 X0\r\nM98 P100 L3\r\nM2\r\n");
    let (out, lines) = check(dir.path(), &[&prog], &[]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        lines[0].ends_with(
            "sub.ngc: line 2: M98 calls a subprogram that is not in this file: add its O-number line (e.g. O100) and body ending in M99 after the main program's M2/M30"
        ),
        "{}",
        lines[0]
    );
}

#[test]
fn gcode_check_needs_a_file() {
    let out = mendcell().args(["gcode", "check"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("FILE"), "{stderr}");
}

/// The shared KMotion and cncjs programs, if present.
#[test]
fn gcode_check_on_shared_programs() {
    let Some(dir) = mendcell_test_support::shared_data_subdir("gcode") else {
        return;
    };
    let circle = dir.join("cncjs_parser_fixtures/circle.gcode");
    let drill = dir.join("kmotion/G83_Peck_Drill_Cycle.ngc");
    let tmp = tempfile::tempdir().unwrap();
    let (out, lines) = check(tmp.path(), &[&circle, &drill], &[]);
    assert_eq!(out.status.code(), Some(1));
    // circle.gcode has no M2/M30: it runs, with a warning that says so.
    let all = lines.join("\n");
    assert!(
        lines
            .iter()
            .any(|l| l.contains("circle.gcode: OK (7 moves")),
        "{all}"
    );
    assert!(
        lines.iter().any(
            |l| l.contains("circle.gcode: warning: line 7: the program ends without M2 or M30")
        ),
        "{all}"
    );
    assert!(
        lines.iter().any(
            |l| l.contains("G83_Peck_Drill_Cycle.ngc: line 3: unsupported: G83 (canned cycle)")
        ),
        "{all}"
    );
}
