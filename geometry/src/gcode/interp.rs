//! The modal interpreter: words of one line → canonical events, in the
//! RS274/NGC order of execution (NIST RS274/NGC v3, 3.8; LinuxCNC "G-code
//! overview: order of execution"): feed, speed, tool, tool change, spindle,
//! coolant, user M-codes, dwell, plane, units, coordinate system, distance
//! mode, G10/G28/G30/G92, motion, stop.

mod comp;

use super::arc::{self, ArcRequest};
use super::error::{GcodeError, GcodeErrorKind};
use super::lexer::{lex_line, Lexed, Word};
use super::{
    CanonicalMove, Event, GcodeConfig, MoveKind, Plane, Position, Program, SpindleState,
    WorkOffsets,
};

const MM_PER_INCH: f64 = 25.4;
/// LinuxCNC's arc end-radius tolerance under G20 (interp_internal.hh,
/// TOLERANCE_INCH).
const INCH_ARC_TOLERANCE_MM: f64 = 0.0002 * MM_PER_INCH;

/// Most nested `M98` calls (LinuxCNC allows ten levels of subroutines).
const MAX_CALL_DEPTH: usize = 10;
/// Most lines one program may execute through subprogram repeats: a
/// mistyped `L` count would otherwise run for hours here.
const MAX_LINES_EXECUTED: u64 = 20_000_000;

/// A subprogram call in progress (`M98 P… L…`).
struct Frame {
    /// Line index after the `M98`.
    return_to: usize,
    /// First line index of the subprogram body.
    body: usize,
    /// Repeats still to run after this one.
    remaining: u32,
}

/// Interprets a whole program. Reading stops at M2 / M30 or at the `%` that
/// closes a program opened by `%` (RS274/NGC 3.3); a `%` anywhere else, or
/// program text after the closing `%`, is an error that names the line.
/// `M98 P<n> L<k>` runs the block labelled `O<n>` in the same file up to its
/// `M99`, k times (KMotionCNC and Fanuc subprograms).
pub fn parse_program(text: &str, config: &GcodeConfig) -> Result<Program, GcodeError> {
    let lines: Vec<&str> = text.split('\n').collect();
    let labels = find_labels(&lines);
    let mut state = State::new(config);
    let mut events = Vec::new();
    let mut warnings = Vec::new();
    let mut seen_content = false;
    let mut opened_by_percent = false;
    let mut ended = false;
    let mut stack: Vec<Frame> = Vec::new();
    let mut executed: u64 = 0;
    let mut pc = 0;
    while pc < lines.len() {
        let line = pc + 1;
        executed += 1;
        if executed > MAX_LINES_EXECUTED {
            return Err(GcodeErrorKind::Rule(
                "the program runs more than 20 million lines through M98 repeats; check the L counts",
            )
            .at(line));
        }
        match lex_line(lines[pc], line, config.block_delete)? {
            Lexed::Empty => {}
            Lexed::Percent => {
                if !seen_content {
                    seen_content = true;
                    opened_by_percent = true;
                } else if opened_by_percent && stack.is_empty() {
                    check_nothing_after(&lines, pc, config)?;
                    ended = true;
                    break;
                } else {
                    return Err(GcodeErrorKind::Syntax(
                        "'%' in the middle of the program: only a program whose first line is '%' \
                         may end with a '%' line, and nothing after it would run; remove it or \
                         make it a comment '( … )'"
                            .into(),
                    )
                    .at(line));
                }
            }
            Lexed::Words(words) => {
                seen_content = true;
                match state.execute(&words, line, config, &mut events)? {
                    Flow::Continue => {}
                    Flow::Stop => {
                        ended = true;
                        break;
                    }
                    Flow::Call { label, count } => {
                        if count == 0 {
                            pc += 1;
                            continue;
                        }
                        let Some(&at) = labels.get(&label) else {
                            return Err(GcodeErrorKind::Rule(
                                "M98 calls a subprogram that is not in this file: add its O-number line \
                                 (e.g. O100) and body ending in M99 after the main program's M2/M30",
                            )
                            .at(line));
                        };
                        if stack.len() >= MAX_CALL_DEPTH {
                            return Err(GcodeErrorKind::Rule(
                                "M98 nested more than 10 deep; a subprogram probably calls itself",
                            )
                            .at(line));
                        }
                        stack.push(Frame {
                            return_to: pc + 1,
                            body: at + 1,
                            remaining: count - 1,
                        });
                        pc = at + 1;
                        continue;
                    }
                    Flow::Return => {
                        let Some(frame) = stack.last_mut() else {
                            return Err(GcodeErrorKind::Rule(
                                "M99 outside a subprogram would restart the program forever; \
                                 end the main program with M2 or M30",
                            )
                            .at(line));
                        };
                        if frame.remaining > 0 {
                            frame.remaining -= 1;
                            pc = frame.body;
                        } else {
                            pc = frame.return_to;
                            stack.pop();
                        }
                        continue;
                    }
                }
            }
        }
        pc += 1;
    }
    if !stack.is_empty() {
        return Err(GcodeErrorKind::Rule(
            "the file ends inside a subprogram called by M98; end its body with M99",
        )
        .at(lines.len()));
    }
    if !ended {
        warnings.push(
            GcodeErrorKind::Rule(if opened_by_percent {
                "the program opened with '%' but ends without M2, M30 or a closing '%'; \
                 it runs to the end of the file (RS274/NGC would refuse it)"
            } else {
                "the program ends without M2 or M30; it runs to the end of the file \
                 (RS274/NGC would refuse it)"
            })
            .at(lines.len()),
        );
    }
    Ok(Program { events, warnings })
}

/// After a closing `%`: any program text that follows would never run, so
/// the file is refused at the `%` (RS274/NGC ignores it silently).
fn check_nothing_after(
    lines: &[&str],
    percent: usize,
    config: &GcodeConfig,
) -> Result<(), GcodeError> {
    for (index, raw) in lines.iter().enumerate().skip(percent + 1) {
        let dropped = !matches!(
            lex_line(raw, index + 1, config.block_delete),
            Ok(Lexed::Empty | Lexed::Percent)
        );
        if dropped {
            return Err(GcodeErrorKind::Syntax(format!(
                "this '%' ends the program, but line {} after it holds program text that would \
                 never run; remove the '%' or that text",
                index + 1
            ))
            .at(percent + 1));
        }
    }
    Ok(())
}

