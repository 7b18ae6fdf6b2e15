//! LinuxCNC's standalone `rs274` (Debian package linuxcnc-uspace) as a
//! referee: run it, read its canonical calls back into machine mm / degrees,
//! and compare them with our interpreter's moves.
//!
//! `rs274 -g FILE` prints canonical calls on stdout ("   13 N2  STRAIGHT_TRAVERSE(x, y,
//! z, a, b, c)") and errors on stderr (then it exits 1). Coordinates are
//! program coordinates in the program's length units (USE_LENGTH_UNITS says
//! when they change) with four decimals; the offsets come as SET_G5X_OFFSET,
//! SET_G92_OFFSET, SET_XY_ROTATION and USE_TOOL_LENGTH_OFFSET calls in the
//! same units. The machine point is rot(p + G92) + G5x + tool offset, the
//! order of LinuxCNC's canonical layer (emccanon.cc). ARC_FEED(first_end,
//! second_end, first_axis, second_axis, rotation, axis_end_point, a, b, c)
//! names the plane's axes as in RS274/NGC (XY, ZX, YZ); its rotation is
//! −turns for G2, +turns for G3. rs274's tool table file is in inches.

#![allow(dead_code)]
// Five axes indexed together (program, offsets, result) read best as one loop.
#![allow(clippy::needless_range_loop)]

use std::path::Path;
use std::process::Command;

use mend_geometry::gcode::{CanonicalMove, MoveKind, Plane, Position, ToolTable};

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    Rapid,
    Feed,
    /// In-plane centre (u, v) in mm, clockwise, turns.
    Arc(Plane, (f64, f64), bool, u32),
}

#[derive(Debug, Clone, Copy)]
pub struct Canon {
    pub kind: Kind,
    pub end: Position,
    /// Allowed difference, mm: 1e-4 plus rs274's print rounding.
    pub tolerance_mm: f64,
    /// Line of rs274's output.
    pub line: usize,
}

/// What one rs274 run said.
#[derive(Debug, Clone)]
pub struct Run {
    pub moves: Vec<Canon>,
    /// The error it stopped with, if any (stderr, one line).
    pub error: Option<String>,
}

impl Run {
    pub fn accepted(&self) -> bool {
        self.error.is_none()
    }

    /// The error is only that the file ends without M2/M30 or `%`.
    pub fn only_missing_end(&self) -> bool {
        self.error
            .as_deref()
            .is_some_and(|e| e.contains("File ended with no percent sign"))
    }
}

/// Two rs274 processes at once can crash one of them (SIGBUS in its shared
/// memory, seen with the Debian 2.9 build), so callers take turns.
pub static RS274_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs rs274 on `file` (in `cwd`, with the tool table file if given).
/// `Err` only when it did not finish (a crash or the time limit).
pub fn run_file(
    rs274: &Path,
    file: &Path,
    cwd: &Path,
    tool_table: Option<&Path>,
    block_delete: bool,
) -> Result<Run, String> {
    let _turn = RS274_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    // A program that loops forever in rs274 must not hang the test.
    let mut cmd = Command::new("timeout");
    cmd.current_dir(cwd).arg("10").arg(rs274);
    if let Some(table) = tool_table {
        cmd.arg("-t").arg(table);
    }
    cmd.arg("-g");
    if block_delete {
        cmd.arg("-b");
    }
    let out = cmd
        .arg(file)
        .stdin(std::process::Stdio::null())
        .output()
        .map_err(|e| e.to_string())?;
    match out.status.code() {
        None => return Err(format!("rs274 did not finish: {}", out.status)),
        Some(124) => return Err("rs274 ran past 10 s".into()),
        Some(_) => {}
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && *l != "executing")
        .collect();
    let error = if errors.is_empty() && out.status.success() {
        None
    } else if errors.is_empty() {
        Some(format!("exit status {}", out.status))
    } else {
        Some(errors.join(" | "))
    };
    Ok(Run {
        moves: parse_canon(&String::from_utf8_lossy(&out.stdout)),
        error,
    })
}

/// Runs rs274 on program text (written to a temporary file).
pub fn run_text(
    rs274: &Path,
    text: &str,
    tool_table: Option<&ToolTable>,
    block_delete: bool,
) -> Result<Run, String> {
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let file = dir.path().join("program.ngc");
    std::fs::write(&file, text).map_err(|e| e.to_string())?;
    let table = match tool_table {
        Some(t) => {
            let path = dir.path().join("tools.tbl");
            std::fs::write(&path, tool_table_text(t)).map_err(|e| e.to_string())?;
            Some(path)
        }
        None => None,
    };
    run_file(rs274, &file, dir.path(), table.as_deref(), block_delete)
}

/// The table as an rs274 tool file (inches; D is the diameter).
pub fn tool_table_text(table: &ToolTable) -> String {
    table
        .0
        .iter()
        .map(|(n, t)| {
            format!(
                "T{n} P{n} X{:.8} Z{:.8} D{:.8}\n",
                t.x_offset_mm / 25.4,
                t.length_mm / 25.4,
                t.diameter_mm / 25.4
            )
        })
        .collect()
}

fn numbers(args: &str) -> Vec<f64> {
    args.split([',', ' '])
        .filter_map(|a| a.trim().parse::<f64>().ok())
        .collect()
}

