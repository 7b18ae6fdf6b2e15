//! Our interpreter against LinuxCNC's `rs274` on what the tool table,
//! cutter radius compensation, rotated offsets and subprograms do, with real
//! tool lengths and diameters given to both.

mod rs274;

use std::path::{Path, PathBuf};

use mend_geometry::gcode::{self, GcodeConfig, Tool, ToolTable};

fn rs274() -> Option<PathBuf> {
    mendcell_test_support::program_on_path("rs274", "apt-get install linuxcnc-uspace")
}

/// Tools with real lengths and diameters, the same for both interpreters.
fn table() -> ToolTable {
    let mut t = ToolTable::default();
    for (n, length_mm, diameter_mm) in [
        (1, 25.4, 6.35),
        (2, 12.7, 0.0),
        (3, 50.8, 3.175),
        (4, 5.08, 25.4),
    ] {
        t.insert(
            n,
            Tool {
                length_mm,
                x_offset_mm: 0.0,
                diameter_mm,
            },
        );
    }
    t
}

/// Both interpreters on `text` with `table()`: the moves must agree.
fn agree_with_table(rs274_path: &Path, name: &str, text: &str) -> usize {
    let theirs = rs274::run_text(rs274_path, text, Some(&table()), false)
        .unwrap_or_else(|e| panic!("{name}: rs274 did not run: {e}"));
    assert!(
        theirs.accepted() || theirs.only_missing_end(),
        "{name}: rs274 refused it: {:?}",
        theirs.error
    );
    let config = GcodeConfig {
        block_delete: false,
        tools: table(),
        ..GcodeConfig::default()
    };
    let mine = gcode::parse_program(text, &config)
        .unwrap_or_else(|e| panic!("{name}: we refused it: {e}"));
    let mine: Vec<_> = mine.moves().copied().collect();
    rs274::compare_moves(&mine, &theirs.moves).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Programs exercising what the tool table, cutter compensation, rotated
/// offsets and subprograms do, written for this test.
const TABLE_PROGRAMS: &[(&str, &str)] = &[
    (
        "tool lengths",
        "G21 T1 M6 G43\nG0 X1 Z0\nG43 H3\nG0 X2\nG49\nG0 X3\nG43.1 Z2.5\nG0 X4\n\
         G43.2 H2\nG0 Z1\nG43\nG0 X5\nG10 L1 P2 Z7\nG43 H2\nG0 Z0\nG10 L10 P2 Z5\n\
         G43 H2\nG0 X0\nG10 L11 P3 Z1\nG43 H3\nG0 Z0\nM2\n",
    ),
    (
        "rotation and offsets",
        "G21 G0 X10 Y5\nG10 L2 P1 X3 Y4 R30\nG0 X1 Y0\nG91 G0 X1\nG90\nG92 X0 Y0\n\
         G0 X1 Y1\nG10 L20 P1 X0 Y0\nG0 X2 Y2\nG2 X4 Y2 I1 J0 F100\nG10 L2 P2 X-5 R-45\n\
         G55 G1 X1 Y1\nG3 X1 Y3 R1\nG92.2\nG0 X0 Y0\nG92.3\nG0 X0 Y0\nG92.1\nG52 X2 Z1\n\
         G0 X0 Y0 Z0\nG52 X0\nG0 X1\nM2\n",
    ),
    (
        "subprograms",
        "G20 G0 X0 Y0 Z0\nM98 P100 L3\nG0 X2\nM98 P200\nM2\nO100\nF40\nG91 G1 X0.5\nG90\nM99\n\
         O200\nM98 P100 L2\nG0 Y1\nM99\n",
    ),
    (
        "compensation outside a square, left",
        "G21 F100\nG0 X-10 Y-10\nG41 D1\nG1 X0 Y0\nG1 X20\nG1 Y20\nG1 X0\nG1 Y0\nG40\nG0 X-10 Y-10\nM2\n",
    ),
    (
        "compensation outside a square, right",
        "G21 F100\nG0 X-10 Y-10\nG42 D3\nG1 X0 Y0\nG1 Y20\nG1 X20\nG1 Y0\nG1 X0\nG40\nG0 X-10 Y-10\nM2\n",
    ),
    (
        "compensation inside a pocket with round corners",
        "G21 F100\nG0 X10 Y10\nG41 D1\nG1 X10 Y0\nG1 X40\nG3 X50 Y10 R10\nG1 Y40\n\
         G3 X40 Y50 I-10 J0\nG1 X10\nG3 X0 Y40 I0 J-10\nG1 Y10\nG3 X10 Y0 R10\nG1 X20\nG40\nG0 X25 Y25\nM2\n",
    ),
    (
        "compensation around convex arcs and a Z move",
        "G21 F100\nG0 X-20 Y-20\nG42 D1\nG1 X0 Y0\nG1 Z-1\nG2 X20 Y0 R10\nG1 X30 Y10\n\
         G2 X30 Y30 I0 J10\nG1 X0 Y30\nG3 X0 Y10 R10\nG40\nG1 X-20 Y-20\nM2\n",
    ),
    (
        "compensation in the XZ plane, inches",
        "G20 G18 F10\nG0 X-1 Z-1\nG41 D3\nG1 X0 Z0\nG1 Z2\nG2 X1 Z3 R1\nG1 X2\nG40\nG0 X3 Z3\nM2\n",
    ),
];

#[test]
fn rs274_agrees_on_tool_table_compensation_rotation_and_subprograms() {
    let Some(rs274) = rs274() else { return };
    let mut compared = 0;
    for (name, text) in TABLE_PROGRAMS {
        let n = agree_with_table(&rs274, name, text);
        assert!(n >= 3, "{name}: only {n} moves");
        compared += n;
    }
    println!("{compared} moves agree with rs274");
}

/// LinuxCNC's own cutter-compensation examples, with real tool diameters.
#[test]
fn rs274_agrees_on_linuxcnc_compensation_examples() {
    let Some(rs274) = rs274() else { return };
    let dir = Path::new("/usr/share/linuxcnc/ncfiles");
    let mut compared = 0;
    for name in ["comp.ngc", "comp-g1.ngc", "comp311.ngc"] {
        let path = dir.join(name);
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e}; is linuxcnc-uspace installed?", path.display()));
        compared += agree_with_table(&rs274, name, &text);
    }
    assert!(compared > 50, "only {compared} moves");
    println!("{compared} moves agree with rs274");
}
