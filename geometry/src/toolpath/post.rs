//! The KMotionCNC post-processor: planned operations → the cell's dialect
//! (PROTOCOLS.md "Program dialect", thesis Table 4.1). Header G21 G90 G94
//! G17, the tool's fixture offset (G55–G58 mills, G59 torch), comments with
//! job and region, A/B words for table moves at safe height (G53 Z), the
//! cell's M-codes from the `[post]` table. Programs use only words LinuxCNC's
//! `rs274` also reads (the cell's M100–M119 aside), so an independent
//! interpreter can check every program (server/tests/toolpath_rs274.rs).

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::{Op, ToolpathConfig, ToolpathError};

/// `[post]`: how the cell's controller spells each action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PostConfig {
    /// Fixture offset of the milling tool: G55, G56, G57 or G58.
    pub mill_fixture: String,
    /// Fixture offset of the PTA torch: G59.
    pub torch_fixture: String,
    /// The offsets' values as set on the controller (machine X Y Z of the
    /// offset origin), mm; the twin reads the programs with them.
    pub mill_offset_mm: [f64; 3],
    pub torch_offset_mm: [f64; 3],
    pub arc_on: u32,
    pub arc_off: u32,
    pub arc_current: u32,
    pub gas_flow: u32,
    pub pilot_on: u32,
    pub pilot_off: u32,
    pub powder_on: u32,
    pub powder_off: u32,
    pub clearance_up: u32,
    pub clearance_down: u32,
    /// Spindle on / off (standard M3 / M5; the thesis table prints them
    /// swapped, PROTOCOLS.md).
    pub spindle_on: u32,
    pub spindle_off: u32,
    pub program_end: u32,
    /// Amperes per M102 code step (thesis: P10 = 10 A).
    pub amps_per_code: f64,
    /// Litres per minute per M103 code step.
    pub l_per_min_per_code: f64,
}

impl Default for PostConfig {
    fn default() -> Self {
        PostConfig {
            mill_fixture: "G55".to_owned(),
            torch_fixture: "G59".to_owned(),
            mill_offset_mm: [0.0; 3],
            torch_offset_mm: [0.0; 3],
            arc_on: 100,
            arc_off: 101,
            arc_current: 102,
            gas_flow: 103,
            pilot_on: 104,
            pilot_off: 105,
            powder_on: 106,
            powder_off: 107,
            clearance_up: 108,
            clearance_down: 109,
            spindle_on: 3,
            spindle_off: 5,
            program_end: 30,
            amps_per_code: 1.0,
            l_per_min_per_code: 0.1,
        }
    }
}

/// G54 = 0 … G59 = 5.
pub(crate) fn fixture_index(word: &str) -> Option<usize> {
    match word.trim().to_ascii_uppercase().as_str() {
        "G54" => Some(0),
        "G55" => Some(1),
        "G56" => Some(2),
        "G57" => Some(3),
        "G58" => Some(4),
        "G59" => Some(5),
        _ => None,
    }
}

