//! Every G-code program we can find that someone else wrote — LinuxCNC's
//! example and interpreter-test programs (Debian linuxcnc-uspace) and the
//! shared KMotion / cncjs programs — through our interpreter and through
//! LinuxCNC's `rs274`, compared on acceptance and, where both run a
//! program, move by move. Prints the agreement table and every
//! disagreement; fails below the bar on the programs without O-words,
//! `#<named>` parameters and `[expressions]`, on any accepted program whose
//! moves differ from rs274's, and on any program we accept with fewer
//! moves than rs274 ran before it stopped.

mod rs274;

use std::path::{Path, PathBuf};

use mend_geometry::gcode::{self, GcodeConfig, Tool, ToolTable};

/// Where Debian puts LinuxCNC's programs.
const DEBIAN_DIRS: [&str; 2] = [
    "/usr/share/linuxcnc/ncfiles",
    "/usr/share/doc/linuxcnc/examples",
];
/// Programs whose moves differ from rs274's for a reason of rs274's own,
/// with that reason (printed, not failed).
const KNOWN_MOVE_DIFFERENCES: &[(&str, &str)] = &[(
    "skeleton.ngc",
    "T1 M6 G43 H1 on one line: rs274's standalone canon re-reads the position after M6 \
     as program coordinates of the new offset, so its spindle jumps up by the tool length; \
     a real controller (and we) keep the spindle where it is",
)];

/// Acceptance agreement held on the programs without O-words, named
/// parameters and expressions. The goal is 95 %; today's 80.7 % (the
/// missing constructs are listed in the README's G-code section) is held
/// as a floor, so a program that stops agreeing fails here.
const FLOOR: f64 = 0.80;
const GOAL: f64 = 0.95;

fn programs_under(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    // Symbolic links are skipped: Debian links the same nc_files folder
    // into many sample configurations.
    let mut entries: Vec<(PathBuf, std::fs::FileType)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_type().ok().map(|t| (e.path(), t)))
        .filter(|(_, t)| !t.is_symlink())
        .collect();
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    for (path, kind) in entries {
        if kind.is_dir() {
            programs_under(&path, out);
        } else {
            let ext = path
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("")
                .to_ascii_lowercase();
            if matches!(ext.as_str(), "ngc" | "nc" | "gcode") {
                out.push(path);
            }
        }
    }
}

/// The text outside `( … )` and `;` comments.
fn code_only(text: &str) -> String {
    let mut out = String::new();
    for line in text.lines() {
        let mut depth = false;
        for c in line.chars() {
            match c {
                '(' => depth = true,
                ')' => depth = false,
                ';' if !depth => break,
                c if !depth => out.push(c),
                _ => {}
            }
        }
        out.push('\n');
    }
    out
}

/// Uses LinuxCNC's language beyond plain words: O-words, named parameters
/// or expressions.
fn extended(text: &str) -> bool {
    let code = code_only(text);
    code.contains("#<")
        || code.contains('[')
        || code.lines().any(|l| {
            let l = l.trim_start().trim_start_matches('/').trim_start();
            let l = if l.starts_with(['N', 'n']) {
                l[1..]
                    .trim_start_matches(|c: char| c.is_ascii_digit())
                    .trim_start()
            } else {
                l
            };
            // An O-word with a keyword (o100 sub, o<x> call); a bare
            // program number "O0001" is not flow control.
            l.starts_with(['O', 'o']) && {
                let rest = l[1..].trim_start();
                rest.starts_with('<')
                    || rest
                        .trim_start_matches(|c: char| c.is_ascii_digit())
                        .trim_start()
                        .starts_with(|c: char| c.is_ascii_alphabetic())
            }
        })
}

/// Tools 0–99: lengths 2.54 mm × number (exact in rs274's inch table),
/// diameter 0 (cutter compensation with a real radius is refused here; see
/// README "G-code").
fn tool_table() -> ToolTable {
    let mut table = ToolTable::default();
    for n in 0..100u32 {
        table.insert(
            n,
            Tool {
                length_mm: 2.54 * f64::from(n),
                x_offset_mm: 0.0,
                diameter_mm: 0.0,
            },
        );
    }
    table
}

#[derive(Default)]
struct Tally {
    both_ok: usize,
    both_refuse: usize,
    only_we_refuse: usize,
    only_rs274_refuses: usize,
}

impl Tally {
    fn total(&self) -> usize {
        self.both_ok + self.both_refuse + self.only_we_refuse + self.only_rs274_refuses
    }

    fn agreement(&self) -> f64 {
        (self.both_ok + self.both_refuse) as f64 / self.total().max(1) as f64
    }
}