/// Subprogram labels: lines holding only an O-number (`O100`, `N5 O0100`,
/// with an optional comment), by number, first one wins.
fn find_labels(lines: &[&str]) -> std::collections::HashMap<u32, usize> {
    let mut labels = std::collections::HashMap::new();
    for (index, raw) in lines.iter().enumerate() {
        let mut rest = raw.trim();
        if let Some(after_n) = rest.strip_prefix(['N', 'n']) {
            rest = after_n
                .trim_start_matches(|c: char| c.is_ascii_digit())
                .trim_start();
        }
        let Some(after_o) = rest.strip_prefix(['O', 'o']) else {
            continue;
        };
        let digits: String = after_o.chars().take_while(|c| c.is_ascii_digit()).collect();
        let tail = after_o[digits.len()..].trim();
        let tail_ok = tail.is_empty() || tail.starts_with('(') || tail.starts_with(';');
        if let (Ok(n), true) = (digits.parse::<u32>(), tail_ok) {
            labels.entry(n).or_insert(index);
        }
    }
    labels
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Motion {
    Rapid,
    Feed,
    ArcCw,
    ArcCcw,
}

impl Motion {
    fn code(self) -> &'static str {
        match self {
            Motion::Rapid => "G0",
            Motion::Feed => "G1",
            Motion::ArcCw => "G2",
            Motion::ArcCcw => "G3",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    Continue,
    Stop,
    /// M98: run subprogram `O<label>` `count` times.
    Call {
        label: u32,
        count: u32,
    },
    /// M99: back to the caller.
    Return,
}

/// Non-modal (group 0) commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NonModal {
    Dwell,
    SetOffsets,
    Home,
    Home2,
    MachineCoords,
    SetG92,
    /// G92.1: offsets and their saved copy to zero.
    ResetG92,
    /// G92.2: offsets to zero, the saved copy kept.
    SuspendG92,
    /// G92.3: offsets back from the saved copy.
    RestoreG92,
    /// G52: local offset, the axis words are the offset itself.
    LocalOffset,
}

/// Tool length offset (RS274/NGC group 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ToolLength {
    /// G43 [H…]: from the tool table.
    Table,
    /// G43.1: from the axis words.
    Dynamic,
    /// G43.2: added to the one in effect (H… or axis words).
    Add,
    /// G49.
    Off,
}

/// Cutter radius compensation (RS274/NGC group 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CutterComp {
    Off,
    /// G41 / G42 with the radius of tool D (or the tool in the spindle).
    Table {
        left: bool,
    },
    /// G41.1 / G42.1 D<diameter>.
    Dynamic {
        left: bool,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GCode {
    Motion(Option<Motion>),
    Plane(Plane),
    Distance {
        absolute: bool,
    },
    ArcDistance {
        absolute: bool,
    },
    FeedPerMinute,
    Units {
        metric: bool,
    },
    CutterComp(CutterComp),
    ToolLength(ToolLength),
    CoordSys(usize),
    /// G61, G61.1, G64: path blending, no effect on geometry.
    PathControl,
    /// G98, G99: canned-cycle retract, no effect without canned cycles.
    Retract,
    NonModal(NonModal),
}

/// Modal groups (RS274/NGC Table 4), named for messages.
fn group_of(g: GCode) -> &'static str {
    match g {
        GCode::Motion(_) => "motion (G0 G1 G2 G3 G80)",
        GCode::Plane(_) => "plane (G17 G18 G19)",
        GCode::Distance { .. } => "distance mode (G90 G91)",
        GCode::ArcDistance { .. } => "arc distance mode (G90.1 G91.1)",
        GCode::FeedPerMinute => "feed mode (G93 G94 G95)",
        GCode::Units { .. } => "units (G20 G21)",
        GCode::CutterComp(_) => "cutter compensation (G40 G41 G42)",
        GCode::ToolLength(_) => "tool length offset (G43 G43.1 G43.2 G49)",
        GCode::CoordSys(_) => "coordinate system (G54–G59)",
        GCode::PathControl => "path control (G61 G64)",
        GCode::Retract => "retract mode (G98 G99)",
        GCode::NonModal(_) => "non-modal (G4 G10 G28 G30 G53 G92)",
    }
}

const CANNED: &str = "have the post-processor expand canned cycles into G0/G1 moves";

