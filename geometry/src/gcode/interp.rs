//! The modal interpreter: words of one line → canonical events, in the
//! RS274/NGC order of execution (NIST RS274/NGC v3, 3.8; LinuxCNC "G-code
//! overview: order of execution"): feed, speed, tool, tool change, spindle,
//! coolant, user M-codes, dwell, plane, units, coordinate system, distance
//! mode, G10/G28/G30/G92, motion, stop.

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

/// Interprets a whole program. Reading stops at M2 / M30 or at the `%` that
/// closes a program opened by `%`.
pub fn parse_program(text: &str, config: &GcodeConfig) -> Result<Program, GcodeError> {
    let mut state = State::new(config);
    let mut events = Vec::new();
    let mut seen_content = false;
    for (index, raw) in text.split('\n').enumerate() {
        let line = index + 1;
        match lex_line(raw, line, config.block_delete)? {
            Lexed::Empty => {}
            Lexed::Percent => {
                // RS274/NGC 3.3: a leading % opens the program, the next one
                // ends it; anything after is not read.
                if seen_content {
                    break;
                }
                seen_content = true;
            }
            Lexed::Words(words) => {
                seen_content = true;
                if state.execute(&words, line, config, &mut events)? == Flow::Stop {
                    break;
                }
            }
        }
    }
    Ok(Program { events })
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
    ResetG92,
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
    /// G40: cutter compensation off, a no-op here (it can never be on).
    CutterCompOff,
    /// G49: tool length offset off, likewise.
    ToolLengthOff,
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
        GCode::CutterCompOff => "cutter compensation (G40 G41 G42)",
        GCode::ToolLengthOff => "tool length offset (G43 G49)",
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
        400 => GCode::CutterCompOff,
        490 => GCode::ToolLengthOff,
        530 => GCode::NonModal(NonModal::MachineCoords),
        540 | 550 | 560 | 570 | 580 | 590 => GCode::CoordSys(((code - 540) / 10) as usize),
        610 | 611 | 640 => GCode::PathControl,
        900 => GCode::Distance { absolute: true },
        910 => GCode::Distance { absolute: false },
        901 => GCode::ArcDistance { absolute: true },
        911 => GCode::ArcDistance { absolute: false },
        920 => GCode::NonModal(NonModal::SetG92),
        921 | 922 => GCode::NonModal(NonModal::ResetG92),
        940 => GCode::FeedPerMinute,
        980 | 990 => GCode::Retract,
        50..=52 => return unsupported("spline", "convert splines to G1/G2/G3 in CAM"),
        70 | 80 => return unsupported("lathe diameter mode", "this cell is a mill"),
        330 | 331 | 760 => {
            return unsupported("spindle-synchronised motion", "this cell does not thread")
        }
        382..=385 => return unsupported("probing", "the cell measures with the scanner (M119)"),
        730 | 740 | 810..=890 => return unsupported("canned cycle", CANNED),
        410 | 411 | 420 | 421 => {
            return unsupported(
                "cutter radius compensation",
                "post tool-centre paths from CAM instead",
            )
        }
        430..=432 => {
            return unsupported(
                "tool length offset",
                "the post-processor applies tool lengths to Z",
            )
        }
        930 => return unsupported("inverse-time feed", "post G94 feed per minute"),
        950 => return unsupported("feed per revolution", "post G94 feed per minute"),
        281 | 301 => {
            return unsupported(
                "set home position",
                "G28/G30 home positions come from config.toml",
            )
        }
        923 => return unsupported("restore G92 offsets", "use G92 with explicit values"),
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
}