/// rs274's canonical calls → moves in machine mm / degrees.
pub fn parse_canon(stdout: &str) -> Vec<Canon> {
    let mut scale = 1.0;
    // Offsets in mm (degrees for A/B), converted when printed.
    let mut g5x = [0.0; 5];
    let mut g92 = [0.0; 5];
    let mut tool = [0.0; 5];
    let mut rotation_deg = 0.0_f64;
    let mut plane = Plane::Xy;
    let mut moves = Vec::new();
    for (index, line) in stdout.lines().enumerate() {
        let Some(open) = line.find('(') else { continue };
        let name = line[..open].split_whitespace().last().unwrap_or("");
        let args = line[open + 1..].trim_end().trim_end_matches(')');
        let v = numbers(args);
        let mm = |i: usize, p: f64| if i < 3 { p * scale } else { p };
        let to_machine = |p: [f64; 5]| -> Position {
            let mut q = [0.0; 5];
            for i in 0..5 {
                q[i] = mm(i, p[i]) + g92[i];
            }
            let (s, c) = rotation_deg.to_radians().sin_cos();
            let (x, y) = (q[0] * c - q[1] * s, q[0] * s + q[1] * c);
            q[0] = x;
            q[1] = y;
            for i in 0..5 {
                q[i] += g5x[i] + tool[i];
            }
            Position::new(q[0], q[1], q[2], q[3], q[4])
        };
        let nonzero = |o: &[f64; 5]| o.iter().any(|&x| x != 0.0);
        let terms = 1.0
            + f64::from(u8::from(nonzero(&g5x)))
            + f64::from(u8::from(nonzero(&g92)))
            + f64::from(u8::from(nonzero(&tool)));
        let tolerance_mm =
            1e-4 + terms * 0.00005 * scale * if rotation_deg != 0.0 { 2.0 } else { 1.0 };
        let set = |o: &mut [f64; 5], v: &[f64]| {
            for i in 0..5 {
                o[i] = if i < 3 { v[i] * scale } else { v[i] };
            }
        };
        match name {
            "USE_LENGTH_UNITS" => {
                scale = if args.contains("INCHES") { 25.4 } else { 1.0 };
            }
            "SET_G5X_OFFSET" if v.len() >= 6 => set(&mut g5x, &v[1..]),
            "SET_G92_OFFSET" if v.len() >= 5 => set(&mut g92, &v),
            "USE_TOOL_LENGTH_OFFSET" if v.len() >= 5 => set(&mut tool, &v),
            "SET_XY_ROTATION" if !v.is_empty() => rotation_deg = v[0],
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
                let end = to_machine([v[0], v[1], v[2], v[3], v[4]]);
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
                let mut e = [0.0; 5];
                e[u] = v[0];
                e[w] = v[1];
                e[n] = v[5];
                e[3] = v[6];
                e[4] = v[7];
                let end = to_machine(e);
                let mut c = e;
                c[u] = v[2];
                c[w] = v[3];
                let c = to_machine(c);
                let rotation = v[4];
                let turns = rotation.abs().round() as u32;
                moves.push(Canon {
                    kind: Kind::Arc(plane, (c.get_axis(u), c.get_axis(w)), rotation < 0.0, turns),
                    end,
                    tolerance_mm,
                    line: index + 1,
                });
            }
            _ => {}
        }
    }
    moves
}

trait AxisGet {
    fn get_axis(&self, i: usize) -> f64;
}

impl AxisGet for Position {
    fn get_axis(&self, i: usize) -> f64 {
        [self.x, self.y, self.z, self.a, self.b][i]
    }
}

pub fn as_canon(m: &CanonicalMove) -> Kind {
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

pub fn same_point(a: &Position, b: &Position, tol: f64) -> bool {
    [(a.x, b.x), (a.y, b.y), (a.z, b.z), (a.a, b.a), (a.b, b.b)]
        .iter()
        .all(|(p, q)| (p - q).abs() <= tol)
}

/// Moves that go nowhere (rs274 emits some around tool changes and G49)
/// say nothing about geometry; arcs are kept (a full circle ends where it
/// starts).
pub fn drop_standstill<T>(
    moves: Vec<T>,
    start: Position,
    end: impl Fn(&T) -> (Position, bool),
) -> Vec<T> {
    let mut last = start;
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

/// Our moves against rs274's, both with standstills dropped: the count,
/// each end point and each arc's plane, direction, turns and centre.
/// Returns how many were compared, or the first difference.
pub fn compare_moves(mine: &[CanonicalMove], theirs: &[Canon]) -> Result<usize, String> {
    let mine = drop_standstill(mine.to_vec(), Position::ZERO, |m| {
        (m.end, matches!(m.kind, MoveKind::Arc { .. }))
    });
    let theirs = drop_standstill(theirs.to_vec(), Position::ZERO, |c| {
        (c.end, matches!(c.kind, Kind::Arc(..)))
    });
    for (m, t) in mine.iter().zip(&theirs) {
        let tol = t.tolerance_mm;
        let context = format!("our line {} vs rs274 output line {}", m.line, t.line);
        if !same_point(&m.end, &t.end, tol) {
            return Err(format!("{context}: end {:?} vs {:?}", m.end, t.end));
        }
        match (as_canon(m), t.kind) {
            (Kind::Arc(p1, c1, cw1, n1), Kind::Arc(p2, c2, cw2, n2)) => {
                if (p1, cw1, n1) != (p2, cw2, n2) {
                    return Err(format!(
                        "{context}: arc {p1:?} cw {cw1} turns {n1} vs {p2:?} cw {cw2} turns {n2}"
                    ));
                }
                if (c1.0 - c2.0).abs() > tol || (c1.1 - c2.1).abs() > tol {
                    return Err(format!("{context}: centre {c1:?} vs {c2:?}"));
                }
            }
            (a, b) if a != b => return Err(format!("{context}: {a:?} vs {b:?}")),
            _ => {}
        }
    }
    if mine.len() != theirs.len() {
        return Err(format!(
            "{} moves here, {} from rs274",
            mine.len(),
            theirs.len()
        ));
    }
    Ok(mine.len())
}