/// `code` is ten times the G number (G90.1 → 901), as LinuxCNC keeps it.
fn classify_g(code: u32, name: &str) -> Result<GCode, GcodeErrorKind> {
    let unsupported = |what: &str, hint: &'static str| {
        Err(GcodeErrorKind::unsupported(
            format!("{name} ({what})"),
            hint,
        ))
    };
    Ok(match code {
        0 => GCode::Motion(Some(Motion::Rapid)),
        10 => GCode::Motion(Some(Motion::Feed)),
        20 => GCode::Motion(Some(Motion::ArcCw)),
        30 => GCode::Motion(Some(Motion::ArcCcw)),
        800 => GCode::Motion(None),
        40 => GCode::NonModal(NonModal::Dwell),
        100 => GCode::NonModal(NonModal::SetOffsets),
        170 => GCode::Plane(Plane::Xy),
        180 => GCode::Plane(Plane::Xz),
        190 => GCode::Plane(Plane::Yz),
        200 => GCode::Units { metric: false },
        210 => GCode::Units { metric: true },
        280 => GCode::NonModal(NonModal::Home),
        300 => GCode::NonModal(NonModal::Home2),
        400 => GCode::CutterComp(CutterComp::Off),
        410 => GCode::CutterComp(CutterComp::Table { left: true }),
        420 => GCode::CutterComp(CutterComp::Table { left: false }),
        411 => GCode::CutterComp(CutterComp::Dynamic { left: true }),
        421 => GCode::CutterComp(CutterComp::Dynamic { left: false }),
        430 => GCode::ToolLength(ToolLength::Table),
        431 => GCode::ToolLength(ToolLength::Dynamic),
        432 => GCode::ToolLength(ToolLength::Add),
        490 => GCode::ToolLength(ToolLength::Off),
        520 => GCode::NonModal(NonModal::LocalOffset),
        530 => GCode::NonModal(NonModal::MachineCoords),
        540 | 550 | 560 | 570 | 580 | 590 => GCode::CoordSys(((code - 540) / 10) as usize),
        610 | 611 | 640 => GCode::PathControl,
        900 => GCode::Distance { absolute: true },
        910 => GCode::Distance { absolute: false },
        901 => GCode::ArcDistance { absolute: true },
        911 => GCode::ArcDistance { absolute: false },
        920 => GCode::NonModal(NonModal::SetG92),
        921 => GCode::NonModal(NonModal::ResetG92),
        922 => GCode::NonModal(NonModal::SuspendG92),
        923 => GCode::NonModal(NonModal::RestoreG92),
        940 => GCode::FeedPerMinute,
        980 | 990 => GCode::Retract,
        50..=52 => return unsupported("spline", "convert splines to G1/G2/G3 in CAM"),
        70 | 80 => return unsupported("lathe diameter mode", "this cell is a mill"),
        330 | 331 | 760 => {
            return unsupported("spindle-synchronised motion", "this cell does not thread")
        }
        382..=385 => return unsupported("probing", "the cell measures with the scanner (M119)"),
        730 | 740 | 810..=890 => return unsupported("canned cycle", CANNED),
        930 => return unsupported("inverse-time feed", "post G94 feed per minute"),
        950 => return unsupported("feed per revolution", "post G94 feed per minute"),
        281 | 301 => {
            return unsupported(
                "set home position",
                "G28/G30 home positions come from config.toml",
            )
        }
        591..=593 => {
            return unsupported(
                "extra coordinate systems",
                "this cell has G54–G59 (config.toml work offsets)",
            )
        }
        _ => {
            return Err(GcodeErrorKind::UnknownCode {
                letter: 'G',
                code: name.to_owned(),
            })
        }
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MGroup {
    Stop,
    ToolChange,
    Spindle,
    Coolant,
    User,
    /// M98 / M99.
    Subprogram,
}

fn classify_m(code: u32, name: &str) -> Result<MGroup, GcodeErrorKind> {
    Ok(match code {
        0 | 1 | 2 | 30 => MGroup::Stop,
        6 => MGroup::ToolChange,
        3..=5 => MGroup::Spindle,
        7..=9 => MGroup::Coolant,
        100..=119 => MGroup::User,
        98 | 99 => MGroup::Subprogram,
        _ => {
            return Err(GcodeErrorKind::unsupported(
                format!("M-code {name}"),
                "the cell knows M0 M1 M2 M3 M4 M5 M6 M7 M8 M9 M30 and M100–M119",
            ))
        }
    })
}

/// Axis letters in `Position` order.
const AXES: [char; 5] = ['X', 'Y', 'Z', 'A', 'B'];

/// The words of one line, checked for duplicates.
struct Block {
    gcodes: Vec<(GCode, String)>,
    mcodes: Vec<(u32, MGroup, String)>,
    values: [Option<f64>; 26],
}

impl Block {
    fn get(&self, letter: char) -> Option<f64> {
        self.values[letter_index(letter)]
    }

    fn has(&self, letter: char) -> bool {
        self.get(letter).is_some()
    }

    fn g(&self, pred: impl Fn(GCode) -> bool) -> Option<GCode> {
        self.gcodes.iter().map(|(g, _)| *g).find(|g| pred(*g))
    }

    fn m(&self, group: MGroup) -> Vec<u32> {
        self.mcodes
            .iter()
            .filter(|(_, g, _)| *g == group)
            .map(|(c, _, _)| *c)
            .collect()
    }

    fn axis_words(&self) -> impl Iterator<Item = (usize, char, f64)> + '_ {
        AXES.iter()
            .enumerate()
            .filter_map(|(i, &l)| self.get(l).map(|v| (i, l, v)))
    }
}

/// (x, y) rotated by `deg` about Z.
fn rotate(x: f64, y: f64, deg: f64) -> (f64, f64) {
    if deg == 0.0 {
        return (x, y);
    }
    let (s, c) = deg.to_radians().sin_cos();
    (x * c - y * s, x * s + y * c)
}

fn letter_index(letter: char) -> usize {
    (letter as usize).saturating_sub('A' as usize).min(25)
}

/// Ten times a G number, if it has at most one decimal.
fn tenths(value: f64) -> Option<u32> {
    let t = (value * 10.0).round();
    ((value * 10.0 - t).abs() < 1e-6 && (0.0..1.0e6).contains(&t)).then_some(t as u32)
}

fn integer(value: f64) -> Option<u32> {
    let r = value.round();
    ((value - r).abs() < 1e-9 && (0.0..1.0e9).contains(&r)).then_some(r as u32)
}

fn build_block(words: &[Word]) -> Result<Block, GcodeErrorKind> {
    let mut block = Block {
        gcodes: Vec::new(),
        mcodes: Vec::new(),
        values: [None; 26],
    };
    // G and M codes first, so that "D3 G42" reports the unsupported G42
    // rather than the D word that only G42 would use.
    let codes = words.iter().filter(|w| matches!(w.letter, 'G' | 'M'));
    let others = words.iter().filter(|w| !matches!(w.letter, 'G' | 'M'));
    for word in codes.chain(others) {
        match word.letter {
            'G' => {
                let name = word.code_name();
                let code = tenths(word.value).ok_or_else(|| GcodeErrorKind::UnknownCode {
                    letter: 'G',
                    code: name.clone(),
                })?;
                let g = classify_g(code, &name)?;
                // Mastercam's safety line "G0 G17 G40 G49 G80 G90" puts G80
                // next to G0; LinuxCNC lets the other motion code win.
                if let GCode::Motion(m) = g {
                    if let Some(slot) = block
                        .gcodes
                        .iter_mut()
                        .find(|(other, _)| matches!(other, GCode::Motion(_)))
                    {
                        match (slot.0, m) {
                            (GCode::Motion(None), Some(_)) => {
                                *slot = (g, name);
                                continue;
                            }
                            (GCode::Motion(Some(_)), None) => continue,
                            _ => {}
                        }
                    }
                }
                if let Some((_, first)) = block
                    .gcodes
                    .iter()
                    .find(|(other, _)| group_of(*other) == group_of(g))
                {
                    return Err(GcodeErrorKind::ModalConflict {
                        group: group_of(g),
                        first: first.clone(),
                        second: name,
                    });
                }
                block.gcodes.push((g, name));
            }
            'M' => {
                let name = word.code_name();
                let code = integer(word.value).ok_or_else(|| GcodeErrorKind::UnknownCode {
                    letter: 'M',
                    code: name.clone(),
                })?;
                let group = classify_m(code, &name)?;
                // M7 and M8 may share a line (LinuxCNC); any other pair in one
                // modal group is an error (RS274/NGC 3.4).
                let clash = block.mcodes.iter().find(|(other, g, _)| {
                    *g == group && !(group == MGroup::Coolant && *other + code == 15)
                });
                if let Some((_, _, first)) = clash {
                    return Err(GcodeErrorKind::ModalConflict {
                        group: m_group_name(group),
                        first: first.clone(),
                        second: name,
                    });
                }
                block.mcodes.push((code, group, name));
            }
            'O' => {
                if words.len() > 1 {
                    return Err(GcodeErrorKind::unsupported(
                        format!("O{} with other words on the line (O-word subroutines)", word.text),
                        "expand subroutines in the post-processor; a program number O… stands alone",
                    ));
                }
                // A bare program number (Fanuc / Mastercam "O0000"): nothing to do.
            }
            letter => {
                check_letter(letter)?;
                let slot = &mut block.values[letter_index(letter)];
                if slot.is_some() {
                    return Err(GcodeErrorKind::DuplicateWord { letter });
                }
                *slot = Some(word.value);
            }
        }
    }
    Ok(block)
}

fn m_group_name(group: MGroup) -> &'static str {
    match group {
        MGroup::Stop => "stopping (M0 M1 M2 M30)",
        MGroup::ToolChange => "tool change (M6)",
        MGroup::Spindle => "spindle (M3 M4 M5)",
        MGroup::Coolant => "coolant (M7 M8 M9)",
        MGroup::User => "cell action (M100–M119)",
        MGroup::Subprogram => "subprogram (M98 M99)",
    }
}

