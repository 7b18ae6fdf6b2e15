//! Tests of the G-code front end: one per rule, then every shared program.

use std::path::PathBuf;

use proptest::prelude::*;

use super::*;

fn parse(text: &str) -> Result<Program, GcodeError> {
    parse_program(text, &GcodeConfig::default())
}

fn ok(text: &str) -> Program {
    match parse(text) {
        Ok(p) => p,
        Err(e) => panic!("{text:?} should parse: {e}"),
    }
}

fn err(text: &str) -> GcodeError {
    match parse(text) {
        Ok(p) => panic!("{text:?} should fail, got {p:?}"),
        Err(e) => e,
    }
}

fn moves(p: &Program) -> Vec<CanonicalMove> {
    p.moves().copied().collect()
}

fn last_end(p: &Program) -> Position {
    p.moves().last().map(|m| m.end).expect("a move")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

fn assert_pos(p: Position, x: f64, y: f64, z: f64, a: f64, b: f64) {
    assert!(
        close(p.x, x) && close(p.y, y) && close(p.z, z) && close(p.a, a) && close(p.b, b),
        "{p:?} != ({x}, {y}, {z}, {a}, {b})"
    );
}

fn center_of(m: &CanonicalMove) -> crate::math::Point3 {
    match m.kind {
        MoveKind::Arc { center, .. } => center,
        other => panic!("not an arc: {other:?}"),
    }
}

// ---------------------------------------------------------------- lexing

#[test]
fn packed_words_parse() {
    let p = ok("G1X10Y-2.5F300");
    let m = moves(&p);
    assert_eq!(m.len(), 1);
    assert_eq!(m[0].kind, MoveKind::Feed);
    assert_pos(m[0].end, 10.0, -2.5, 0.0, 0.0, 0.0);
    assert_eq!(m[0].feed_mm_per_min, Some(300.0));
}

#[test]
fn spaced_values_and_lower_case_parse() {
    let a = ok("G0 X -5 Y 0 Z 0 F 200");
    let b = ok("g0x-5y0z0f200");
    assert_eq!(a, b);
    assert_pos(last_end(&a), -5.0, 0.0, 0.0, 0.0, 0.0);
    // RS274/NGC ignores spaces inside a number.
    assert_pos(last_end(&ok("G0 X1 0.5")), 10.5, 0.0, 0.0, 0.0, 0.0);
}

#[test]
fn numbers_with_leading_or_trailing_point_and_plus_sign() {
    assert_pos(
        last_end(&ok("G0 X.5 Y-.25 Z+3.")),
        0.5,
        -0.25,
        3.0,
        0.0,
        0.0,
    );
    let e = err("G0 X1.2.3");
    assert!(matches!(e.kind, GcodeErrorKind::BadNumber { .. }), "{e}");
    let huge = format!("G0 X1{}", "0".repeat(400));
    assert!(matches!(err(&huge).kind, GcodeErrorKind::BadNumber { .. }));
    let e = err("G0 X");
    assert_eq!(e.kind, GcodeErrorKind::MissingValue { letter: 'X' });
}

#[test]
fn comments_are_ignored_and_unclosed_ones_are_errors() {
    let p = ok("(start) G0 (mid) X1 ; the rest (is ignored\nG0 Y2 (A B)");
    let _ = p;
    let e = err("G0 X1\nG0 (never closed X2");
    assert_eq!(e.line, 2);
    assert!(e.to_string().contains("not closed"), "{e}");
    let p = ok("(only a comment)\n; another\n\nG0 X3");
    assert_pos(last_end(&p), 3.0, 0.0, 0.0, 0.0, 0.0);
}

#[test]
fn nested_comment_is_an_error() {
    let e = err("G0 X1 (outer (inner) )");
    assert!(e.to_string().contains("do not nest"), "{e}");
}

#[test]
fn block_delete_skips_or_keeps_the_line() {
    let text = "G0 X0\n/G0 X1\nG0 Y2";
    let p = ok(text);
    assert_eq!(p.moves().count(), 2);
    assert_pos(last_end(&p), 0.0, 2.0, 0.0, 0.0, 0.0);
    let config = GcodeConfig {
        block_delete: false,
        ..GcodeConfig::default()
    };
    let p = parse_program(text, &config).unwrap();
    assert_eq!(p.moves().count(), 3);
    assert_pos(p.moves().nth(1).unwrap().end, 1.0, 0.0, 0.0, 0.0, 0.0);
}

#[test]
fn line_numbers_are_stripped_and_must_come_first() {
    let p = ok("N10 G0 X1\nN20G1X2F100");
    assert_eq!(p.moves().count(), 2);
    let e = err("G0 N10 X1");
    assert_eq!(e.line, 1);
    assert!(
        e.to_string().contains("N line number must be the first"),
        "{e}"
    );
}

#[test]
fn checksums_are_verified() {
    // XOR of "N3 G0 X1" is computed here rather than trusted.
    let body = "N3 G0 X1";
    let sum = body.bytes().fold(0u8, |a, b| a ^ b);
    let p = ok(&format!("{body}*{sum} ; sent by a RepRap host"));
    assert_pos(last_end(&p), 1.0, 0.0, 0.0, 0.0, 0.0);
    let e = err(&format!("G0 X0\n{body}*{}", sum ^ 1));
    assert_eq!(e.line, 2);
    assert_eq!(
        e.kind,
        GcodeErrorKind::Checksum {
            given: u32::from(sum ^ 1),
            computed: u32::from(sum)
        }
    );
    let e = err("G0 X1*");
    assert!(e.to_string().contains("checksum"), "{e}");
}

#[test]
fn percent_delimits_the_program() {
    // Opened on its first line, closed by the next %; comments after it are fine.
    let p = ok("\n%\nG0 X1\n%\n(the end)\n\n");
    assert_eq!(p.moves().count(), 1);
    assert!(p.warnings.is_empty(), "{:?}", p.warnings);
    // Program text after the closing % would never run: refused at the %.
    let e = err("%\nG0 X1\n%\nG1 X2 F100\nM2\n");
    assert_eq!(e.line, 3, "{e}");
    assert!(e.to_string().contains("line 4 after it"), "{e}");
    // Fusion 360's "% vfd enable" note mid-file: an error at that line,
    // never an early end.
    let e = err("G21\nG0 X1\n% vfd enable\nG1 X2 F100\nM2\n");
    assert_eq!(e.line, 3, "{e}");
    assert!(e.to_string().contains("'%' followed by text"), "{e}");
    // A bare % in a program that did not open with one.
    let e = err("G0 X1\n%\nG1 X2 F100\nM2\n");
    assert_eq!(e.line, 2, "{e}");
    assert!(e.to_string().contains("middle of the program"), "{e}");
    // Text after M2 is not read (subprograms live there).
    assert_eq!(ok("G0 X1\nM2\n% anything\n").moves().count(), 1);
}

#[test]
fn a_program_without_an_end_runs_with_a_warning() {
    let p = ok("G0 X1\nG0 X2\n");
    assert_eq!(p.moves().count(), 2);
    assert_eq!(p.warnings.len(), 1);
    let w = p.warnings[0].to_string();
    assert!(w.contains("without M2 or M30"), "{w}");
    let p = ok("%\nG0 X1\n");
    assert!(
        p.warnings[0].to_string().contains("closing '%'"),
        "{:?}",
        p.warnings
    );
    assert!(ok("G0 X1\nM30\n").warnings.is_empty());
    assert!(ok("%\nG0 X1\n%\n").warnings.is_empty());
}

#[test]
fn crlf_and_blank_lines_keep_line_numbers() {
    let e = err("G21\r\n\r\n\r\nG0 X1\r\nG1 X2\r\n");
    assert_eq!(e.line, 5);
    assert!(
        matches!(e.kind, GcodeErrorKind::NoFeed { code: "G1" }),
        "{e}"
    );
    let p = ok("G0 X1\r\nG0 Y1\r\n");
    assert_eq!(p.moves().nth(1).unwrap().line, 2);
}

#[test]
fn parameters_expressions_and_subroutines_are_unsupported_with_the_line() {
    for (text, line, needle) in [
        ("G0 X0\n#1=2", 2, "parameters"),
        ("G0 X#1", 1, "parameter as the value of X"),
        ("G0 X[1+2]", 1, "expression"),
        ("G0 X0\nG0 X0\nO100 sub", 3, "O100 sub"),
        ("o<square> call", 1, "named O-word"),
    ] {
        let e = err(text);
        assert_eq!(e.line, line, "{text}: {e}");
        let msg = e.to_string();
        assert!(
            msg.starts_with(&format!("line {line}: unsupported: ")),
            "{msg}"
        );
        assert!(msg.contains(needle), "{text}: {msg}");
    }
}

#[test]
fn a_bare_program_number_is_accepted() {
    let p = ok("O0000(PROGRAM NAME)\nG0 X1");
    assert_eq!(p.moves().count(), 1);
    let e = err("O1 G0 X1");
    assert!(e.to_string().contains("unsupported"), "{e}");
}

// ---------------------------------------------------------------- modal state

#[test]
fn motion_mode_is_modal() {
    let p = ok("G1 F100 X1\nY2\nZ3");
    let m = moves(&p);
    assert_eq!(m.len(), 3);
    assert!(m.iter().all(|m| m.kind == MoveKind::Feed));
    assert_pos(m[2].end, 1.0, 2.0, 3.0, 0.0, 0.0);
    assert_pos(m[1].start, 1.0, 0.0, 0.0, 0.0, 0.0);
}

#[test]
fn axis_word_without_motion_mode_is_an_error() {
    let e = err("G21\nX1");
    assert_eq!(e.line, 2);
    assert_eq!(e.kind, GcodeErrorKind::AxisWithoutMotion { letter: 'X' });
    let e = err("G0 X1\nG80\nY1");
    assert_eq!(e.line, 3);
    assert!(matches!(e.kind, GcodeErrorKind::AxisWithoutMotion { .. }));
    let e = err("G80 X1");
    assert!(e.to_string().contains("G80"), "{e}");
}

#[test]
fn two_codes_of_one_modal_group_are_an_error() {
    let e = err("G0 G1 X1 F100");
    assert_eq!(
        e.to_string(),
        "line 1: G0 and G1 are both in the motion (G0 G1 G2 G3 G80) group; use one per line"
    );
    assert!(matches!(
        err("G17 G18").kind,
        GcodeErrorKind::ModalConflict { .. }
    ));
    assert!(matches!(
        err("G20 G21").kind,
        GcodeErrorKind::ModalConflict { .. }
    ));
    assert!(matches!(
        err("M3 M5").kind,
        GcodeErrorKind::ModalConflict { .. }
    ));
    assert!(matches!(
        err("M100 M101").kind,
        GcodeErrorKind::ModalConflict { .. }
    ));
    // M7 and M8 together are allowed (LinuxCNC).
    let p = ok("M7 M8");
    assert_eq!(
        p.events,
        vec![Event::Coolant {
            mist: true,
            flood: true,
            line: 1
        }]
    );
}

#[test]
fn duplicate_words_are_an_error() {
    assert_eq!(
        err("G0 X1 X2").kind,
        GcodeErrorKind::DuplicateWord { letter: 'X' }
    );
}

#[test]
fn inches_are_converted_to_mm() {
    let p = ok("G20 G1 X1 Y-0.5 Z.1 A90 B-30 F10");
    let m = moves(&p);
    assert_pos(m[0].end, 25.4, -12.7, 2.54, 90.0, -30.0);
    assert!(close(m[0].feed_mm_per_min.unwrap(), 254.0));
    let p = ok("G20 G0 X1\nG21 G0 Y1");
    assert_pos(last_end(&p), 25.4, 1.0, 0.0, 0.0, 0.0);
}

#[test]
fn incremental_distance_mode() {
    let p = ok("G0 X1 Y1 A10\nG91 G0 X1 A5\nX-3\nG90 X0");
    let m = moves(&p);
    assert_pos(m[1].end, 2.0, 1.0, 0.0, 15.0, 0.0);
    assert_pos(m[2].end, -1.0, 1.0, 0.0, 15.0, 0.0);
    assert_pos(m[3].end, 0.0, 1.0, 0.0, 15.0, 0.0);
}

#[test]
fn arc_centres_are_incremental_by_default_and_absolute_under_g90_1() {
    let p = ok("G0 X10 Y0\nG3 X0 Y10 I-10 J0 F100");
    let c = center_of(&moves(&p)[1]);
    assert!(close(c.x, 0.0) && close(c.y, 0.0), "{c:?}");
    let p = ok("G0 X10 Y0\nG90.1 G3 X0 Y10 I0 J0 F100");
    let c = center_of(&moves(&p)[1]);
    assert!(close(c.x, 0.0) && close(c.y, 0.0), "{c:?}");
    let e = err("G0 X10 Y0\nG90.1 G3 X0 Y10 I-10 J0 F100");
    assert!(
        matches!(e.kind, GcodeErrorKind::ArcRadiusMismatch { .. }),
        "{e}"
    );
}

#[test]
fn arcs_lie_in_the_selected_plane_and_turn_the_right_way() {
    // A semicircle from the origin to 1 along the plane's first axis: its
    // flattened middle point shows the side it bulges to.
    let cases = [
        ("G17 G2 X1 Y0 I0.5 J0", Plane::Xy, [0.5, 0.5, 0.0]),
        ("G18 G2 X1 Z0 I0.5 K0", Plane::Xz, [0.5, 0.0, -0.5]),
        ("G19 G2 Y1 Z0 J0.5 K0", Plane::Yz, [0.0, 0.5, 0.5]),
        ("G17 G3 X1 Y0 I0.5 J0", Plane::Xy, [0.5, -0.5, 0.0]),
    ];
    for (line, plane, mid) in cases {
        let p = ok(&format!("G0 X0 Y0 Z0 F100\n{line}"));
        let arc = moves(&p)[1];
        match arc.kind {
            MoveKind::Arc { plane: got, .. } => assert_eq!(got, plane, "{line}"),
            other => panic!("{other:?}"),
        }
        let pieces = flatten_arcs(&[arc], 1e-4).unwrap();
        let m = pieces[pieces.len() / 2 - 1].end;
        assert!(
            (m.x - mid[0]).abs() < 0.02
                && (m.y - mid[1]).abs() < 0.02
                && (m.z - mid[2]).abs() < 0.02,
            "{line}: middle {m:?}, expected {mid:?}"
        );
    }
}

#[test]
fn off_plane_centre_word_is_an_error() {
    let e = err("G0 X0 F100\nG17 G2 X1 Y0 I0.5 K0");
    assert!(
        matches!(e.kind, GcodeErrorKind::OffPlaneWord { word: 'K', .. }),
        "{e}"
    );
}

#[test]
fn arc_needs_a_centre_an_end_and_a_consistent_radius() {
    let e = err("G0 X0 F100\nG2 X1 Y1");
    assert_eq!(e.line, 2);
    assert_eq!(e.kind, GcodeErrorKind::ArcWithoutCenter { code: "G2" });
    // I/J alone is a full circle (see below); R alone has no end.
    let e = err("G0 X0 F100\nG2 R1");
    assert_eq!(e.kind, GcodeErrorKind::ArcWithoutEnd { code: "G2" });
    let e = err("G0 X0 F100\nG2 X1 Y0 I0 J0");
    assert_eq!(e.kind, GcodeErrorKind::ZeroRadiusArc { code: "G2" });
    // Start radius 10, end radius |(10.35, 0) - (0, 0)| = 10.35.
    let e = err("G0 X-10 Y0 F100\nG2 X10.35 Y0 I10 J0");
    assert_eq!(
        e.to_string(),
        "line 2: G2 arc end point is 0.350 mm off the circle through the start point; check I/J/K"
    );
    // Within 0.002 mm is accepted.
    ok("G0 X-10 Y0 F100\nG2 X10.0015 Y0 I10 J0");
    let e = err("G0 X0 F100\nG2 X1 I0.5 R0.5");
    assert!(e.to_string().contains("both I/J/K and R"), "{e}");
}

#[test]
fn radius_format_picks_the_short_or_long_arc() {
    let p = ok("G0 X0 Y0 F100\nG2 X10 Y0 R5");
    let c = center_of(&moves(&p)[1]);
    assert!(close(c.x, 5.0) && close(c.y, 0.0), "{c:?}");
    // Quarter circles: +R is 90°, -R is 270°.
    let short = ok("G0 X0 Y0 F100\nG3 X10 Y10 R10");
    let c = center_of(&moves(&short)[1]);
    assert!(close(c.x, 0.0) && close(c.y, 10.0), "{c:?}");
    let long = ok("G0 X0 Y0 F100\nG3 X10 Y10 R-10");
    let c = center_of(&moves(&long)[1]);
    assert!(close(c.x, 10.0) && close(c.y, 0.0), "{c:?}");
    let quarter = std::f64::consts::FRAC_PI_2 * 10.0;
    assert!((moves(&short)[1].length_mm() - quarter).abs() < 1e-9);
    assert!((moves(&long)[1].length_mm() - 3.0 * quarter).abs() < 1e-9);
    let e = err("G0 X0 Y0 F100\nG2 X10 Y0 R4");
    assert!(
        matches!(e.kind, GcodeErrorKind::ArcRadiusTooSmall { .. }),
        "{e}"
    );
    let e = err("G0 X0 Y0 F100\nG2 X0 Y0 R4");
    assert!(
        matches!(e.kind, GcodeErrorKind::FullCircleWithR { .. }),
        "{e}"
    );
    let e = err("G0 X0 Y0 F100\nG2 X1 Y0 R0");
    assert!(matches!(e.kind, GcodeErrorKind::ZeroR { .. }), "{e}");
}

#[test]
fn full_circles_helices_and_turns() {
    let p = ok("G0 X0 Y0 F100\nG2 X0 Y0 I5 J0");
    let circle = moves(&p)[1];
    let full = std::f64::consts::TAU * 5.0;
    assert!((circle.length_mm() - full).abs() < 1e-9);
    let p = ok("G0 X0 Y0 F100\nG2 X0 Y0 Z3 I5 J0 P2");
    let helix = moves(&p)[1];
    assert!(matches!(helix.kind, MoveKind::Arc { turns: 2, .. }));
    assert!((helix.length_mm() - (2.0 * full).hypot(3.0)).abs() < 1e-9);
    let e = err("G0 X0 Y0 F100\nG2 X0 Y0 I5 P0");
    assert!(e.to_string().contains("arc turns P"), "{e}");
}

#[test]
fn feed_moves_need_a_positive_feed() {
    let e = err("G1 X1");
    assert_eq!(e.kind, GcodeErrorKind::NoFeed { code: "G1" });
    assert_eq!(
        e.to_string(),
        "line 1: G1 feed move with no feed rate; give F (mm/min, in/min under G20)"
    );
    let e = err("G1 X1 F0");
    assert!(
        matches!(e.kind, GcodeErrorKind::BadFeed { code: "G1", .. }),
        "{e}"
    );
    let e = err("G1 X1 F-5");
    assert!(e.to_string().contains("must not be negative"), "{e}");
    // Rapids do not need a feed; a configured initial feed is used until F.
    ok("G0 X1");
    let config = GcodeConfig {
        initial_feed_mm_per_min: Some(250.0),
        ..GcodeConfig::default()
    };
    let p = parse_program("G1 X1", &config).unwrap();
    assert_eq!(moves(&p)[0].feed_mm_per_min, Some(250.0));
}

#[test]
fn work_offsets_g10_g53_and_g92() {
    let mut offsets = WorkOffsets::default();
    offsets.0[1] = Position::new(100.0, 50.0, -20.0, 0.0, 0.0);
    let config = GcodeConfig {
        work_offsets: offsets,
        ..GcodeConfig::default()
    };
    let p = parse_program("G55 G0 X1 Y2 Z3", &config).unwrap();
    assert_pos(last_end(&p), 101.0, 52.0, -17.0, 0.0, 0.0);
    // G10 L2 P3 sets G57's origin (inch values converted).
    let p = ok("G20\nG10 L2 P3 X1 Y0 Z0 A45\nG56 G0 X0 Y0 Z0 A0");
    assert_pos(last_end(&p), 25.4, 0.0, 0.0, 45.0, 0.0);
    // G53 is machine coordinates for its line only.
    let p = parse_program("G55 G0 X0\nG53 G0 X5\nX1", &config).unwrap();
    let m = moves(&p);
    assert_pos(m[1].end, 5.0, 0.0, 0.0, 0.0, 0.0);
    assert_pos(m[2].end, 101.0, 0.0, 0.0, 0.0, 0.0);
    assert!(err("G0 X0\nG91 G53 X1").to_string().contains("G90"));
    assert!(err("G2 X2 I1 F10\nG53 X0").to_string().contains("G0 or G1"));
    // G92: the current point gets the given coordinates.
    let p = ok("G0 X10 Y10\nG92 X0 Y0\nG0 X1 Y1\nG92.1\nG0 X1");
    let m = moves(&p);
    assert_pos(m[1].end, 11.0, 11.0, 0.0, 0.0, 0.0);
    assert_pos(m[2].end, 1.0, 11.0, 0.0, 0.0, 0.0);
    assert!(err("G10 L3 P1 X1")
        .to_string()
        .contains("unsupported: G10 L3"));
    assert!(err("G10 L2 P9 X1").to_string().contains("G10 L2 P"));
    assert!(err("G92").to_string().contains("axis word"));
    assert!(err("G10 L2 P2 G0 X1")
        .to_string()
        .contains("separate lines"));
}

#[test]
fn g28_and_g30_go_home() {
    let config = GcodeConfig {
        home: Position::new(0.0, 0.0, 100.0, 0.0, 0.0),
        home2: Position::new(-10.0, -20.0, 50.0, 0.0, 0.0),
        ..GcodeConfig::default()
    };
    let p = parse_program("G0 X5 Y5 Z5\nG28", &config).unwrap();
    let m = moves(&p);
    assert_eq!(m.len(), 2);
    assert_eq!(m[1].kind, MoveKind::Rapid);
    assert_pos(m[1].end, 0.0, 0.0, 100.0, 0.0, 0.0);
    // With axis words: through the intermediate point, then only those axes.
    let p = parse_program("G0 X5 Y5 Z5\nG91 G28 Z1", &config).unwrap();
    let m = moves(&p);
    assert_eq!(m.len(), 3);
    assert_pos(m[1].end, 5.0, 5.0, 6.0, 0.0, 0.0);
    assert_pos(m[2].end, 5.0, 5.0, 100.0, 0.0, 0.0);
    let p = parse_program("G30", &config).unwrap();
    assert_pos(last_end(&p), -10.0, -20.0, 50.0, 0.0, 0.0);
}

#[test]
fn dwell_spindle_coolant_tool_and_end_events() {
    let p = ok(
        "T3 M6\nS1200 M3\nS1500\nM8\nG4 P2.5\nM9\nM5\nM1\nM0\nM30\nG1 X1 (after the end: not read)",
    );
    assert_eq!(
        p.events,
        vec![
            Event::ToolChange { tool: 3, line: 1 },
            Event::Spindle {
                state: SpindleState::Clockwise,
                rpm: 1200.0,
                line: 2
            },
            Event::Spindle {
                state: SpindleState::Clockwise,
                rpm: 1500.0,
                line: 3
            },
            Event::Coolant {
                mist: false,
                flood: true,
                line: 4
            },
            Event::Dwell {
                seconds: 2.5,
                line: 5
            },
            Event::Coolant {
                mist: false,
                flood: false,
                line: 6
            },
            Event::Spindle {
                state: SpindleState::Off,
                rpm: 1500.0,
                line: 7
            },
            Event::Pause {
                optional: true,
                line: 8
            },
            Event::Pause {
                optional: false,
                line: 9
            },
            Event::ProgramEnd { code: 30, line: 10 },
        ]
    );
    assert!(err("G4").to_string().contains("G4 dwell needs P"));
    assert!(err("G4 P-1").to_string().contains("≥ 0"));
    assert!(err("T1.5").to_string().contains("whole number"));
}

#[test]
fn cell_m_codes_are_actions_in_program_order() {
    let p = ok("G0 X1\nM104\nM102 P10 G1 X2 F100\nM119\nM2");
    let kinds: Vec<String> = p
        .events
        .iter()
        .map(|e| match e {
            Event::Move(m) => format!("move@{}", m.line),
            Event::Action { code, p, line } => format!("M{code}:{p:?}@{line}"),
            other => format!("{other:?}"),
        })
        .collect();
    assert_eq!(
        kinds,
        [
            "move@1",
            "M104:None@2",
            "M102:Some(10.0)@3",
            "move@3",
            "M119:None@4",
            "ProgramEnd { code: 2, line: 5 }"
        ]
    );
    let e = err("M84");
    assert!(e.to_string().contains("unsupported: M-code M84"), "{e}");
    let e = err("M102 G4 P2");
    assert!(e.to_string().contains("separate lines"), "{e}");
}

#[test]
fn unknown_axes_words_and_features_are_errors() {
    let e = err("G0 C10");
    assert_eq!(
        e.to_string(),
        "line 1: unsupported: C axis; this cell has axes X Y Z (mm), A (table yaw) and B (table pitch), degrees"
    );
    assert!(err("G92 E0").to_string().contains("E word"));
    assert!(err("G0 X1 Q2").to_string().contains("Q word is not used"));
    assert!(err("G0 X1 P2").to_string().contains("P word is not used"));
    assert!(err("G0 X1 I2").to_string().contains("I word is not used"));
    assert!(err("G7").to_string().contains("lathe"));
    // The default tool table is empty: only tool 0 has offsets (zero).
    assert!(err("G41 D1").to_string().contains("not in the tool table"));
    assert!(err("G43 H1").to_string().contains("not in the tool table"));
    assert!(err("G0 X1 H1").to_string().contains("H word is not used"));
    assert!(err("G0 X1 D1").to_string().contains("D word is not used"));
    assert!(err("G81 X0 Z-1 R1").to_string().contains("canned cycle"));
    assert!(err("G93").to_string().contains("inverse-time"));
    assert!(matches!(
        err("G1.5").kind,
        GcodeErrorKind::UnknownCode { letter: 'G', .. }
    ));
    assert!(err("G0 X1 = 2")
        .to_string()
        .contains("unexpected character '='"));
}

#[test]
fn statistics_sum_lengths_and_time() {
    let p = ok("G0 X30 Y40\nG1 X30 Y0 F600\nG4 P1.5\nG2 X30 Y0 I0 J10 F600");
    let s = p.stats(3000.0);
    assert_eq!(s.moves, 3);
    assert_eq!(s.rapid_moves, 1);
    assert!(close(s.rapid_length_mm, 50.0));
    let circle = std::f64::consts::TAU * 10.0;
    assert!(close(s.feed_length_mm, 40.0 + circle));
    let expected = 50.0 / 3000.0 * 60.0 + 40.0 / 600.0 * 60.0 + 1.5 + circle / 600.0 * 60.0;
    assert!(close(s.estimated_time_s, expected), "{s:?}");
    // A rotary-only feed takes F as degrees per minute.
    let p = ok("G1 A90 F45");
    assert!(close(p.stats(3000.0).estimated_time_s, 120.0));
}

#[test]
fn flattening_keeps_chords_within_tolerance() {
    let p = ok("G0 X10 Y0 F100\nG3 X-10 Y0 Z5 I-10 J0 A30");
    let arc = moves(&p)[1];
    for tol in [0.1, 0.01, 0.001] {
        let pieces = flatten_arcs(&[arc], tol).unwrap();
        assert!(pieces.iter().all(|m| m.kind == MoveKind::Feed));
        assert_eq!(pieces.last().unwrap().end, arc.end);
        assert_eq!(pieces[0].start, arc.start);
        let step = std::f64::consts::PI / pieces.len() as f64;
        // Sagitta of one chord.
        assert!(10.0 * (1.0 - (step / 2.0).cos()) <= tol + 1e-12, "{tol}");
        for w in pieces.windows(2) {
            assert_eq!(w[0].end, w[1].start);
        }
        for m in &pieces {
            let r = m.end.x.hypot(m.end.y);
            assert!((r - 10.0).abs() < 1e-9, "{m:?}");
            // Helix: Z and A change in step with the angle.
            let angle = m.end.y.atan2(m.end.x).rem_euclid(std::f64::consts::TAU);
            let t = if m == pieces.last().unwrap() {
                1.0
            } else {
                angle / std::f64::consts::PI
            };
            assert!((m.end.z - 5.0 * t).abs() < 1e-9 && (m.end.a - 30.0 * t).abs() < 1e-9);
        }
    }
    assert!(matches!(
        flatten_arcs(&[arc], 0.0),
        Err(FlattenError::BadTolerance(_))
    ));
    assert!(matches!(
        flatten_arcs(&[arc], 1e-15),
        Err(FlattenError::TooManySegments { line: 2, .. })
    ));
    // Lines pass through unchanged.
    let line = moves(&p)[0];
    assert_eq!(flatten_arcs(&[line], 0.1).unwrap(), vec![line]);
}

#[test]
fn move_listing_format() {
    let p = ok("G20 G0 X1 Y-0.000001\nG1 A12.5 F10\nG2 X2 I0.5 F20");
    let lines: Vec<String> = p.moves().map(format_move).collect();
    assert_eq!(
        lines,
        [
            "rapid 25.4000 0.0000 0.0000 0.0000 0.0000 -",
            "feed 25.4000 0.0000 0.0000 12.5000 0.0000 254.0000",
            "arc 50.8000 0.0000 0.0000 12.5000 0.0000 508.0000",
        ]
    );
}

// ---------------------------------------------------------------- round trip

#[derive(Debug, Clone)]
enum Step {
    Rapid([f64; 5]),
    Feed([f64; 5], f64),
    Arc {
        plane: u8,
        cw: bool,
        offset: (f64, f64),
        angle: f64,
        normal: f64,
        feed: f64,
    },
}

fn coord() -> impl Strategy<Value = f64> {
    (-500_000i32..500_000).prop_map(|v| f64::from(v) / 1000.0)
}

fn step() -> impl Strategy<Value = Step> {
    let pos = || proptest::array::uniform5(coord());
    let feed = || (1u32..20_000).prop_map(f64::from);
    prop_oneof![
        pos().prop_map(Step::Rapid),
        (pos(), feed()).prop_map(|(p, f)| Step::Feed(p, f)),
        (
            0u8..3,
            any::<bool>(),
            (coord(), coord()),
            0.1f64..6.0,
            coord(),
            feed()
        )
            .prop_filter("radius > 1 mm", |(_, _, o, _, _, _)| o.0.hypot(o.1) > 1.0)
            .prop_map(|(plane, cw, offset, angle, normal, feed)| Step::Arc {
                plane,
                cw,
                offset,
                angle,
                normal,
                feed
            }),
    ]
}

/// Builds consistent moves from steps, starting at the origin.
fn build(steps: &[Step]) -> Vec<CanonicalMove> {
    let mut pos = Position::ZERO;
    let mut out = Vec::new();
    for s in steps {
        let (kind, end, feed) = match *s {
            Step::Rapid(p) => (
                MoveKind::Rapid,
                Position::new(p[0], p[1], p[2], p[3], p[4]),
                None,
            ),
            Step::Feed(p, f) => (
                MoveKind::Feed,
                Position::new(p[0], p[1], p[2], p[3], p[4]),
                Some(f),
            ),
            Step::Arc {
                plane,
                cw,
                offset,
                angle,
                normal,
                feed,
            } => {
                let plane = [Plane::Xy, Plane::Xz, Plane::Yz][usize::from(plane)];
                let (u, v, w) = plane.axes();
                let (cu, cv) = (pos.get(u) + offset.0, pos.get(v) + offset.1);
                let (ru, rv) = (-offset.0, -offset.1);
                let a = if cw { -angle } else { angle };
                let mut end = pos;
                end.set(u, cu + ru * a.cos() - rv * a.sin());
                end.set(v, cv + ru * a.sin() + rv * a.cos());
                end.set(w, normal);
                let mut c = [0.0; 3];
                c[u] = cu;
                c[v] = cv;
                c[w] = pos.get(w);
                let center = crate::math::Point3::new(c[0], c[1], c[2]);
                (
                    MoveKind::Arc {
                        plane,
                        center,
                        clockwise: cw,
                        turns: 1,
                    },
                    end,
                    Some(feed),
                )
            }
        };
        out.push(CanonicalMove {
            kind,
            start: pos,
            end,
            feed_mm_per_min: feed,
            line: out.len() + 2,
        });
        pos = end;
    }
    out
}

proptest! {
    #[test]
    fn formatting_moves_and_parsing_them_back_gives_the_same_moves(
        steps in proptest::collection::vec(step(), 1..20)
    ) {
        let moves_in = build(&steps);
        let text = to_gcode(&moves_in);
        let program = parse(&text).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        let moves_out: Vec<CanonicalMove> = program.moves().copied().collect();
        prop_assert_eq!(moves_out.len(), moves_in.len());
        for (a, b) in moves_in.iter().zip(&moves_out) {
            prop_assert_eq!(a, b, "{}", text);
        }
    }
}

// ---------------------------------------------------------------- shared programs

fn shared_gcode_dir() -> Option<PathBuf> {
    mendcell_test_support::shared_data_subdir("gcode")
}

fn read_shared(dir: &std::path::Path, name: &str) -> String {
    let bytes = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    String::from_utf8_lossy(&bytes).into_owned()
}

/// What each shared program should give: Ok, or the line and words of its error.
const EXPECTED: &[(&str, Option<(usize, &str)>)] = &[
    ("cncjs_parser_fixtures/circle-inch.gcode", None),
    ("cncjs_parser_fixtures/circle.gcode", None),
    ("cncjs_parser_fixtures/spaces.gcode", None),
    // RepRap "G92 E0": extruder axis.
    (
        "cncjs_parser_fixtures/special-fields.gcode",
        Some((4, "unsupported: E word")),
    ),
    ("kmotion/BlockDelete.ngc", None),
    ("kmotion/DynoMotion.ngc", None),
    ("kmotion/FixtureOffsetsDemo.ngc", None),
    (
        "kmotion/G83_Peck_Drill_Cycle.ngc",
        Some((3, "unsupported: G83 (canned cycle)")),
    ),
    ("kmotion/GlobalOffset.ngc", None),
    ("kmotion/Helix.ngc", None),
    ("kmotion/Linear8AxisGCode.ngc", None),
    (
        "kmotion/RigidTapMach3.ngc",
        Some((2, "unsupported: parameters")),
    ),
    ("kmotion/Subroutine.ngc", None),
    (
        "kmotion/SubroutineWithConditionals.ngc",
        Some((2, "unsupported: parameters")),
    ),
    ("kmotion/TESTCURVEOFTERROR3DEG.NC", None),
    // The default tool table is empty (config.toml [tools]): these name
    // tools it lacks. gcode_rs274.rs and gcode_corpus.rs run them with one.
    ("kmotion/TestG85.ngc", Some((2, "not in the tool table"))),
    (
        "kmotion/ToolLengthOffsetsDemo.ngc",
        Some((17, "not in the tool table")),
    ),
    (
        "kmotion/ToolOffsetsDemo.ngc",
        Some((10, "not in the tool table")),
    ),
    (
        "kmotion/ToolRadiusInternalContour.ngc",
        Some((20, "not in the tool table")),
    ),
    ("kmotion/circleXY_XZ_YZ.ngc", None),
    ("kmotion/ear.ngc", None),
    // No F anywhere: KMotionCNC runs it on a remembered feed, RS274/NGC does not.
    (
        "kmotion/testG17G18G19.ngc",
        Some((3, "G2 feed move with no feed rate")),
    ),
];

#[test]
fn every_shared_program_parses_or_fails_clearly() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let mut listed: Vec<&str> = EXPECTED.iter().map(|(n, _)| *n).collect();
    listed.sort_unstable();
    let mut found = Vec::new();
    for sub in ["kmotion", "cncjs_parser_fixtures"] {
        for entry in std::fs::read_dir(dir.join(sub)).unwrap() {
            let name = entry.unwrap().file_name().to_string_lossy().into_owned();
            let lower = name.to_ascii_lowercase();
            if [".ngc", ".nc", ".gcode"].iter().any(|e| lower.ends_with(e)) {
                found.push(format!("{sub}/{name}"));
            }
        }
    }
    found.sort_unstable();
    assert_eq!(found, listed, "a shared program without an expectation");
    for (name, expected) in EXPECTED {
        let result = parse(&read_shared(&dir, name));
        match (expected, result) {
            (None, Ok(p)) => assert!(p.events.iter().all(|e| e.line() > 0), "{name}"),
            (None, Err(e)) => panic!("{name} should parse: {e}"),
            (Some((line, needle)), Err(e)) => {
                assert_eq!(e.line, *line, "{name}: {e}");
                assert!(e.to_string().contains(needle), "{name}: {e}");
            }
            (Some(_), Ok(_)) => panic!("{name} should be rejected"),
        }
    }
}

