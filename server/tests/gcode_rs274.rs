//! Cross-check of our G-code interpreter against LinuxCNC's standalone
//! `rs274` (Debian package linuxcnc-uspace), an independent RS274/NGC
//! implementation.
//!
//! `rs274 -g FILE` prints canonical calls on stdout ("   13 N2  STRAIGHT_TRAVERSE(x, y,
//! z, a, b, c)") and errors on stderr (then it exits 1; it also does when a
//! file just ends without M2 or %, which we accept). Its
//! coordinates are program coordinates in the program's length units (it
//! prints USE_LENGTH_UNITS when they change) with four decimals; the work and
//! G92 offsets come as SET_G5X_OFFSET / SET_G92_OFFSET calls in the same units.
//! ARC_FEED(first_end, second_end, first_axis, second_axis, rotation,
//! axis_end_point, a, b, c) names the plane's axes as in RS274/NGC (XY, ZX,
//! YZ) and its rotation is −turns for G2, +turns for G3.

use std::path::{Path, PathBuf};
use std::process::Command;

use mend_geometry::gcode::{self, CanonicalMove, GcodeConfig, MoveKind, Plane, Position};

fn rs274() -> Option<PathBuf> {
    mendcell_test_support::program_on_path("rs274", "apt-get install linuxcnc-uspace")
}

fn shared_gcode_dir() -> Option<PathBuf> {
    mendcell_test_support::shared_data_subdir("gcode")
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Rapid,
    Feed,
    /// In-plane centre (u, v) in mm, clockwise, turns.
    Arc(Plane, (f64, f64), bool, u32),
}

#[derive(Debug, Clone, Copy)]
struct Canon {
    kind: Kind,
    end: Position,
    /// Allowed difference, mm: 1e-3 plus rs274's print rounding.
    tolerance_mm: f64,
    line: usize,
}

fn numbers(args: &str) -> Vec<f64> {
    args.split(',')
        .filter_map(|a| a.trim().parse::<f64>().ok())
        .collect()
}