fn check_letter(letter: char) -> Result<(), GcodeErrorKind> {
    match letter {
        'X' | 'Y' | 'Z' | 'A' | 'B' | 'I' | 'J' | 'K' | 'R' | 'F' | 'S' | 'T' | 'P' | 'L' | 'Q'
        | 'D' | 'H' => Ok(()),
        'C' | 'U' | 'V' | 'W' => Err(GcodeErrorKind::unsupported(
            format!("{letter} axis"),
            "this cell has axes X Y Z (mm), A (table yaw) and B (table pitch), degrees",
        )),
        'E' => Err(GcodeErrorKind::unsupported(
            "E word (extruder axis of the RepRap / Marlin dialect)",
            "this is not RS274/NGC; the PTA torch is driven with M100–M107",
        )),
        other => Err(GcodeErrorKind::unsupported(
            format!("{other} word"),
            "RS274/NGC does not define it",
        )),
    }
}

struct State {
    pos: Position,
    metric: bool,
    absolute: bool,
    arc_absolute: bool,
    plane: Plane,
    motion: Option<Motion>,
    feed: Option<f64>,
    spindle: SpindleState,
    rpm: f64,
    tool_selected: Option<u32>,
    mist: bool,
    flood: bool,
    coord_sys: usize,
    offsets: WorkOffsets,
    /// Rotation about Z of each coordinate system (G10 L2/L20 R), degrees.
    rotation_deg: [f64; 6],
    g92: Position,
    /// The G92 offsets as parameters 5211– keep them, for G92.3.
    g92_saved: Position,
    tools: super::ToolTable,
    /// The tool M6 loaded (0: none).
    tool_in_spindle: u32,
    /// Tool length offset in effect (G43…), mm / degrees.
    tool_offset: Position,
    /// Cutter radius compensation while it is on.
    comp: Option<comp::Comp>,
}

impl State {
    fn new(config: &GcodeConfig) -> State {
        State {
            pos: config.start,
            metric: true,
            absolute: true,
            arc_absolute: false,
            plane: Plane::Xy,
            motion: None,
            feed: config.initial_feed_mm_per_min,
            spindle: SpindleState::Off,
            rpm: 0.0,
            tool_selected: None,
            mist: false,
            flood: false,
            coord_sys: 0,
            offsets: config.work_offsets,
            rotation_deg: [0.0; 6],
            g92: Position::ZERO,
            g92_saved: Position::ZERO,
            tools: config.tools.clone(),
            tool_in_spindle: 0,
            tool_offset: Position::ZERO,
            comp: None,
        }
    }

    fn unit(&self) -> f64 {
        if self.metric {
            1.0
        } else {
            MM_PER_INCH
        }
    }

    /// A program value of axis `i` in mm / degrees (A and B are never scaled).
    fn to_machine_units(&self, axis: usize, value: f64) -> f64 {
        if axis < 3 {
            value * self.unit()
        } else {
            value
        }
    }

    /// Program coordinates (the active coordinate system, G92 / G52 and the
    /// tool length offset applied) → machine. LinuxCNC's canonical layer
    /// does it in this order: G92 shift, rotation about Z, G5x origin, tool
    /// offset (emccanon.cc, rotate_and_offset_pos).
    fn to_machine(&self, p: Position) -> Position {
        let origin = self.offsets.get(self.coord_sys);
        let mut q = Position::ZERO;
        for i in 0..5 {
            q.set(i, p.get(i) + self.g92.get(i));
        }
        let (x, y) = rotate(q.x, q.y, self.rotation_deg[self.coord_sys]);
        q.x = x;
        q.y = y;
        for i in 0..5 {
            q.set(i, q.get(i) + origin.get(i) + self.tool_offset.get(i));
        }
        q
    }

    /// Cutter compensation with a real radius, if on.
    fn offset_comp(&self) -> Option<&comp::Comp> {
        self.comp.as_ref().filter(|c| c.radius > 0.0)
    }

    /// Machine → program coordinates, the inverse of `to_machine`.
    fn to_program(&self, m: Position) -> Position {
        let origin = self.offsets.get(self.coord_sys);
        let mut q = Position::ZERO;
        for i in 0..5 {
            q.set(i, m.get(i) - origin.get(i) - self.tool_offset.get(i));
        }
        let (x, y) = rotate(q.x, q.y, -self.rotation_deg[self.coord_sys]);
        q.x = x;
        q.y = y;
        for i in 0..5 {
            q.set(i, q.get(i) - self.g92.get(i));
        }
        q
    }

    /// Where the axis words of `block` point to (RS274/NGC 3.5.1: missing
    /// axes stay; G53 takes machine coordinates).
    fn target(&self, block: &Block, machine: bool) -> Position {
        if machine {
            // G53 places the controlled point (the tool tip) at the machine
            // coordinate; the spindle sits the tool length above it.
            let mut t = self.pos;
            for (i, _, v) in block.axis_words() {
                t.set(i, self.to_machine_units(i, v) + self.tool_offset.get(i));
            }
            return t;
        }
        // Under cutter compensation, missing and incremental coordinates
        // count from the programmed point, not the offset tool position.
        let from = self.offset_comp().map_or(self.pos, |c| c.programmed);
        let mut t = from;
        let current = self.to_program(from);
        let mut p = current;
        for (i, _, v) in block.axis_words() {
            let v = self.to_machine_units(i, v);
            p.set(i, if self.absolute { v } else { current.get(i) + v });
        }
        let moved = self.to_machine(p);
        // Unnamed axes keep their machine value exactly, except X and Y
        // under a rotated coordinate system, where they move together.
        let rotated = self.rotation_deg[self.coord_sys] != 0.0;
        let xy_named = block.has('X') || block.has('Y');
        for (i, &letter) in AXES.iter().enumerate() {
            let named = block.has(letter);
            if named || (rotated && xy_named && i < 2) {
                t.set(i, moved.get(i));
            }
        }
        t
    }

    fn execute(
        &mut self,
        words: &[Word],
        line: usize,
        config: &GcodeConfig,
        events: &mut Vec<Event>,
    ) -> Result<Flow, GcodeError> {
        let block = build_block(words).map_err(|k| k.at(line))?;
        self.execute_block(&block, line, config, events)
            .map_err(|k| k.at(line))
    }