#[test]
fn shared_circle_ends_where_it_started() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let p = ok(&read_shared(&dir, "cncjs_parser_fixtures/circle.gcode"));
    let arcs: Vec<_> = p
        .moves()
        .filter(|m| matches!(m.kind, MoveKind::Arc { .. }))
        .collect();
    assert_eq!(arcs.len(), 4);
    assert_pos(arcs[0].start, -5.0, 0.0, 0.0, 0.0, 0.0);
    assert_pos(arcs[3].end, -5.0, 0.0, 0.0, 0.0, 0.0);
    let full = std::f64::consts::TAU * 5.0;
    let length: f64 = arcs.iter().map(|m| m.length_mm()).sum();
    assert!((length - full).abs() < 1e-9);
    assert_pos(last_end(&p), 0.0, 0.0, 5.0, 0.0, 0.0);
}

#[test]
fn shared_circle_inch_is_in_mm() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let p = ok(&read_shared(
        &dir,
        "cncjs_parser_fixtures/circle-inch.gcode",
    ));
    let pieces = flatten_arcs(&moves(&p), 0.001).unwrap();
    let xs = pieces.iter().map(|m| m.end.x);
    let (min, max) = xs.fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)));
    assert!(
        (min + 12.7).abs() < 1e-9 && (max - 12.7).abs() < 1e-9,
        "{min} {max}"
    );
    let zmax = pieces.iter().map(|m| m.end.z).fold(f64::MIN, f64::max);
    assert!((zmax - 6.35).abs() < 1e-9);
    // F2.5 in/min.
    let arc = p
        .moves()
        .find(|m| matches!(m.kind, MoveKind::Arc { .. }))
        .unwrap();
    assert!(close(arc.feed_mm_per_min.unwrap(), 63.5));
}