impl PostConfig {
    pub fn validate(&self) -> Result<(), ToolpathError> {
        if !matches!(fixture_index(&self.mill_fixture), Some(1..=4)) {
            return Err(ToolpathError::BadPost {
                key: "mill_fixture",
                value: self.mill_fixture.clone(),
                expected: "G55, G56, G57 or G58 (PROTOCOLS.md: G55–G58 milling tools)",
            });
        }
        if fixture_index(&self.torch_fixture) != Some(5) {
            return Err(ToolpathError::BadPost {
                key: "torch_fixture",
                value: self.torch_fixture.clone(),
                expected: "G59 (PROTOCOLS.md: the PTA torch)",
            });
        }
        let cell = [
            ("arc_on", self.arc_on),
            ("arc_off", self.arc_off),
            ("arc_current", self.arc_current),
            ("gas_flow", self.gas_flow),
            ("pilot_on", self.pilot_on),
            ("pilot_off", self.pilot_off),
            ("powder_on", self.powder_on),
            ("powder_off", self.powder_off),
            ("clearance_up", self.clearance_up),
            ("clearance_down", self.clearance_down),
        ];
        for (i, (key, code)) in cell.iter().enumerate() {
            if !(100..=119).contains(code) {
                return Err(ToolpathError::BadPost {
                    key,
                    value: format!("M{code}"),
                    expected: "one of the cell's own codes M100–M119",
                });
            }
            if cell[..i].iter().any(|(_, c)| c == code) {
                return Err(ToolpathError::BadPost {
                    key,
                    value: format!("M{code}"),
                    expected: "a code no other action in [post] uses",
                });
            }
        }
        let standard = [
            ("spindle_on", self.spindle_on, [3, 4]),
            ("spindle_off", self.spindle_off, [5, 5]),
        ];
        for (key, code, allowed) in standard {
            if !allowed.contains(&code) {
                return Err(ToolpathError::BadPost {
                    key,
                    value: format!("M{code}"),
                    expected: "M3 or M4 to start the spindle, M5 to stop it",
                });
            }
        }
        if !matches!(self.program_end, 2 | 30) {
            return Err(ToolpathError::BadPost {
                key: "program_end",
                value: format!("M{}", self.program_end),
                expected: "M2 or M30",
            });
        }
        for (key, v) in [
            ("amps_per_code", self.amps_per_code),
            ("l_per_min_per_code", self.l_per_min_per_code),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ToolpathError::BadPost {
                    key,
                    value: v.to_string(),
                    expected: "a positive number of physical units per code step",
                });
            }
        }
        Ok(())
    }

    /// The 6-bit arc-current code for `amps` (thesis §4.4).
    pub fn current_code(&self, amps: f64) -> Result<u32, ToolpathError> {
        six_bit(
            amps / self.amps_per_code,
            "toolpath.deposit.arc_current_a",
            amps,
        )
    }

    /// The 6-bit powder-gas code for `l_per_min`.
    pub fn gas_code(&self, l_per_min: f64) -> Result<u32, ToolpathError> {
        six_bit(
            l_per_min / self.l_per_min_per_code,
            "toolpath.deposit.powder_gas_l_per_min",
            l_per_min,
        )
    }
}

fn six_bit(code: f64, key: &'static str, value: f64) -> Result<u32, ToolpathError> {
    let c = code.round();
    if c.is_finite() && (0.0..=63.0).contains(&c) {
        Ok(c as u32)
    } else {
        Err(ToolpathError::BadConfig {
            key,
            value,
            expected: "a value whose code (value / [post] units per code) is 0 to 63",
        })
    }
}

/// mill.nc.
pub(crate) fn mill_program(ops: &[Op], cfg: &ToolpathConfig) -> Result<String, ToolpathError> {
    let tool = cfg.mill_tool()?;
    let p = &cfg.post;
    let mut head = String::new();
    let _ = writeln!(
        head,
        "(mendcell mill program: job {})",
        comment_text(&cfg.job)
    );
    let _ = writeln!(
        head,
        "(tool T{} {} D{:.3} {} flutes, {} rpm, feed {} plunge {} mm/min)",
        tool.number,
        comment_text(&tool.name),
        tool.diameter_mm,
        tool.flutes,
        tool.rpm,
        tool.feed_mm_per_min,
        tool.plunge_mm_per_min
    );
    let _ = writeln!(head, "G21 G90 G94 G17");
    let _ = writeln!(
        head,
        "{} (milling fixture offset)",
        p.mill_fixture.trim().to_ascii_uppercase()
    );
    let _ = writeln!(
        head,
        "M{} (clearance unit up: torch out of the way)",
        p.clearance_up
    );
    let _ = writeln!(head, "G53 G0 Z{}", num(cfg.safe_z_mm));
    let _ = writeln!(head, "T{} M6", tool.number);
    Ok(body(head, ops, cfg, p.mill_offset_mm, true))
}