    fn execute_block(
        &mut self,
        block: &Block,
        line: usize,
        config: &GcodeConfig,
        events: &mut Vec<Event>,
    ) -> Result<Flow, GcodeErrorKind> {
        // Units first so that every value on the line reads in them.
        if let Some(GCode::Units { metric }) = block.g(|g| matches!(g, GCode::Units { .. })) {
            self.metric = metric;
        }
        let non_modal = block
            .g(|g| matches!(g, GCode::NonModal(_)))
            .map(|g| match g {
                GCode::NonModal(n) => n,
                _ => NonModal::Dwell,
            });
        let explicit_motion = block.g(|g| matches!(g, GCode::Motion(_))).map(|g| match g {
            GCode::Motion(m) => m,
            _ => None,
        });
        let has_axes = block.axis_words().next().is_some();
        let tool_length = block
            .g(|g| matches!(g, GCode::ToolLength(_)))
            .map(|g| match g {
                GCode::ToolLength(t) => t,
                _ => ToolLength::Off,
            });
        let cutter_comp = block
            .g(|g| matches!(g, GCode::CutterComp(_)))
            .map(|g| match g {
                GCode::CutterComp(c) => c,
                _ => CutterComp::Off,
            });
        // G43.1, and G43.2 without H, take their offset from the axis words.
        let tool_axes = match tool_length {
            Some(ToolLength::Dynamic) => true,
            Some(ToolLength::Add) => !block.has('H'),
            _ => false,
        };
        let axis_user = tool_axes
            || matches!(
                non_modal,
                Some(
                    NonModal::SetOffsets
                        | NonModal::Home
                        | NonModal::Home2
                        | NonModal::SetG92
                        | NonModal::LocalOffset
                )
            );
        if axis_user && has_axes && matches!(explicit_motion, Some(Some(_))) {
            return Err(GcodeErrorKind::Rule(
                "a motion code and G10/G28/G30/G43.1/G52/G92 both want this line's axis words; \
                 put them on separate lines",
            ));
        }
        if tool_axes && non_modal.is_some() && has_axes {
            return Err(GcodeErrorKind::Rule(
                "G43.1/G43.2 and a G10/G28/G30/G52/G92 both want this line's axis words; \
                 put them on separate lines",
            ));
        }
        if has_axes && !axis_user && explicit_motion == Some(None) {
            return Err(GcodeErrorKind::Rule(
                "axis words on a line with G80 (motion cancelled); remove them or use G0/G1",
            ));
        }
        let motion_now = match explicit_motion {
            Some(m) => m,
            None => self.motion,
        };
        // The motion that runs on this line, if any.
        // "G2 I5" with no axis word: a full circle back to the start point
        // (LinuxCNC runs it; the end point defaults to the current one).
        let full_circle = !axis_user
            && !has_axes
            && matches!(motion_now, Some(Motion::ArcCw | Motion::ArcCcw))
            && ['I', 'J', 'K'].iter().any(|&l| block.has(l));
        let moving = if full_circle {
            motion_now
        } else if axis_user || !has_axes {
            None
        } else {
            match motion_now {
                Some(m) => Some(m),
                None => {
                    let letter = block.axis_words().next().map_or('X', |(_, l, _)| l);
                    return Err(GcodeErrorKind::AxisWithoutMotion { letter });
                }
            }
        };
        let is_arc = !axis_user && matches!(motion_now, Some(Motion::ArcCw | Motion::ArcCcw));
        self.check_word_users(block, non_modal, is_arc, moving, tool_length, cutter_comp)?;

        // 2. feed mode is G94 only (others are rejected as unsupported).
        // 3. feed rate, converted now: F is in the units in effect.
        if let Some(f) = block.get('F') {
            if f < 0.0 {
                return Err(GcodeErrorKind::BadValue {
                    what: "feed rate F",
                    value: f,
                    must: "it must not be negative",
                });
            }
            self.feed = Some(f * self.unit());
        }
        // 4. spindle speed.
        let new_speed = block.get('S');
        if let Some(s) = new_speed {
            if s < 0.0 {
                return Err(GcodeErrorKind::BadValue {
                    what: "spindle speed S",
                    value: s,
                    must: "it must not be negative",
                });
            }
            self.rpm = s;
        }
        // 5. tool select.
        if let Some(t) = block.get('T') {
            let tool = integer(t).ok_or(GcodeErrorKind::BadValue {
                what: "tool number T",
                value: t,
                must: "it must be a whole number ≥ 0",
            })?;
            // LinuxCNC refuses a tool its table lacks. An empty table is a
            // cell without one (our own posts name the mounted cutter).
            if !self.tools.is_empty() && tool != 0 && self.tools.get(tool).is_none() {
                return Err(GcodeErrorKind::Rule(
                    "T selects a tool that is not in the tool table; add it to [tools] in config.toml \
                     (or with G10 L1 before this line)",
                ));
            }
            self.tool_selected = Some(tool);
        }
        // 6. tool change.
        if !block.m(MGroup::ToolChange).is_empty() {
            if self.comp.is_some() {
                return Err(GcodeErrorKind::Rule(
                    "M6 tool change while cutter radius compensation is on; G40 first",
                ));
            }
            let tool = self.tool_selected.unwrap_or(0);
            self.tool_in_spindle = tool;
            events.push(Event::ToolChange { tool, line });
        }
        // 7. spindle on / off.
        match block.m(MGroup::Spindle).first() {
            Some(&code) => {
                self.spindle = match code {
                    3 => SpindleState::Clockwise,
                    4 => SpindleState::CounterClockwise,
                    _ => SpindleState::Off,
                };
                events.push(Event::Spindle {
                    state: self.spindle,
                    rpm: self.rpm,
                    line,
                });
            }
            None if new_speed.is_some() && self.spindle != SpindleState::Off => {
                events.push(Event::Spindle {
                    state: self.spindle,
                    rpm: self.rpm,
                    line,
                });
            }
            None => {}
        }
        // 8. coolant.
        let coolant = block.m(MGroup::Coolant);
        if !coolant.is_empty() {
            for code in coolant {
                match code {
                    7 => self.mist = true,
                    8 => self.flood = true,
                    _ => {
                        self.mist = false;
                        self.flood = false;
                    }
                }
            }
            events.push(Event::Coolant {
                mist: self.mist,
                flood: self.flood,
                line,
            });
        }
        // User M-codes run before dwell and motion (LinuxCNC order of execution).
        if let Some(&code) = block.m(MGroup::User).first() {
            events.push(Event::Action {
                code,
                p: block.get('P'),
                line,
            });
        }
        // 10. dwell.
        if non_modal == Some(NonModal::Dwell) {
            let seconds = block
                .get('P')
                .ok_or(GcodeErrorKind::Rule("G4 dwell needs P (seconds)"))?;
            if seconds < 0.0 {
                return Err(GcodeErrorKind::BadValue {
                    what: "G4 dwell P",
                    value: seconds,
                    must: "it must be ≥ 0 seconds",
                });
            }
            events.push(Event::Dwell { seconds, line });
        }
        // 11. plane: cutter compensation holds it.
        if let Some(GCode::Plane(p)) = block.g(|g| matches!(g, GCode::Plane(_))) {
            if self.comp.is_some() && p != self.plane {
                return Err(GcodeErrorKind::Rule(
                    "plane change while cutter radius compensation is on; G40 first",
                ));
            }
            self.plane = p;
        }
        // 15. cutter radius compensation, 16. tool length offset.
        if let Some(comp) = cutter_comp {
            self.set_cutter_comp(block, comp)?;
        }
        if let Some(mode) = tool_length {
            self.set_tool_length(block, mode)?;
        }
        // 17–18. coordinate system, distance modes.
        let offsets_change = matches!(
            non_modal,
            Some(
                NonModal::SetG92
                    | NonModal::LocalOffset
                    | NonModal::ResetG92
                    | NonModal::SuspendG92
                    | NonModal::RestoreG92
            )
        );
        let system_change = block
            .g(|g| matches!(g, GCode::CoordSys(i) if i != self.coord_sys))
            .is_some();
        if self.comp.is_some() && (offsets_change || system_change) {
            return Err(GcodeErrorKind::Rule(
                "coordinate system or G52/G92 offset change while cutter radius compensation \
                 is on; G40 first",
            ));
        }
        for (g, _) in &block.gcodes {
            match *g {
                GCode::CoordSys(i) => self.coord_sys = i,
                GCode::Distance { absolute } => self.absolute = absolute,
                GCode::ArcDistance { absolute } => self.arc_absolute = absolute,
                _ => {}
            }
        }
        // 19. G10 / G28 / G30 / G92.
        match non_modal {
            Some(NonModal::SetOffsets) => self.set_offsets(block, line)?,
            Some(NonModal::Home | NonModal::Home2) if self.comp.is_some() => {
                return Err(GcodeErrorKind::Rule(
                    "G28/G30 while cutter radius compensation is on; G40 first",
                ))
            }
            Some(NonModal::Home) => self.go_home(block, config.home, line, events),
            Some(NonModal::Home2) => self.go_home(block, config.home2, line, events),
            Some(NonModal::SetG92) => {
                if !has_axes {
                    return Err(GcodeErrorKind::Rule(
                        "G92 needs at least one axis word (the new coordinate of that axis)",
                    ));
                }
                // The new offset makes the current point read v (LinuxCNC
                // convert_axis_offsets): old offset + current − v.
                let current = self.to_program(self.pos);
                for (i, _, v) in block.axis_words() {
                    let v = self.to_machine_units(i, v);
                    self.g92.set(i, self.g92.get(i) + current.get(i) - v);
                }
                self.g92_saved = self.g92;
            }
            Some(NonModal::LocalOffset) => {
                // G52: the axis words are the local offset itself.
                for (i, _, v) in block.axis_words() {
                    self.g92.set(i, self.to_machine_units(i, v));
                }
                self.g92_saved = self.g92;
            }
            Some(NonModal::ResetG92) => {
                self.g92 = Position::ZERO;
                self.g92_saved = Position::ZERO;
            }
            Some(NonModal::SuspendG92) => self.g92 = Position::ZERO,
            Some(NonModal::RestoreG92) => self.g92 = self.g92_saved,
            _ => {}
        }
        // 20. motion.
        if let Some(m) = explicit_motion {
            self.motion = m;
        }
        let machine = non_modal == Some(NonModal::MachineCoords);
        if machine && self.comp.is_some() {
            return Err(GcodeErrorKind::Rule(
                "G53 while cutter radius compensation is on; G40 first",
            ));
        }
        if machine {
            if !matches!(motion_now, Some(Motion::Rapid | Motion::Feed)) {
                return Err(GcodeErrorKind::Rule(
                    "G53 (machine coordinates) works with G0 or G1 only",
                ));
            }
            if !self.absolute {
                return Err(GcodeErrorKind::Rule(
                    "G53 (machine coordinates) needs G90; switch to absolute distance mode",
                ));
            }
        }
        if let Some(motion) = moving {
            self.run_motion(block, motion, machine, line, config, events)?;
        } else if is_arc && ['I', 'J', 'K', 'R'].iter().any(|&l| block.has(l)) {
            let code = motion_now.map_or("G2", Motion::code);
            return Err(GcodeErrorKind::ArcWithoutEnd { code });
        }
        // 21. stop.
        if let Some(&code) = block.m(MGroup::Stop).first() {
            match code {
                0 | 1 => events.push(Event::Pause {
                    optional: code == 1,
                    line,
                }),
                _ => {
                    events.push(Event::ProgramEnd { code, line });
                    return Ok(Flow::Stop);
                }
            }
        }
        // Subprograms run after everything else on the line.
        if let Some(&code) = block.m(MGroup::Subprogram).first() {
            if code == 99 {
                return Ok(Flow::Return);
            }
            let p = block.get('P').ok_or(GcodeErrorKind::Rule(
                "M98 needs P, the number of the subprogram's O line",
            ))?;
            let label = integer(p).ok_or(GcodeErrorKind::BadValue {
                what: "M98 P",
                value: p,
                must: "it must be a whole number (the subprogram's O number)",
            })?;
            let count = match block.get('L') {
                None => 1,
                Some(l) => integer(l).ok_or(GcodeErrorKind::BadValue {
                    what: "M98 L (repeat count)",
                    value: l,
                    must: "it must be a whole number ≥ 0",
                })?,
            };
            return Ok(Flow::Call { label, count });
        }
        Ok(Flow::Continue)
    }