#[test]
fn shared_plane_arcs_lie_in_their_planes() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let text = read_shared(&dir, "kmotion/testG17G18G19.ngc");
    let config = GcodeConfig {
        initial_feed_mm_per_min: Some(100.0),
        ..GcodeConfig::default()
    };
    let p = parse_program(&text, &config).unwrap();
    let arcs: Vec<_> = p
        .moves()
        .filter(|m| matches!(m.kind, MoveKind::Arc { .. }))
        .copied()
        .collect();
    assert_eq!(arcs.len(), 3);
    let planes = [Plane::Xy, Plane::Xz, Plane::Yz];
    for (arc, plane) in arcs.iter().zip(planes) {
        let MoveKind::Arc { plane: got, .. } = arc.kind else {
            unreachable!()
        };
        assert_eq!(got, plane);
        let (_, _, w) = plane.axes();
        // Every flattened point stays at the normal coordinate 0 and leaves
        // reaches 1 mm from the origin (semicircle of diameter 1 mm, G21).
        let pieces = flatten_arcs(&[*arc], 0.001).unwrap();
        assert!(pieces.iter().all(|m| m.end.get(w).abs() < 1e-12));
        let reach = pieces
            .iter()
            .map(|m| m.end.xyz().coords.norm())
            .fold(0.0, f64::max);
        assert!((reach - 1.0).abs() < 1e-6, "{reach}");
    }
    // The inch program: circleXY_XZ_YZ has three full circles, one per plane.
    let p = ok(&read_shared(&dir, "kmotion/circleXY_XZ_YZ.ngc"));
    let circles: Vec<_> = p.moves().skip(1).collect();
    assert_eq!(circles.len(), 3);
    for (m, plane) in circles.iter().zip(planes) {
        assert!(matches!(m.kind, MoveKind::Arc { plane: p, .. } if p == plane));
        assert!((m.length_mm() - std::f64::consts::TAU * 0.25 * 25.4).abs() < 1e-9);
    }
}