#[test]
fn linuxcnc_and_shared_programs_agree_with_rs274() {
    let Some(rs274_path) =
        mendcell_test_support::program_on_path("rs274", "apt-get install linuxcnc-uspace")
    else {
        return;
    };
    let mut files = Vec::new();
    for dir in DEBIAN_DIRS {
        programs_under(Path::new(dir), &mut files);
    }
    let debian = files.len();
    if let Some(shared) = mendcell_test_support::shared_data_subdir("gcode") {
        programs_under(&shared, &mut files);
    }
    assert!(
        debian > 200,
        "only {debian} programs under {DEBIAN_DIRS:?}: is linuxcnc-uspace installed completely?"
    );
    let table = tool_table();
    let table_dir = tempfile::tempdir().unwrap();
    let table_file = table_dir.path().join("corpus.tbl");
    std::fs::write(&table_file, rs274::tool_table_text(&table)).unwrap();
    let config = GcodeConfig {
        // rs274's default: the block-delete switch is off.
        block_delete: false,
        tools: table,
        ..GcodeConfig::default()
    };

    let mut simple = Tally::default();
    let mut rest = Tally::default();
    let mut disagreements = Vec::new();
    let mut move_failures = Vec::new();
    let mut fewer_moves = Vec::new();
    let mut compared_moves = 0;
    for path in &files {
        let name = path.display().to_string();
        let text = String::from_utf8_lossy(&std::fs::read(path).unwrap()).into_owned();
        let is_extended = extended(&text);
        let cwd = path.parent().unwrap_or(Path::new("."));
        let theirs = match rs274::run_file(&rs274_path, path, cwd, Some(&table_file), false) {
            Ok(run) => run,
            Err(e) => {
                // A crash or hang of the referee says nothing about us.
                println!("{name}: rs274 did not finish ({e}); left out");
                continue;
            }
        };
        let ours = gcode::parse_program(&text, &config);
        let tally = if is_extended { &mut rest } else { &mut simple };
        // A program without M2/M30 or closing %: rs274 refuses it, we run
        // it with a warning. Same verdict on everything else.
        let rs274_ok = theirs.accepted()
            || (theirs.only_missing_end() && ours.as_ref().is_ok_and(|p| !p.warnings.is_empty()));
        match (&ours, rs274_ok) {
            (Ok(_), true) => tally.both_ok += 1,
            (Err(_), false) => tally.both_refuse += 1,
            (Err(e), true) => {
                tally.only_we_refuse += 1;
                disagreements.push(format!(
                    "  {}{name}: we refuse ({e}), rs274 runs it",
                    if is_extended { "[ext] " } else { "" }
                ));
            }
            (Ok(p), false) => {
                tally.only_rs274_refuses += 1;
                disagreements.push(format!(
                    "  {}{name}: we run it ({} moves), rs274 refuses: {}",
                    if is_extended { "[ext] " } else { "" },
                    p.moves().count(),
                    theirs.error.as_deref().unwrap_or("")
                ));
            }
        }
        if let Ok(program) = &ours {
            let mine: Vec<_> = program.moves().copied().collect();
            if rs274_ok {
                match rs274::compare_moves(&mine, &theirs.moves) {
                    Ok(n) => compared_moves += n,
                    Err(e) => match KNOWN_MOVE_DIFFERENCES
                        .iter()
                        .find(|(file, _)| name.ends_with(&format!("/{file}")))
                    {
                        Some((_, why)) => println!("known move difference: {name}: {e} ({why})"),
                        None => move_failures.push(format!("  {name}: {e}")),
                    },
                }
            } else {
                // rs274 stopped at an error; it must not have run more than we report.
                let ours_n = rs274::drop_standstill(mine, Default::default(), |m| {
                    (m.end, matches!(m.kind, gcode::MoveKind::Arc { .. }))
                })
                .len();
                let theirs_n =
                    rs274::drop_standstill(theirs.moves.clone(), Default::default(), |c| {
                        (c.end, matches!(c.kind, rs274::Kind::Arc(..)))
                    })
                    .len();
                if ours_n < theirs_n {
                    fewer_moves.push(format!(
                        "  {name}: we report {ours_n} moves, rs274 ran {theirs_n} before its error"
                    ));
                }
            }
        }
    }

    println!(
        "G-code corpus: {} programs ({debian} from Debian linuxcnc-uspace)",
        files.len()
    );
    println!(
        "{:<44} {:>5} {:>5} {:>8} {:>8} {:>8} {:>9}",
        "set", "total", "both", "both", "only we", "only", "agreement"
    );
    println!(
        "{:<44} {:>5} {:>5} {:>8} {:>8} {:>8} {:>9}",
        "", "", "run", "refuse", "refuse", "rs274", ""
    );
    for (label, t) in [
        ("no O-words, #<named> or [expressions]", &simple),
        ("with O-words, #<named> or [expressions]", &rest),
    ] {
        println!(
            "{label:<44} {:>5} {:>5} {:>8} {:>8} {:>8} {:>8.1}%",
            t.total(),
            t.both_ok,
            t.both_refuse,
            t.only_we_refuse,
            t.only_rs274_refuses,
            100.0 * t.agreement()
        );
    }
    println!("{compared_moves} moves compared with rs274's canonical output");
    println!("disagreements on acceptance ({}):", disagreements.len());
    for d in &disagreements {
        println!("{d}");
    }
    assert!(
        move_failures.is_empty(),
        "programs both run whose moves differ from rs274's:\n{}",
        move_failures.join("\n")
    );
    assert!(
        fewer_moves.is_empty(),
        "programs we accept with fewer moves than rs274 ran:\n{}",
        fewer_moves.join("\n")
    );
    assert!(
        simple.total() >= 40,
        "only {} plain programs",
        simple.total()
    );
    println!(
        "plain programs: acceptance agrees on {:.1}% (goal {:.0}%, floor {:.0}%)",
        100.0 * simple.agreement(),
        100.0 * GOAL,
        100.0 * FLOOR
    );
    assert!(
        simple.agreement() >= FLOOR,
        "acceptance agrees with rs274 on {:.1}% of the plain programs, below the {:.0}% floor",
        100.0 * simple.agreement(),
        100.0 * FLOOR
    );
}