fn classify_m(code: u32, name: &str) -> Result<MGroup, GcodeErrorKind> {
    Ok(match code {
        0 | 1 | 2 | 30 => MGroup::Stop,
        6 => MGroup::ToolChange,
        3..=5 => MGroup::Spindle,
        7..=9 => MGroup::Coolant,
        100..=119 => MGroup::User,
        98 | 99 => {
            return Err(GcodeErrorKind::unsupported(
                format!("{name} (subroutine call / return)"),
                "expand subroutines in the post-processor",
            ))
        }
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
    }
}

fn check_letter(letter: char) -> Result<(), GcodeErrorKind> {
    match letter {
        'X' | 'Y' | 'Z' | 'A' | 'B' | 'I' | 'J' | 'K' | 'R' | 'F' | 'S' | 'T' | 'P' | 'L' | 'Q' => {
            Ok(())
        }
        'C' | 'U' | 'V' | 'W' => Err(GcodeErrorKind::unsupported(
            format!("{letter} axis"),
            "this cell has axes X Y Z (mm), A (table yaw) and B (table pitch), degrees",
        )),
        'D' | 'H' => Err(GcodeErrorKind::unsupported(
            format!("{letter} word (tool offset number)"),
            "the post-processor applies tool radius and length",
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
    g92: Position,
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
            g92: Position::ZERO,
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

    /// Origin of the active program coordinates, machine frame.
    fn origin(&self, axis: usize) -> f64 {
        self.offsets.get(self.coord_sys).get(axis) + self.g92.get(axis)
    }

    /// Where the axis words of `block` point to (RS274/NGC 3.5.1: missing
    /// axes stay; G53 takes machine coordinates).
    fn target(&self, block: &Block, machine: bool) -> Position {
        let mut t = self.pos;
        for (i, _, v) in block.axis_words() {
            let v = self.to_machine_units(i, v);
            let p = if machine {
                v
            } else if self.absolute {
                v + self.origin(i)
            } else {
                self.pos.get(i) + v
            };
            t.set(i, p);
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
        let axis_user = matches!(
            non_modal,
            Some(NonModal::SetOffsets | NonModal::Home | NonModal::Home2 | NonModal::SetG92)
        );
        if axis_user && has_axes && matches!(explicit_motion, Some(Some(_))) {
            return Err(GcodeErrorKind::Rule(
                "a motion code and G10/G28/G30/G92 both want this line's axis words; \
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
        let moving = if axis_user || !has_axes {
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
        self.check_word_users(block, non_modal, is_arc, moving)?;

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
            self.tool_selected = Some(tool);
        }
        // 6. tool change.
        if !block.m(MGroup::ToolChange).is_empty() {
            events.push(Event::ToolChange {
                tool: self.tool_selected.unwrap_or(0),
                line,
            });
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
        // 11–18. plane, coordinate system, distance modes.
        for (g, _) in &block.gcodes {
            match *g {
                GCode::Plane(p) => self.plane = p,
                GCode::CoordSys(i) => self.coord_sys = i,
                GCode::Distance { absolute } => self.absolute = absolute,
                GCode::ArcDistance { absolute } => self.arc_absolute = absolute,
                _ => {}
            }
        }
        // 19. G10 / G28 / G30 / G92.
        match non_modal {
            Some(NonModal::SetOffsets) => self.set_offsets(block)?,
            Some(NonModal::Home) => self.go_home(block, config.home, line, events),
            Some(NonModal::Home2) => self.go_home(block, config.home2, line, events),
            Some(NonModal::SetG92) => {
                if !has_axes {
                    return Err(GcodeErrorKind::Rule(
                        "G92 needs at least one axis word (the new coordinate of that axis)",
                    ));
                }
                for (i, _, v) in block.axis_words() {
                    let v = self.to_machine_units(i, v);
                    let base = self.offsets.get(self.coord_sys).get(i);
                    self.g92.set(i, self.pos.get(i) - base - v);
                }
            }
            Some(NonModal::ResetG92) => self.g92 = Position::ZERO,
            _ => {}
        }
        // 20. motion.
        if let Some(m) = explicit_motion {
            self.motion = m;
        }
        let machine = non_modal == Some(NonModal::MachineCoords);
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
        Ok(Flow::Continue)
    }

    /// RS274/NGC 3.4: a word that nothing on the line uses is an error.
    fn check_word_users(
        &self,
        block: &Block,
        non_modal: Option<NonModal>,
        is_arc: bool,
        moving: Option<Motion>,
    ) -> Result<(), GcodeErrorKind> {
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
        if block.has('P') {
            if p_users == 0 {
                return Err(GcodeErrorKind::UnusedWord {
                    letter: 'P',
                    hint: "P belongs to G4, G10, G2/G3 turns, G64 or M100–M119",
                });
            }
            if p_users > 1 {
                return Err(GcodeErrorKind::Rule(
                    "two commands on this line take the P word; put them on separate lines",
                ));
            }
        }
        if !is_arc {
            for letter in ['I', 'J', 'K', 'R'] {
                if block.has(letter) {
                    return Err(GcodeErrorKind::UnusedWord {
                        letter,
                        hint: "I J K R belong to G2/G3 arcs",
                    });
                }
            }
        }
        if block.has('L') && non_modal != Some(NonModal::SetOffsets) {
            return Err(GcodeErrorKind::UnusedWord {
                letter: 'L',
                hint: "L belongs to G10",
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

    /// G10 L2 P…: set a coordinate system's origin (machine coordinates).
    fn set_offsets(&mut self, block: &Block) -> Result<(), GcodeErrorKind> {
        let l = block.get('L').ok_or(GcodeErrorKind::Rule(
            "G10 needs an L word (L2 sets a work offset)",
        ))?;
        if integer(l) != Some(2) {
            return Err(GcodeErrorKind::unsupported(
                format!("G10 L{l}"),
                "only G10 L2 (set work offset) is supported; tool tables live in config.toml",
            ));
        }
        let p = block.get('P').ok_or(GcodeErrorKind::Rule(
            "G10 L2 needs P (1–6 for G54–G59, 0 for the active one)",
        ))?;
        let index = match integer(p) {
            Some(0) => self.coord_sys,
            Some(n @ 1..=6) => (n - 1) as usize,
            _ => {
                return Err(GcodeErrorKind::BadValue {
                    what: "G10 L2 P",
                    value: p,
                    must: "it must be 0 (active) or 1–6 (G54–G59)",
                })
            }
        };
        let mut offset = self.offsets.get(index);
        for (i, _, v) in block.axis_words() {
            offset.set(i, self.to_machine_units(i, v));
        }
        self.offsets.0[index] = offset;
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
        if motion == Motion::Rapid {
            self.push_move(MoveKind::Rapid, end, None, line, events);
            return Ok(());
        }
        let feed = match self.feed {
            None => return Err(GcodeErrorKind::NoFeed { code }),
            Some(f) if f <= 0.0 => return Err(GcodeErrorKind::BadFeed { code, feed: f }),
            Some(f) => f,
        };
        if motion == Motion::Feed {
            self.push_move(MoveKind::Feed, end, Some(feed), line, events);
            return Ok(());
        }
        let kind = self.arc_kind(block, motion, end, config)?;
        self.push_move(kind, end, Some(feed), line, events);
        Ok(())
    }

    fn arc_kind(
        &self,
        block: &Block,
        motion: Motion,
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
        let center_uv = has_ijk.then(|| {
            let offset = |axis: usize| block.get(offset_letter(axis)).unwrap_or(0.0) * self.unit();
            if self.arc_absolute {
                // G90.1: I/J/K are program coordinates of the centre.
                (offset(u) + self.origin(u), offset(v) + self.origin(v))
            } else {
                (self.pos.get(u) + offset(u), self.pos.get(v) + offset(v))
            }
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
            start: self.pos,
            end,
            center_uv,
            radius,
            turns,
            tolerance_mm,
        })
    }
}