#[test]
fn shared_ear_packed_words_and_g55_offset() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let p = ok(&read_shared(&dir, "kmotion/ear.ngc"));
    assert!(p.moves().count() > 15_000);
    assert_eq!(p.events[0], Event::ToolChange { tool: 1, line: 1 });
    // N2G0X3.889Y-0.376 in G55 at (-1.75, -1.75, -1.5) inch.
    let first = p.moves().next().unwrap();
    assert_eq!(first.line, 5);
    assert_pos(
        first.end,
        (3.889 - 1.75) * 25.4,
        (-0.376 - 1.75) * 25.4,
        0.0,
        0.0,
        0.0,
    );
    assert_eq!(
        p.events.last(),
        Some(&Event::ProgramEnd {
            code: 30,
            line: 15653
        })
    );
}

#[test]
fn shared_mastercam_program_with_cell_code_and_g28() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let p = ok(&read_shared(&dir, "kmotion/TESTCURVEOFTERROR3DEG.NC"));
    assert!(p.events.iter().any(|e| matches!(
        e,
        Event::Action {
            code: 100,
            p: None,
            ..
        }
    )));
    // G91 G28 Z0. then G28 X0. Y0.: back at machine home.
    assert_pos(last_end(&p), 0.0, 0.0, 0.0, 0.0, 0.0);
    let s = p.stats(5000.0);
    assert!(s.feed_length_mm > 0.0 && s.estimated_time_s > 0.0);
}