/// Two rs274 processes at once can crash one of them (SIGBUS in its shared
/// memory, seen with the Debian 2.9 build), so the tests take turns.
static RS274_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs rs274 on `text`; its canonical moves in machine mm / degrees.
fn run_rs274(rs274: &Path, text: &str, block_delete: bool) -> Result<Vec<Canon>, String> {
    let _turn = RS274_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let file = dir.path().join("program.ngc");
    std::fs::write(&file, text).map_err(|e| e.to_string())?;
    let mut cmd = Command::new(rs274);
    cmd.current_dir(dir.path()).arg("-g");
    if block_delete {
        cmd.arg("-b");
    }
    let out = cmd.arg(&file).output().map_err(|e| e.to_string())?;
    // Interpreter errors exit 1 with the message on stderr; a signal is a crash.
    if out.status.code().is_none() {
        return Err(format!("rs274 did not finish: {}", out.status));
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.trim().is_empty() && l.trim() != "executing")
        .collect();
    // rs274 wants M2 or % at the end; our programs may just end.
    let benign = errors
        .first()
        .is_some_and(|l| l.contains("File ended with no percent sign or program end"));
    if !errors.is_empty() && !benign {
        return Err(errors.join(" | "));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let mut scale = 1.0;
    let mut g5x = [0.0; 6];
    let mut g92 = [0.0; 6];
    let mut plane = Plane::Xy;
    let mut moves = Vec::new();
    for (index, line) in stdout.lines().enumerate() {
        let Some(open) = line.find('(') else { continue };
        let name = line[..open].split_whitespace().last().unwrap_or("");
        let args = line[open + 1..].trim_end().trim_end_matches(')');
        let v = numbers(args);
        let machine = |i: usize, p: f64| {
            let s = if i < 3 { scale } else { 1.0 };
            (p + g5x[i] + g92[i]) * s
        };
        let terms = 1.0
            + f64::from(u8::from(g5x.iter().any(|&o| o != 0.0)))
            + f64::from(u8::from(g92.iter().any(|&o| o != 0.0)));
        let tolerance_mm = 1e-3 + terms * 0.00005 * scale;
        match name {
            "USE_LENGTH_UNITS" => {
                scale = if args.contains("INCHES") { 25.4 } else { 1.0 };
            }
            "SET_G5X_OFFSET" if v.len() >= 7 => g5x.copy_from_slice(&v[1..7]),
            "SET_G92_OFFSET" if v.len() >= 6 => g92.copy_from_slice(&v[..6]),
            "SELECT_PLANE" => {
                plane = if args.contains("XZ") {
                    Plane::Xz
                } else if args.contains("YZ") {
                    Plane::Yz
                } else {
                    Plane::Xy
                };
            }
            "STRAIGHT_TRAVERSE" | "STRAIGHT_FEED" if v.len() >= 5 => {
                let end = Position::new(
                    machine(0, v[0]),
                    machine(1, v[1]),
                    machine(2, v[2]),
                    machine(3, v[3]),
                    machine(4, v[4]),
                );
                let kind = if name == "STRAIGHT_TRAVERSE" {
                    Kind::Rapid
                } else {
                    Kind::Feed
                };
                moves.push(Canon {
                    kind,
                    end,
                    tolerance_mm,
                    line: index + 1,
                });
            }
            "ARC_FEED" if v.len() >= 8 => {
                let (u, w, n) = plane.axes();
                let mut e = [0.0; 3];
                e[u] = v[0];
                e[w] = v[1];
                e[n] = v[5];
                let end = Position::new(
                    machine(0, e[0]),
                    machine(1, e[1]),
                    machine(2, e[2]),
                    machine(3, v[6]),
                    machine(4, v[7]),
                );
                let center = (machine(u, v[2]), machine(w, v[3]));
                let rotation = v[4];
                let turns = rotation.abs().round() as u32;
                moves.push(Canon {
                    kind: Kind::Arc(plane, center, rotation < 0.0, turns),
                    end,
                    tolerance_mm,
                    line: index + 1,
                });
            }
            _ => {}
        }
    }
    Ok(moves)
}

fn ours(text: &str, block_delete: bool) -> Result<Vec<CanonicalMove>, String> {
    let config = GcodeConfig {
        block_delete,
        ..GcodeConfig::default()
    };
    let program = gcode::parse_program(text, &config).map_err(|e| e.to_string())?;
    Ok(program.moves().copied().collect())
}

fn as_canon(m: &CanonicalMove) -> Kind {
    match m.kind {
        MoveKind::Rapid => Kind::Rapid,
        MoveKind::Feed => Kind::Feed,
        MoveKind::Arc {
            plane,
            center,
            clockwise,
            turns,
        } => {
            let (u, v, _) = plane.axes();
            let c = [center.x, center.y, center.z];
            Kind::Arc(plane, (c[u], c[v]), clockwise, turns)
        }
    }
}

fn same_point(a: &Position, b: &Position, tol: f64) -> bool {
    [(a.x, b.x), (a.y, b.y), (a.z, b.z), (a.a, b.a), (a.b, b.b)]
        .iter()
        .all(|(p, q)| (p - q).abs() <= tol)
}

/// Moves that go nowhere (rs274 emits one for G49, for example) say nothing
/// about geometry; arcs are kept (a full circle ends where it starts).
fn drop_standstill<T>(moves: Vec<T>, end: impl Fn(&T) -> (Position, bool)) -> Vec<T> {
    let mut last = Position::ZERO;
    let mut kept = Vec::new();
    for m in moves {
        let (p, arc) = end(&m);
        if arc || !same_point(&p, &last, 1e-6) {
            kept.push(m);
        }
        last = p;
    }
    kept
}

/// Compares the two interpreters' moves; returns how many were compared.
fn compare(
    name: &str,
    ours_text: &str,
    rs274_text: &str,
    rs274: &Path,
    block_delete: bool,
) -> usize {
    let theirs = run_rs274(rs274, rs274_text, block_delete)
        .unwrap_or_else(|e| panic!("{name}: rs274 rejected it: {e}"));
    let mine =
        ours(ours_text, block_delete).unwrap_or_else(|e| panic!("{name}: we rejected it: {e}"));
    let theirs = drop_standstill(theirs, |c| (c.end, matches!(c.kind, Kind::Arc(..))));
    let mine = drop_standstill(mine, |m| (m.end, matches!(m.kind, MoveKind::Arc { .. })));
    assert_eq!(
        mine.len(),
        theirs.len(),
        "{name}: {} moves here, {} from rs274",
        mine.len(),
        theirs.len()
    );
    // Linear8AxisGCode.ngc moves only through KFLOP console comments.
    assert!(
        !mine.is_empty() || name.contains("Linear8"),
        "{name}: no moves"
    );
    for (m, t) in mine.iter().zip(&theirs) {
        let tol = t.tolerance_mm;
        let context = format!(
            "{name}: our line {} vs rs274 output line {}",
            m.line, t.line
        );
        assert!(
            same_point(&m.end, &t.end, tol),
            "{context}: end {:?} vs {:?}",
            m.end,
            t.end
        );
        match (as_canon(m), t.kind) {
            (Kind::Arc(p1, c1, cw1, n1), Kind::Arc(p2, c2, cw2, n2)) => {
                assert_eq!((p1, cw1, n1), (p2, cw2, n2), "{context}");
                assert!(
                    (c1.0 - c2.0).abs() <= tol && (c1.1 - c2.1).abs() <= tol,
                    "{context}: centre {c1:?} vs {c2:?}"
                );
            }
            (a, b) => assert_eq!(a, b, "{context}"),
        }
    }
    mine.len()
}

/// Rotary axes, R arcs in every plane, G91, G90.1, turns, G28/G30, G53,
/// G10 L2, G92: the rules beyond what the shared programs exercise.
const SYNTHETIC: &str = "G21 G90 G17 F500
G0 X10 Y5 Z2 A30 B-10
G1 X20 A45
G2 X30 Y15 R10
G3 X20 Y25 R-10 B5
G18 G2 X40 Z12 R15
G19 G3 Y40 Z2 J7.5 K-5
G17 G91 G1 X-5 Y-5 Z-1 A-5
G2 X10 Y0 I5 J0 P3
G90 G90.1 G3 X35 Y45 I35 J35
G91.1
G10 L2 P2 X100 Y-50 Z-20 A10
G55 G0 X1 Y1 Z1 A0
G92 X0 Y0
G1 X5 Y5
G53 G0 X0 Y0 Z50
G92.1
G54 G28 Z10
G30
G20 G0 X1 Y1 A-30
G2 X1.5 Y1.5 I0.5 J0
M2
";

#[test]
fn rs274_agrees_with_us_on_shared_programs() {
    let Some(rs274) = rs274() else { return };
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let mut compared = 0;
    let read = |name: &str| {
        let bytes = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        String::from_utf8_lossy(&bytes).into_owned()
    };
    for name in [
        "cncjs_parser_fixtures/circle.gcode",
        "cncjs_parser_fixtures/circle-inch.gcode",
        "cncjs_parser_fixtures/spaces.gcode",
        "kmotion/DynoMotion.ngc",
        "kmotion/FixtureOffsetsDemo.ngc",
        "kmotion/GlobalOffset.ngc",
        "kmotion/Helix.ngc",
        "kmotion/circleXY_XZ_YZ.ngc",
        "kmotion/Linear8AxisGCode.ngc",
        "kmotion/ear.ngc",
    ] {
        let text = read(name);
        compared += compare(name, &text, &text, &rs274, false);
    }
    // With the block-delete switch off (rs274's default; ours is on) the
    // "/G0X1" line runs. With it on, the program never leaves the origin.
    let text = read("kmotion/BlockDelete.ngc");
    compared += compare("kmotion/BlockDelete.ngc", &text, &text, &rs274, false);
    let on = run_rs274(&rs274, &text, true).unwrap();
    assert!(on.iter().all(|c| same_point(&c.end, &Position::ZERO, 1e-9)));
    let ours_on = ours(&text, true).unwrap();
    assert!(ours_on
        .iter()
        .all(|m| same_point(&m.end, &Position::ZERO, 1e-9)));
    // No F in the file: give both interpreters one.
    let text = format!("F100\n{}", read("kmotion/testG17G18G19.ngc"));
    compared += compare("kmotion/testG17G18G19.ngc", &text, &text, &rs274, false);
    // M100 is the cell's (KMotion's) code; rs274 without an INI knows no
    // user M-codes, so it gets the program without it.
    let text = read("kmotion/TESTCURVEOFTERROR3DEG.NC");
    let without_m100 = text.replace("M100", "");
    compared += compare(
        "kmotion/TESTCURVEOFTERROR3DEG.NC",
        &text,
        &without_m100,
        &rs274,
        false,
    );
    // ear.ngc alone has over 15 000.
    assert!(compared > 15_500, "only {compared} moves compared");
    println!("{compared} moves agree with rs274");
}

#[test]
fn rs274_agrees_with_us_on_rotary_axes_r_arcs_offsets_and_homing() {
    let Some(rs274) = rs274() else { return };
    let compared = compare("synthetic", SYNTHETIC, SYNTHETIC, &rs274, false);
    assert_eq!(compared, 17);
}

#[test]
fn rs274_and_we_reject_the_same_broken_arc() {
    let Some(rs274) = rs274() else { return };
    let text = "G21 G0 X-10 Y0\nG2 X10.35 Y0 I10 F100\nM2\n";
    assert!(run_rs274(&rs274, text, false).is_err());
    let e = ours(text, true).unwrap_err();
    assert!(
        e.starts_with("line 2: G2 arc end point is 0.350 mm off"),
        "{e}"
    );
}
