//! Every program the toolpath step emits for the generated cases must be
//! accepted by LinuxCNC's standalone `rs274 -g` (Debian linuxcnc-uspace), an
//! independent RS274/NGC interpreter, and its canonical moves must agree
//! with what our parser reads from the same text. rs274 knows none of the
//! cell's M100–M119, so those become comments first (issue 5). The method
//! is `gcode_rs274.rs`'s; see there for rs274's output format.

use std::path::{Path, PathBuf};
use std::process::Command;

use mend_geometry::gcode::{self, MoveKind, Position};
use mend_geometry::toolpath::cases::{pocket_case, Face, PocketSpec};
use mend_geometry::toolpath::{plan_and_verify, ToolpathConfig};

fn rs274() -> Option<PathBuf> {
    mendcell_test_support::program_on_path("rs274", "apt-get install linuxcnc-uspace")
}

/// Two rs274 processes at once can crash one (see gcode_rs274.rs).
static RS274_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[derive(Debug, Clone, Copy, PartialEq)]
struct Canon {
    rapid: bool,
    end: Position,
}

/// rs274's straight moves in machine mm (G5X offsets added back).
fn run_rs274(rs274: &Path, text: &str) -> Result<Vec<Canon>, String> {
    let _turn = RS274_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let file = dir.path().join("program.ngc");
    std::fs::write(&file, text).map_err(|e| e.to_string())?;
    let out = Command::new(rs274)
        .current_dir(dir.path())
        .arg("-g")
        .arg(&file)
        .output()
        .map_err(|e| e.to_string())?;
    if out.status.code().is_none() {
        return Err(format!("rs274 did not finish: {}", out.status));
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.trim().is_empty() && l.trim() != "executing")
        .collect();
    if !errors.is_empty() || out.status.code() != Some(0) {
        return Err(format!(
            "exit {:?}: {}",
            out.status.code(),
            errors.join(" | ")
        ));
    }
    let mut g5x = [0.0; 6];
    let mut moves = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Some(open) = line.find('(') else { continue };
        let name = line[..open].split_whitespace().last().unwrap_or("");
        let args = line[open + 1..].trim_end().trim_end_matches(')');
        let v: Vec<f64> = args
            .split(',')
            .filter_map(|a| a.trim().parse().ok())
            .collect();
        match name {
            "USE_LENGTH_UNITS" if args.contains("INCHES") => {
                return Err("switched to inches".into())
            }
            "SET_G5X_OFFSET" if v.len() >= 7 => g5x.copy_from_slice(&v[1..7]),
            "STRAIGHT_TRAVERSE" | "STRAIGHT_FEED" if v.len() >= 5 => moves.push(Canon {
                rapid: name == "STRAIGHT_TRAVERSE",
                end: Position::new(
                    v[0] + g5x[0],
                    v[1] + g5x[1],
                    v[2] + g5x[2],
                    v[3] + g5x[3],
                    v[4] + g5x[4],
                ),
            }),
            // The post's arcs are level runs in G17: ARC_FEED(x, y, cx, cy,
            // turns, z, a, b, c, …) ends at (x, y, z, a, b).
            "SELECT_PLANE" if !args.contains("XY") => {
                return Err(format!("the post selects another plane: {args}"))
            }
            "ARC_FEED" if v.len() >= 8 => moves.push(Canon {
                rapid: false,
                end: Position::new(
                    v[0] + g5x[0],
                    v[1] + g5x[1],
                    v[5] + g5x[2],
                    v[6] + g5x[3],
                    v[7] + g5x[4],
                ),
            }),
            _ => {}
        }
    }
    Ok(moves)
}