#[test]
fn shared_helix_and_fixture_offsets() {
    let Some(dir) = shared_gcode_dir() else {
        return;
    };
    let p = ok(&read_shared(&dir, "kmotion/Helix.ngc"));
    let arcs: Vec<_> = p.moves().skip(1).collect();
    assert_eq!(arcs.len(), 4);
    assert_pos(arcs[3].end, 0.0, 0.0, 40.0, 0.0, 0.0);
    let half = std::f64::consts::PI * 25.0;
    assert!((arcs[0].length_mm() - half.hypot(10.0)).abs() < 1e-9);

    let p = ok(&read_shared(&dir, "kmotion/FixtureOffsetsDemo.ngc"));
    let m = moves(&p);
    assert_eq!(m.len(), 15);
    // The second box is in G55, 2 inches along X; the third in G56, 2 along Y.
    assert_pos(m[6].end, 50.8 + 25.4, 0.0, 0.0, 0.0, 0.0);
    assert_pos(m[11].end, 25.4, 50.8, 0.0, 0.0, 0.0);

    let p = ok(&read_shared(&dir, "kmotion/GlobalOffset.ngc"));
    let m = moves(&p);
    // G92 then G55 then G92 again; the closing G53 goes to machine zero.
    assert_pos(m[1].end, 25.4 * 0.9, 25.4 * 1.8, 25.4 * 2.7, 0.0, 0.0);
    assert_pos(m[2].end, 25.4 * 1.4, 25.4 * 1.5, 25.4 * 1.6, 0.0, 0.0);
    assert_pos(m[3].end, 0.0, 0.0, 0.0, 0.0, 0.0);
}