    /// RS274/NGC 3.4: a word that nothing on the line uses is an error.
    fn check_word_users(
        &self,
        block: &Block,
        non_modal: Option<NonModal>,
        is_arc: bool,
        moving: Option<Motion>,
        tool_length: Option<ToolLength>,
        cutter_comp: Option<CutterComp>,
    ) -> Result<(), GcodeErrorKind> {
        let call = block.m(MGroup::Subprogram).contains(&98);
        let path_control = block.g(|g| g == GCode::PathControl).is_some();
        let mut p_users = 0;
        if matches!(non_modal, Some(NonModal::Dwell | NonModal::SetOffsets)) {
            p_users += 1;
        }
        if is_arc && moving.is_some() {
            p_users += 1;
        }
        if path_control {
            p_users += 1;
        }
        if !block.m(MGroup::User).is_empty() {
            p_users += 1;
        }
        if call {
            p_users += 1;
        }
        if block.has('P') {
            if p_users == 0 {
                return Err(GcodeErrorKind::UnusedWord {
                    letter: 'P',
                    hint: "P belongs to G4, G10, G2/G3 turns, G64, M98 or M100–M119",
                });
            }
            if p_users > 1 {
                return Err(GcodeErrorKind::Rule(
                    "two commands on this line take the P word; put them on separate lines",
                ));
            }
        }
        let g10 = non_modal == Some(NonModal::SetOffsets);
        if !is_arc {
            for letter in ['I', 'J', 'K', 'R'] {
                if block.has(letter) && !(letter == 'R' && g10) {
                    return Err(GcodeErrorKind::UnusedWord {
                        letter,
                        hint: "I J K R belong to G2/G3 arcs (R also to G10)",
                    });
                }
            }
        }
        if block.has('L') && !g10 && !call {
            return Err(GcodeErrorKind::UnusedWord {
                letter: 'L',
                hint: "L belongs to G10 and M98",
            });
        }
        if block.has('H') && !matches!(tool_length, Some(ToolLength::Table | ToolLength::Add)) {
            return Err(GcodeErrorKind::UnusedWord {
                letter: 'H',
                hint: "H belongs to G43 and G43.2 (the tool whose length applies)",
            });
        }
        if block.has('D')
            && !matches!(
                cutter_comp,
                Some(CutterComp::Table { .. } | CutterComp::Dynamic { .. })
            )
        {
            return Err(GcodeErrorKind::UnusedWord {
                letter: 'D',
                hint: "D belongs to G41/G42 (tool number) and G41.1/G42.1 (diameter)",
            });
        }
        if block.has('Q') && !path_control {
            return Err(GcodeErrorKind::UnusedWord {
                letter: 'Q',
                hint: "Q belongs to G64 here; canned cycles are not supported",
            });
        }
        Ok(())
    }

