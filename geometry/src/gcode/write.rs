//! Moves → text: the one-line listing `mendcell gcode check --moves` prints,
//! and G-code that reproduces a list of moves (tests, the post-processor).

use super::{CanonicalMove, MoveKind};

/// `rapid|feed|arc X Y Z A B F`, machine units (mm, degrees, mm/min), four
/// decimals; `-` for the feed of a rapid. Values that round to zero print as
/// `0.0000`, never `-0.0000`, so listings from two interpreters diff cleanly.
pub fn format_move(m: &CanonicalMove) -> String {
    let kind = match m.kind {
        MoveKind::Rapid => "rapid",
        MoveKind::Feed => "feed",
        MoveKind::Arc { .. } => "arc",
    };
    let feed = m.feed_mm_per_min.map_or_else(|| "-".to_owned(), fixed4);
    let e = &m.end;
    format!(
        "{kind} {} {} {} {} {} {feed}",
        fixed4(e.x),
        fixed4(e.y),
        fixed4(e.z),
        fixed4(e.a),
        fixed4(e.b)
    )
}

fn fixed4(v: f64) -> String {
    if v.abs() < 0.00005 {
        "0.0000".to_owned()
    } else {
        format!("{v:.4}")
    }
}

/// G-code (G21, G90, absolute arc centres G90.1) that moves through `moves`
/// when run from the first move's start with zero work offsets. Numbers are
/// written with Rust's shortest round-trip formatting, so reading the text
/// back gives the same f64 values.
pub fn to_gcode(moves: &[CanonicalMove]) -> String {
    let mut text = String::from("G21 G90 G90.1 G94 G17\n");
    for m in moves {
        let e = &m.end;
        let axes = format!("X{} Y{} Z{} A{} B{}", e.x, e.y, e.z, e.a, e.b);
        let feed = m
            .feed_mm_per_min
            .map(|f| format!(" F{f}"))
            .unwrap_or_default();
        let line = match m.kind {
            MoveKind::Rapid => format!("G0 {axes}"),
            MoveKind::Feed => format!("G1 {axes}{feed}"),
            MoveKind::Arc {
                plane,
                center,
                clockwise,
                turns,
            } => {
                let g = if clockwise { "G2" } else { "G3" };
                let (u, v, _) = plane.axes();
                let c = [center.x, center.y, center.z];
                let letters = ['I', 'J', 'K'];
                let p = if turns > 1 {
                    format!(" P{turns}")
                } else {
                    String::new()
                };
                format!(
                    "{} {g} {axes} {}{} {}{}{p}{feed}",
                    plane.gcode(),
                    letters[u],
                    c[u],
                    letters[v],
                    c[v]
                )
            }
        };
        text.push_str(&line);
        text.push('\n');
    }
    text.push_str("M2\n");
    text
}