fn with_tools(tools: &[(u32, f64, f64)]) -> GcodeConfig {
    let mut table = ToolTable::default();
    for &(n, length_mm, diameter_mm) in tools {
        table.insert(
            n,
            Tool {
                length_mm,
                x_offset_mm: 0.0,
                diameter_mm,
            },
        );
    }
    GcodeConfig {
        tools: table,
        ..GcodeConfig::default()
    }
}

fn parse_with(text: &str, config: &GcodeConfig) -> Program {
    parse_program(text, config).unwrap_or_else(|e| panic!("{text:?} should parse: {e}"))
}

fn err_with(text: &str, config: &GcodeConfig) -> GcodeError {
    match parse_program(text, config) {
        Ok(p) => panic!("{text:?} should fail, got {p:?}"),
        Err(e) => e,
    }
}

fn ends(p: &Program) -> Vec<Position> {
    p.moves().map(|m| m.end).collect()
}

#[test]
fn tool_length_offsets_raise_the_spindle_by_the_table_length() {
    let config = with_tools(&[(1, 50.0, 6.0), (2, 20.0, 0.0)]);
    let p = parse_with(
        "G21 T1 M6 G43\nG0 Z0\nG43 H2\nG0 X1\nG0 Z0\nG49\nG0 Z0\n\
         G43.1 Z2.5\nG0 Z0\nG43.2 H2\nG0 Z0\nG43\nG0 Z0\nM2\n",
        &config,
    );
    let z: Vec<f64> = ends(&p).iter().map(|e| e.z).collect();
    // G43 alone takes the loaded tool; changing the offset does not move.
    assert_eq!(z, vec![50.0, 50.0, 20.0, 0.0, 2.5, 22.5, 50.0]);
    // Inches: the offset itself stays in mm.
    let p = parse_with("G20 G43 H2\nG0 Z1\nM2\n", &config);
    assert!(close(last_end(&p).z, 25.4 + 20.0));
    // A tool the table lacks, and G43 under cutter compensation.
    let e = err_with("G43 H3\n", &config);
    assert!(e.to_string().contains("not in the tool table"), "{e}");
    let e = err_with("T3\n", &config);
    assert!(e.to_string().contains("not in the tool table"), "{e}");
    let e = err_with("G0 X-10\nG41 D2\nG43 H1\n", &config);
    assert_eq!(e.line, 3);
    assert!(
        e.to_string()
            .contains("while cutter radius compensation is on"),
        "{e}"
    );
}