    /// G10: L2 / L20 set a coordinate system's origin (and its rotation R),
    /// L1 / L10 / L11 a tool table entry (LinuxCNC G-code reference, G10).
    fn set_offsets(&mut self, block: &Block, _line: usize) -> Result<(), GcodeErrorKind> {
        let l = block.get('L').ok_or(GcodeErrorKind::Rule(
            "G10 needs an L word (L2/L20 work offset, L1/L10/L11 tool table)",
        ))?;
        match integer(l) {
            Some(2 | 20) => self.set_work_offset(block, integer(l) == Some(20)),
            Some(1 | 10 | 11) => self.set_tool_entry(block, integer(l).unwrap_or(1)),
            _ => Err(GcodeErrorKind::unsupported(
                format!("G10 L{l}"),
                "G10 takes L1, L10, L11 (tool table), L2 or L20 (work offsets)",
            )),
        }
    }

    fn set_work_offset(&mut self, block: &Block, relative: bool) -> Result<(), GcodeErrorKind> {
        let which = if relative { "G10 L20 P" } else { "G10 L2 P" };
        let p = block.get('P').ok_or(GcodeErrorKind::Rule(
            "G10 L2/L20 needs P (1–6 for G54–G59, 0 for the active one)",
        ))?;
        let index = match integer(p) {
            Some(0) => self.coord_sys,
            Some(n @ 1..=6) => (n - 1) as usize,
            Some(7..=9) => {
                return Err(GcodeErrorKind::unsupported(
                    format!("{which}{p} (G59.1–G59.3)"),
                    "this cell has G54–G59 (config.toml work offsets)",
                ))
            }
            _ => {
                return Err(GcodeErrorKind::BadValue {
                    what: "G10 L2/L20 P",
                    value: p,
                    must: "it must be 0 (active) or 1–6 (G54–G59)",
                })
            }
        };
        if let Some(r) = block.get('R') {
            self.rotation_deg[index] = r;
        }
        let mut offset = self.offsets.get(index);
        if relative {
            // L20: the origin that makes the current point read the given
            // values in that system: m = R(p + G92) + origin + tool offset.
            let mut p = self.to_program(self.pos);
            for (i, _, v) in block.axis_words() {
                p.set(i, self.to_machine_units(i, v));
            }
            let (x, y) = rotate(p.x + self.g92.x, p.y + self.g92.y, self.rotation_deg[index]);
            for (i, _, _) in block.axis_words() {
                let q = match i {
                    0 => x,
                    1 => y,
                    _ => p.get(i) + self.g92.get(i),
                };
                offset.set(i, self.pos.get(i) - self.tool_offset.get(i) - q);
            }
        } else {
            for (i, _, v) in block.axis_words() {
                offset.set(i, self.to_machine_units(i, v));
            }
        }
        self.offsets.0[index] = offset;
        Ok(())
    }

    /// G10 L1 (values as given), L10 (so that the current point reads the
    /// given values with that tool's offset, in the active system) and L11
    /// (likewise relative to G59.3, whose origin is zero here).
    fn set_tool_entry(&mut self, block: &Block, l: u32) -> Result<(), GcodeErrorKind> {
        let p = block.get('P').ok_or(GcodeErrorKind::Rule(
            "G10 L1/L10/L11 needs P, the tool number",
        ))?;
        let number = integer(p).ok_or(GcodeErrorKind::BadValue {
            what: "G10 L1/L10/L11 P (tool number)",
            value: p,
            must: "it must be a whole number ≥ 0",
        })?;
        for (_, letter, _) in block.axis_words() {
            if !matches!(letter, 'X' | 'Z') {
                return Err(GcodeErrorKind::unsupported(
                    format!("G10 L{l} {letter} (tool offset along {letter})"),
                    "the tool table holds Z (length) and X offsets and the diameter (R)",
                ));
            }
        }
        let mut tool = self.tools.get(number).unwrap_or_default();
        let program = self.to_program(self.pos);
        for (i, _, v) in block.axis_words() {
            let v = self.to_machine_units(i, v);
            let value = match l {
                1 => v,
                // Program position with the new offset = v:
                // new offset = old offset + program position − v.
                10 => self.tool_offset.get(i) + program.get(i) - v,
                _ => self.pos.get(i) - v,
            };
            if i == 0 {
                tool.x_offset_mm = value;
            } else {
                tool.length_mm = value;
            }
        }
        if let Some(r) = block.get('R') {
            tool.diameter_mm = 2.0 * r * self.unit();
        }
        self.tools.insert(number, tool);
        Ok(())
    }

    /// G43 / G43.1 / G43.2 / G49 (RS274/NGC 3.9.3; LinuxCNC G43).
    fn set_tool_length(&mut self, block: &Block, mode: ToolLength) -> Result<(), GcodeErrorKind> {
        if self.comp.is_some() {
            return Err(GcodeErrorKind::Rule(
                "tool length offset change while cutter radius compensation is on; \
                 put G43/G49 before G41/G42 or after G40",
            ));
        }
        let from_table = |number: u32| -> Result<Position, GcodeErrorKind> {
            if number == 0 {
                return Ok(Position::ZERO);
            }
            let tool = self.tools.get(number).ok_or(GcodeErrorKind::Rule(
                "G43 names a tool that is not in the tool table; add it to [tools] in config.toml",
            ))?;
            Ok(Position::new(
                tool.x_offset_mm,
                0.0,
                tool.length_mm,
                0.0,
                0.0,
            ))
        };
        let h = |block: &Block| -> Result<Option<u32>, GcodeErrorKind> {
            block
                .get('H')
                .map(|h| {
                    integer(h).ok_or(GcodeErrorKind::BadValue {
                        what: "H (tool number)",
                        value: h,
                        must: "it must be a whole number ≥ 0",
                    })
                })
                .transpose()
        };
        match mode {
            ToolLength::Off => self.tool_offset = Position::ZERO,
            ToolLength::Table => {
                let number = h(block)?.unwrap_or(self.tool_in_spindle);
                self.tool_offset = from_table(number)?;
            }
            ToolLength::Dynamic | ToolLength::Add => {
                let mut offset = if mode == ToolLength::Dynamic {
                    Position::ZERO
                } else {
                    self.tool_offset
                };
                if let Some(number) = h(block)? {
                    let add = from_table(number)?;
                    for i in 0..5 {
                        offset.set(i, offset.get(i) + add.get(i));
                    }
                } else {
                    for (i, _, v) in block.axis_words() {
                        offset.set(i, offset.get(i) + self.to_machine_units(i, v));
                    }
                }
                self.tool_offset = offset;
            }
        }
        Ok(())
    }