/// The program as rs274 gets it: the cell's own M-codes become comments.
fn without_cell_codes(text: &str) -> String {
    text.lines()
        .map(|line| {
            let code = line.split_whitespace().next().unwrap_or("");
            let cell = code
                .strip_prefix('M')
                .and_then(|n| n.parse::<u32>().ok())
                .is_some_and(|n| (100..=119).contains(&n));
            if cell {
                format!("({})", line.replace(['(', ')'], " "))
            } else {
                line.to_owned()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

fn drop_standstill(moves: Vec<Canon>) -> Vec<Canon> {
    let mut last: Option<Position> = None;
    let mut kept = Vec::new();
    for m in moves {
        let same = last.is_some_and(|p| {
            [
                (p.x, m.end.x),
                (p.y, m.end.y),
                (p.z, m.end.z),
                (p.a, m.end.a),
                (p.b, m.end.b),
            ]
            .iter()
            .all(|(a, b)| (a - b).abs() < 1e-6)
        });
        if !same {
            kept.push(m);
        }
        last = Some(m.end);
    }
    kept
}

/// rs274 accepts `text` (with `prefix` for the controller's offsets) and
/// agrees with our parser move by move; returns the number compared.
fn agree(name: &str, text: &str, prefix: &str, cfg: &ToolpathConfig, rs274: &Path) -> usize {
    let theirs = run_rs274(rs274, &format!("{prefix}{}", without_cell_codes(text)))
        .unwrap_or_else(|e| panic!("{name}: rs274 rejected it: {e}"));
    let ours =
        gcode::parse_program(text, &cfg.gcode_config()).unwrap_or_else(|e| panic!("{name}: {e}"));
    let ours: Vec<Canon> = ours
        .moves()
        .map(|m| Canon {
            rapid: m.kind == MoveKind::Rapid,
            end: m.end,
        })
        .collect();
    let (theirs, ours) = (drop_standstill(theirs), drop_standstill(ours));
    assert_eq!(
        ours.len(),
        theirs.len(),
        "{name}: {} moves here, {} from rs274",
        ours.len(),
        theirs.len()
    );
    for (k, (m, t)) in ours.iter().zip(&theirs).enumerate() {
        assert_eq!(m.rapid, t.rapid, "{name}: move {k}");
        let d = [
            (m.end.x, t.end.x),
            (m.end.y, t.end.y),
            (m.end.z, t.end.z),
            (m.end.a, t.end.a),
            (m.end.b, t.end.b),
        ];
        assert!(
            d.iter().all(|(a, b)| (a - b).abs() <= 2e-4),
            "{name}: move {k}: {:?} vs {:?}",
            m.end,
            t.end
        );
    }
    ours.len()
}

#[test]
fn rs274_accepts_and_agrees_with_every_toolpath_program() {
    let Some(rs274) = rs274() else { return };
    let mut compared = 0;
    for (face, label) in [(Face::Top, "top"), (Face::Side, "side")] {
        let case = pocket_case(face, &PocketSpec::default());
        // Default offsets, and offsets the controller holds (G10 L2 tells rs274).
        let mut shifted = ToolpathConfig::default();
        shifted.post.mill_offset_mm = [12.5, -4.0, 3.25];
        shifted.post.torch_offset_mm = [-30.0, 2.0, 55.0];
        let prefix = "G10 L2 P2 X12.5 Y-4 Z3.25\nG10 L2 P6 X-30 Y2 Z55\n";
        for (cfg, prefix) in [(ToolpathConfig::default(), ""), (shifted, prefix)] {
            let out = plan_and_verify(
                &case.prepared,
                std::slice::from_ref(&case.region),
                &case.stock,
                &cfg,
            )
            .unwrap_or_else(|e| panic!("{label}: {e}"));
            assert!(
                out.verify.failures().is_empty(),
                "{label}: {:?}",
                out.verify.failures()
            );
            compared += agree(
                &format!("{label} mill.nc"),
                &out.mill_nc,
                prefix,
                &cfg,
                &rs274,
            );
            compared += agree(
                &format!("{label} deposit.nc"),
                &out.deposit_nc,
                prefix,
                &cfg,
                &rs274,
            );
        }
    }
    assert!(compared > 2000, "only {compared} moves compared");
    println!("{compared} toolpath moves agree with rs274");
}