#[test]
fn g10_l1_l10_l11_change_the_program_s_tool_table() {
    let config = with_tools(&[(1, 50.0, 6.0), (2, 20.0, 0.0)]);
    // L1: the values as given; the offset in effect changes only with G43.
    let p = parse_with("T2 M6 G43\nG10 L1 P2 Z5\nG0 Z0\nG43\nG0 Z0\nM2\n", &config);
    assert_eq!(
        ends(&p).iter().map(|e| e.z).collect::<Vec<_>>(),
        [20.0, 5.0]
    );
    // L10: with tool 2's new offset the current point reads Z5.
    let p = parse_with(
        "T1 M6 G43\nG0 Z10\nG10 L10 P2 Z5\nG43 H2\nG0 Z5\nG0 Z0\nM2\n",
        &config,
    );
    let z: Vec<f64> = ends(&p).iter().map(|e| e.z).collect();
    assert_eq!(z, vec![60.0, 60.0, 55.0]);
    // L11: against G59.3 (zero here): the length is the machine Z − 5.
    let p = parse_with(
        "T1 M6 G43\nG0 Z10\nG10 L11 P2 Z5\nG43 H2\nG0 Z0\nM2\n",
        &config,
    );
    assert!(close(last_end(&p).z, 55.0));
    // R sets the radius (diameter 2R) for G41/G42.
    let p = parse_with(
        "G10 L1 P2 R1\nG0 X-10 Y-10\nG41 D2\nG1 X0 Y0 F100\nG1 X10\nG40\nM2\n",
        &config,
    );
    assert!(close(last_end(&p).y, 1.0), "{:?}", last_end(&p));
    // The caller's table is untouched.
    assert_eq!(config.tools.get(2).unwrap().length_mm, 20.0);
}

#[test]
fn g10_l2_rotation_and_l20_as_linuxcnc_computes_them() {
    // Values from rs274 (LinuxCNC 2.9) on the same program.
    let p = ok(
        "G21 G0 X10 Y5\nG10 L2 P1 X3 Y4 R30\nG0 X1 Y0\nG91 G0 X1\nG90\n\
                G92 X0 Y0\nG0 X1 Y1\nG10 L20 P1 X0 Y0\nG0 X2 Y2\nM2\n",
    );
    let e = ends(&p);
    let c = 30f64.to_radians().cos();
    let s = 30f64.to_radians().sin();
    assert_pos(e[1], 3.0 + c, 4.0 + s, 0.0, 0.0, 0.0);
    assert_pos(e[2], 3.0 + 2.0 * c, 4.0 + 2.0 * s, 0.0, 0.0, 0.0);
    assert_pos(e[3], 3.0 + 3.0 * c - s, 4.0 + 3.0 * s + c, 0.0, 0.0, 0.0);
    // L20 made the current point read X0 Y0 (with G92 (2, 0) and the
    // rotation): origin (3.3660, 5.3660).
    let (ox, oy) = (e[3].x - 2.0 * c, e[3].y - 2.0 * s);
    assert!((ox - 3.3660).abs() < 1e-4 && (oy - 5.3660).abs() < 1e-4);
    assert_pos(
        e[4],
        ox + 4.0 * c - 2.0 * s,
        oy + 4.0 * s + 2.0 * c,
        0.0,
        0.0,
        0.0,
    );
    // An arc's centre offset turns with the system.
    let p = ok("G10 L2 P1 R90\nG0 X0 Y0\nG2 X2 Y0 I1 J0 F100\nM2\n");
    let m = moves(&p)[1];
    assert!(close(m.end.x, 0.0) && close(m.end.y, 2.0), "{:?}", m.end);
    let c = center_of(&m);
    assert!(close(c.x, 0.0) && close(c.y, 1.0), "{c:?}");
    let e = err("G10 L2 P1 R10\nG18 G2 X1 Z1 R2 F100\n");
    assert!(e.to_string().contains("rotated coordinate system"), "{e}");
}

#[test]
fn g92_family_and_g52_offsets() {
    // rs274: G92 X1 Y1 at (10, 5) sets (9, 4); G92.2 clears it, G92.3
    // brings it back, G92.1 clears it and what G92.3 would restore.
    let p = ok(
        "G21 G0 X10 Y5\nG92 X1 Y1\nG92.2\nG0 X0\nG92.3\nG0 X0\nG92.1\nG0 X0\nG92.3\nG0 X1\nM2\n",
    );
    let x: Vec<f64> = ends(&p).iter().map(|e| e.x).collect();
    assert_eq!(x, vec![10.0, 0.0, 9.0, 0.0, 1.0]);
    // G52: the local offset is the axis words themselves.
    let p = ok("G21 G52 X5 Y5\nG0 X0 Y0\nG52 X0\nG0 X1\nM2\n");
    let e = ends(&p);
    assert_pos(e[0], 5.0, 5.0, 0.0, 0.0, 0.0);
    assert_pos(e[1], 1.0, 5.0, 0.0, 0.0, 0.0);
}