    /// G40 / G41 / G42 / G41.1 / G42.1. With a zero radius RS274/NGC cuts the
    /// programmed path (LinuxCNC checks `cutter_comp_radius > 0` before any
    /// offsetting); see `comp.rs` for the offset path.
    fn set_cutter_comp(&mut self, block: &Block, comp: CutterComp) -> Result<(), GcodeErrorKind> {
        let (left, diameter) = match comp {
            CutterComp::Off => {
                // The held-back move goes out as it is; the next move starts
                // from the compensated point (RS274/NGC: the exit move).
                self.comp = None;
                return Ok(());
            }
            CutterComp::Table { left } => {
                let number = match block.get('D') {
                    None => self.tool_in_spindle,
                    Some(d) => integer(d).ok_or(GcodeErrorKind::BadValue {
                        what: "D (tool number)",
                        value: d,
                        must: "it must be a whole number ≥ 0",
                    })?,
                };
                let diameter = if number == 0 {
                    0.0
                } else {
                    self.tools
                        .get(number)
                        .ok_or(GcodeErrorKind::Rule(
                            "G41/G42 D names a tool that is not in the tool table; add it to [tools] \
                             in config.toml",
                        ))?
                        .diameter_mm
                };
                (left, diameter)
            }
            CutterComp::Dynamic { left } => {
                let d = block.get('D').ok_or(GcodeErrorKind::Rule(
                    "G41.1/G42.1 needs D, the cutter diameter",
                ))?;
                (left, d * self.unit())
            }
        };
        if self.comp.is_some() {
            return Err(GcodeErrorKind::Rule(
                "cutter radius compensation is already on; G40 before switching it again",
            ));
        }
        if diameter < 0.0 {
            return Err(GcodeErrorKind::BadValue {
                what: "cutter diameter",
                value: diameter,
                must: "it must not be negative",
            });
        }
        if self.plane == Plane::Yz {
            return Err(GcodeErrorKind::Rule(
                "cutter radius compensation works in the XY (G17) and XZ (G18) planes only",
            ));
        }
        self.comp = Some(comp::Comp::new(left, diameter / 2.0, self.pos));
        Ok(())
    }

    /// G28 / G30: rapid through the intermediate point given by the axis
    /// words (if any), then the named axes (all, if none named) go home.
    /// LinuxCNC semantics (G-code reference, G28 / G30).
    fn go_home(&mut self, block: &Block, home: Position, line: usize, events: &mut Vec<Event>) {
        let end = if block.axis_words().next().is_some() {
            let via = self.target(block, false);
            self.push_move(MoveKind::Rapid, via, None, line, events);
            let mut end = via;
            for (i, _, _) in block.axis_words() {
                end.set(i, home.get(i));
            }
            end
        } else {
            home
        };
        self.push_move(MoveKind::Rapid, end, None, line, events);
    }

    fn push_move(
        &mut self,
        kind: MoveKind,
        end: Position,
        feed_mm_per_min: Option<f64>,
        line: usize,
        events: &mut Vec<Event>,
    ) {
        events.push(Event::Move(CanonicalMove {
            kind,
            start: self.pos,
            end,
            feed_mm_per_min,
            line,
        }));
        self.pos = end;
    }

    fn run_motion(
        &mut self,
        block: &Block,
        motion: Motion,
        machine: bool,
        line: usize,
        config: &GcodeConfig,
        events: &mut Vec<Event>,
    ) -> Result<(), GcodeErrorKind> {
        let end = self.target(block, machine);
        let code = motion.code();
        let programmed = self.offset_comp().map(|c| c.programmed);
        if motion == Motion::Rapid {
            if programmed.is_some() {
                return self.comp_straight(true, end, None, line, events);
            }
            self.push_move(MoveKind::Rapid, end, None, line, events);
            return Ok(());
        }
        let feed = match self.feed {
            None => return Err(GcodeErrorKind::NoFeed { code }),
            Some(f) if f <= 0.0 => return Err(GcodeErrorKind::BadFeed { code, feed: f }),
            Some(f) => f,
        };
        if motion == Motion::Feed {
            if programmed.is_some() {
                return self.comp_straight(false, end, Some(feed), line, events);
            }
            self.push_move(MoveKind::Feed, end, Some(feed), line, events);
            return Ok(());
        }
        let start = programmed.unwrap_or(self.pos);
        let kind = self.arc_kind(block, motion, start, end, config)?;
        if programmed.is_some() {
            return self.comp_arc(kind, end, feed, line, events);
        }
        self.push_move(kind, end, Some(feed), line, events);
        Ok(())
    }

    fn arc_kind(
        &self,
        block: &Block,
        motion: Motion,
        start: Position,
        end: Position,
        config: &GcodeConfig,
    ) -> Result<MoveKind, GcodeErrorKind> {
        let code = motion.code();
        let (u, v, _) = self.plane.axes();
        // Offset letters by axis index: I → X, J → Y, K → Z.
        let offset_letter = |axis: usize| ['I', 'J', 'K'][axis];
        let (allowed, plane_name) = match self.plane {
            Plane::Xy => ("I and J", "XY (G17)"),
            Plane::Xz => ("I and K", "XZ (G18)"),
            Plane::Yz => ("J and K", "YZ (G19)"),
        };
        let normal_letter = offset_letter(self.plane.axes().2);
        if block.has(normal_letter) {
            return Err(GcodeErrorKind::OffPlaneWord {
                word: normal_letter,
                plane: plane_name,
                allowed,
            });
        }
        let has_ijk = block.has(offset_letter(u)) || block.has(offset_letter(v));
        let radius = block.get('R').map(|r| r * self.unit());
        if has_ijk && radius.is_some() {
            return Err(GcodeErrorKind::Rule(
                "arc with both I/J/K and R; give one of them",
            ));
        }
        if self.rotation_deg[self.coord_sys] != 0.0 && self.plane != Plane::Xy {
            return Err(GcodeErrorKind::unsupported(
                format!("{code} arc in the {plane_name} plane of a rotated coordinate system"),
                "G10 L2 R rotates about Z; cut this arc in G17 or without rotation",
            ));
        }
        let center_uv = has_ijk.then(|| {
            let offset = |axis: usize| block.get(offset_letter(axis)).unwrap_or(0.0) * self.unit();
            // The centre in program coordinates: I/J/K are offsets from the
            // start (G91.1) or the centre itself (G90.1).
            let mut center = self.to_program(start);
            for axis in [u, v] {
                let c = if self.arc_absolute {
                    offset(axis)
                } else {
                    center.get(axis) + offset(axis)
                };
                center.set(axis, c);
            }
            let center = self.to_machine(center);
            (center.get(u), center.get(v))
        });
        let turns = match block.get('P') {
            None => 1,
            Some(p) => match integer(p) {
                Some(n) if n >= 1 => n,
                _ => {
                    return Err(GcodeErrorKind::BadValue {
                        what: "arc turns P",
                        value: p,
                        must: "it must be a whole number ≥ 1",
                    })
                }
            },
        };
        let tolerance_mm = if self.metric {
            config.arc_radius_tolerance_mm
        } else {
            config.arc_radius_tolerance_mm.max(INCH_ARC_TOLERANCE_MM)
        };
        arc::resolve(&ArcRequest {
            code,
            plane: self.plane,
            clockwise: motion == Motion::ArcCw,
            start,
            end,
            center_uv,
            radius,
            turns,
            tolerance_mm,
        })
    }
}