/// deposit.nc.
pub(crate) fn deposit_program(ops: &[Op], cfg: &ToolpathConfig) -> Result<String, ToolpathError> {
    let p = &cfg.post;
    let d = &cfg.deposit;
    let mut head = String::new();
    let _ = writeln!(
        head,
        "(mendcell deposit program: job {})",
        comment_text(&cfg.job)
    );
    let _ = writeln!(
        head,
        "(PTA: layer {} bead {} overlap {} standoff {} mm, {} A, powder gas {} l/min, {} mm/min)",
        d.layer_height_mm,
        d.bead_width_mm,
        d.overlap,
        d.standoff_mm,
        d.arc_current_a,
        d.powder_gas_l_per_min,
        d.feed_mm_per_min
    );
    let _ = writeln!(head, "G21 G90 G94 G17");
    let _ = writeln!(head, "G53 G0 Z{}", num(cfg.safe_z_mm));
    let _ = writeln!(
        head,
        "{} (PTA torch fixture offset)",
        p.torch_fixture.trim().to_ascii_uppercase()
    );
    let _ = writeln!(
        head,
        "M{} (clearance unit down: torch in working position)",
        p.clearance_down
    );
    Ok(body(head, ops, cfg, p.torch_offset_mm, false))
}

fn body(
    mut text: String,
    ops: &[Op],
    cfg: &ToolpathConfig,
    offset: [f64; 3],
    mill: bool,
) -> String {
    let p = &cfg.post;
    let mut feed = f64::NAN;
    let mut spindle_on = false;
    let xyz = |q: &crate::math::Point3| {
        format!(
            "X{} Y{} Z{}",
            num(q.x - offset[0]),
            num(q.y - offset[1]),
            num(q.z - offset[2])
        )
    };
    for op in ops {
        match op {
            Op::Comment(c) => {
                let _ = writeln!(text, "({})", comment_text(c));
            }
            Op::SafeZ => {
                let _ = writeln!(text, "G53 G0 Z{}", num(cfg.safe_z_mm));
            }
            Op::Table { a, b } => {
                let _ = writeln!(
                    text,
                    "G0 A{} B{} (table to the region's orientation)",
                    num(*a),
                    num(*b)
                );
            }
            Op::Rapid(q) => {
                let _ = writeln!(text, "G0 {}", xyz(q));
            }
            Op::Feed(q, f) => {
                if *f != feed {
                    feed = *f;
                    let _ = writeln!(text, "G1 {} F{}", xyz(q), num(*f));
                } else {
                    let _ = writeln!(text, "G1 {}", xyz(q));
                }
            }
            Op::Dwell(s) => {
                let _ = writeln!(text, "G4 P{}", num(*s));
            }
            Op::SpindleOn(rpm) => {
                spindle_on = true;
                let _ = writeln!(text, "M{} S{}", p.spindle_on, num(*rpm));
            }
            Op::SpindleOff => {
                spindle_on = false;
                let _ = writeln!(text, "M{}", p.spindle_off);
            }
            Op::Cell {
                code,
                p: word,
                what,
            } => match word {
                Some(v) => {
                    let _ = writeln!(text, "M{code} P{v} ({what})");
                }
                None => {
                    let _ = writeln!(text, "M{code} ({what})");
                }
            },
        }
    }
    if mill && spindle_on {
        let _ = writeln!(text, "M{}", p.spindle_off);
    }
    let _ = writeln!(text, "G53 G0 Z{}", num(cfg.safe_z_mm));
    let _ = writeln!(text, "G0 A0 B0 (table home)");
    let _ = writeln!(text, "M{}", p.program_end);
    text
}

/// Four decimals (0.1 µm), no `-0`.
fn num(v: f64) -> String {
    let s = format!("{v:.4}");
    let t = s.trim_end_matches('0').trim_end_matches('.');
    if t == "-0" || t.is_empty() {
        "0".to_owned()
    } else {
        t.to_owned()
    }
}

/// Comment text without the characters that end or nest a comment.
fn comment_text(s: &str) -> String {
    s.chars()
        .map(|c| {
            if matches!(c, '(' | ')' | ';' | '\n' | '\r') || !c.is_ascii() {
                '_'
            } else {
                c
            }
        })
        .collect()
}