#[test]
fn m98_runs_the_subprogram_l_times_and_m99_returns() {
    let sub = "G0 X0\nM98 P100 L3\nG0 Y5\nM2\nO100 (square step)\nG91 G1 X1 F100\nG90\nM99\n";
    let p = ok(sub);
    let x: Vec<f64> = ends(&p).iter().map(|e| e.x).collect();
    assert_eq!(x, vec![0.0, 1.0, 2.0, 3.0, 3.0]);
    // The moves keep the line of the subprogram's text.
    assert_eq!(moves(&p)[1].line, 6);
    assert!(p.warnings.is_empty());
    // L0 runs nothing; no L runs it once; nesting works.
    assert_eq!(ok(&sub.replace("L3", "L0")).moves().count(), 2);
    assert_eq!(ok(&sub.replace(" L3", "")).moves().count(), 3);
    let nested = "M98 P1\nM2\nO1\nM98 P2 L2\nM99\nO2\nG91 G0 X1\nM99\n";
    assert_eq!(last_end(&ok(nested)).x, 2.0);
    // What cannot run.
    let e = err("G0 X0\nM98 P7\nM2\n");
    assert_eq!(e.line, 2);
    assert!(e.to_string().contains("not in this file"), "{e}");
    let e = err("G0 X0\nM99\n");
    assert_eq!(e.line, 2);
    assert!(e.to_string().contains("outside a subprogram"), "{e}");
    let e = err("M98 P1\nM2\nO1\nM98 P1\nM99\n");
    assert!(e.to_string().contains("nested more than 10"), "{e}");
    let e = err("M98 P1\nM2\nO1\nG0 X1\n");
    assert!(e.to_string().contains("ends inside a subprogram"), "{e}");
    assert!(err("M98\n").to_string().contains("M98 needs P"));
    assert!(err("M99 P3\n").to_string().contains("P word is not used"));
}

#[test]
fn cutter_compensation_offsets_lines_rounds_convex_and_trims_concave_corners() {
    // Tool 1: 2 mm diameter. Derived by hand from RS274/NGC's rules:
    // the entry ends tangent to the radius circle about (0, 0); the left
    // turn at (0, 0) is convex for a left-side tool (an arc about the
    // corner); the left turns at (10, 0) and (10, 10) are concave (the
    // offset lines y = 1, x = 9, y = 9 meet).
    let config = with_tools(&[(1, 0.0, 2.0)]);
    let p = parse_with(
        "G21 F100\nG0 X-10 Y-10\nG41 D1\nG1 X0 Y0\nG1 X10 Y0\nG1 X10 Y10\nG1 X0 Y10\nG40\nG0 X-10 Y20\nM2\n",
        &config,
    );
    let m = moves(&p);
    let h = std::f64::consts::FRAC_1_SQRT_2;
    assert_eq!(m.len(), 7, "{m:?}");
    assert_pos(m[1].end, -h, h, 0.0, 0.0, 0.0);
    assert!(
        matches!(
            m[2].kind,
            MoveKind::Arc {
                clockwise: true,
                turns: 1,
                ..
            }
        ),
        "{:?}",
        m[2]
    );
    let c = center_of(&m[2]);
    assert!(close(c.x, 0.0) && close(c.y, 0.0), "{c:?}");
    assert_pos(m[2].end, 0.0, 1.0, 0.0, 0.0, 0.0);
    assert_pos(m[3].end, 9.0, 1.0, 0.0, 0.0, 0.0);
    assert_pos(m[4].end, 9.0, 9.0, 0.0, 0.0, 0.0);
    assert_pos(m[5].end, 0.0, 9.0, 0.0, 0.0, 0.0);
    // Each move starts where the previous one ends, trimmed ends included.
    for pair in m.windows(2) {
        assert_pos(
            pair[1].start,
            pair[0].end.x,
            pair[0].end.y,
            pair[0].end.z,
            0.0,
            0.0,
        );
    }
    // The exit move runs from the compensated point.
    assert_pos(m[6].end, -10.0, 20.0, 0.0, 0.0, 0.0);
    // G42 on the same path puts the tool on the other side.
    let p = parse_with(
        "G21 F100\nG0 X-10 Y1\nG42 D1\nG1 X0 Y0\nG1 X10 Y0\nG40\nM2\n",
        &config,
    );
    assert!(close(last_end(&p).y, -1.0), "{:?}", last_end(&p));
    // A zero-radius tool cuts the programmed path.
    let zero = with_tools(&[(1, 0.0, 0.0)]);
    let p = parse_with(
        "G21 F100\nG0 X-10\nG41 D1\nG1 X0 Y0\nG1 X10\nG40\nM2\n",
        &zero,
    );
    assert_pos(last_end(&p), 10.0, 0.0, 0.0, 0.0, 0.0);
}

#[test]
fn cutter_compensation_refuses_what_would_gouge() {
    let config = with_tools(&[(1, 0.0, 2.0)]);
    // Entry move no longer than the radius.
    let e = err_with("G21 F100\nG0 X0 Y0\nG41 D1\nG1 X0.5\n", &config);
    assert_eq!(e.line, 4);
    assert!(e.to_string().contains("entry move is not longer"), "{e}");
    // A slot narrower than the tool: the pulled-back corner reverses the move.
    let e = err_with(
        "G21 F100\nG0 X-10 Y-10\nG41 D1\nG1 X0 Y0\nG1 X10 Y0\nG1 Y0.5\nG1 X0\nM2\n",
        &config,
    );
    assert_eq!(e.line, 7);
    assert!(e.to_string().contains("without gouging"), "{e}");
    // An inside arc smaller than the tool.
    let e = err_with(
        "G21 F100\nG0 X-10 Y-10\nG41 D1\nG1 X0 Y0\nG3 X1 Y1 R0.8\nM2\n",
        &config,
    );
    assert!(
        e.to_string().contains("not smaller than this arc's radius"),
        "{e}"
    );
    // The rules around it.
    assert!(err_with("G19 G41 D1\n", &config)
        .to_string()
        .contains("XY (G17) and XZ (G18)"));
    assert!(err_with("G41 D1\nG42 D1\n", &config)
        .to_string()
        .contains("already on"));
    assert!(err_with("G41 D1\nG18\n", &config)
        .to_string()
        .contains("plane change"));
    assert!(err_with("G41 D1\nG92 X0\n", &config)
        .to_string()
        .contains("G40 first"));
    assert!(err_with("G41 D1\nG55\n", &config)
        .to_string()
        .contains("G40 first"));
    assert!(err_with("G41 D1\nG28\n", &config)
        .to_string()
        .contains("G40 first"));
    assert!(err_with("T1 M6\nG41\nT1 M6\n", &config)
        .to_string()
        .contains("tool change"));
    let e = err_with("G21 F100\nG0 X-10\nG41 D1\nG2 X0 Y0 R6\n", &config);
    assert!(
        e.to_string()
            .contains("unsupported: an arc as the first move"),
        "{e}"
    );
}

#[test]
fn an_arc_with_only_a_centre_is_a_full_circle_and_g53_takes_the_tool_tip() {
    let p = ok("G0 X1 Y1\nG2 I0.5 J0.5 F30\nM2\n");
    let m = moves(&p)[1];
    assert_pos(m.end, 1.0, 1.0, 0.0, 0.0, 0.0);
    assert!((m.length_mm() - std::f64::consts::PI * 2.0 * 0.5f64.hypot(0.5)).abs() < 1e-9);
    // R alone still needs an end point.
    assert!(err("G0 X1\nG2 R1 F30\n")
        .to_string()
        .contains("no end point"));
    // G53 Z0 under a 2.54 mm tool: the tip at machine Z0, the spindle above.
    let config = with_tools(&[(1, 2.54, 0.0)]);
    let p = parse_with("T1 M6 G43 H1\nG53 G0 Z0\nM2\n", &config);
    assert!(close(last_end(&p).z, 2.54));
    // Polar coordinates are refused by line.
    assert!(err("G0 X0\nG0 @1 ^30\n")
        .to_string()
        .contains("line 2: unsupported: polar"));
}
