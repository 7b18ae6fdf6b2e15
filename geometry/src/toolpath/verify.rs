//! The digital twin: the emitted programs, read back by our own interpreter
//! ([`crate::gcode::parse_program`]), run against a simulated cell before
//! the real one runs them. Milling removes material from the stock (the
//! scan) on a height field (a z-dexel per sample, ≤ 0.1 mm apart) swept by
//! the cutter's true shape, a flat cylinder of the tool's radius (the dexel
//! model of van Hook, "Real-time shaded NC milling display", SIGGRAPH 1986);
//! deposition adds beads of width × layer height on the prepared part. The
//! report says how far the result is from the prepared part and how well the
//! beads fill the deposit volume, and counts every move that would hit
//! something.

use serde::{Deserialize, Serialize};

use super::grid::{self, Grid};
use super::{region_grid, stock_heights, PosedRegion, ToolpathConfig, ToolpathError, STOCK_GAP_MM};
use crate::gcode::{self, CanonicalMove, Event, MoveKind, Program, SpindleState};
use crate::math::Point3;
use crate::PointCloud;

/// verify.json `"mill"`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MillCheck {
    /// Deepest cut below the prepared surface, along the tool axis, mm (bar ≤ 0.02).
    pub max_gouge_mm: f64,
    /// Most material left above the prepared surface inside the footprint,
    /// along the tool axis, mm (bar: ≤ the step-down, the terrace a z-level
    /// step leaves on a wall).
    pub max_leftover_mm: f64,
    /// Sum of the five counts below (bar: 0).
    pub collisions: usize,
    /// Tool holder touching material.
    pub holder_collisions: usize,
    /// Rapid moves through material.
    pub rapid_cuts: usize,
    /// Feed moves through material with the spindle stopped.
    pub spindle_off_cuts: usize,
    /// Table moves below the safe height.
    pub unsafe_table_moves: usize,
    /// Moves below the safe height at a table pose no region asked for.
    pub unplanned_moves: usize,
    /// Straight-down feeds into material (bar: 0; entries ramp).
    pub plunges: usize,
    /// Material the program removes, mm³.
    pub removed_mm3: f64,
    /// Where the most material is left (F0 at home), mm.
    pub max_leftover_at_mm: [f64; 3],
    /// Program lines of the first collisions and plunges (at most 20).
    pub problem_lines: Vec<usize>,
    pub leftover_bar_mm: f64,
    pub grid_mm: f64,
}

/// verify.json `"deposit"`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DepositCheck {
    /// Fraction of the deposit volume A the beads fill (bar ≥ 0.99).
    pub coverage: f64,
    /// Bead volume outside A and the prepared part, mm³ (overbuild to be
    /// machined off after deposition).
    pub overfill_mm3: f64,
    pub deposited_mm3: f64,
    /// A as sampled by the twin, mm³.
    pub deposit_volume_mm3: f64,
    /// Rapid moves with the arc on (bar: 0).
    pub arc_on_rapids: usize,
    /// Table moves below the safe height, or moves at an unplanned pose.
    pub unsafe_moves: usize,
    /// The program ends with the arc on (bar: false).
    pub arc_left_on: bool,
}

/// Moves, length and time of one program; time with the configured
/// accelerations (trapezoidal profile, exact stop at every block end, so an
/// upper bound for a controller that blends).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ProgramSummary {
    pub moves: usize,
    pub length_mm: f64,
    pub est_time_s: f64,
}

/// verify.json.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct VerifyReport {
    pub mill: MillCheck,
    pub deposit: DepositCheck,
    /// Both programs, s.
    pub est_time_s: f64,
    pub mill_program: ProgramSummary,
    pub deposit_program: ProgramSummary,
}

impl VerifyReport {
    /// The bars: gouge ≤ 0.02 mm, leftover ≤ the step-down, no
    /// collisions or plunges, coverage ≥ 99 %, no arc on in rapids.
    pub fn failures(&self) -> Vec<String> {
        let mut f = Vec::new();
        let m = &self.mill;
        if m.max_gouge_mm > 0.02 {
            f.push(format!("gouge {:.4} mm > 0.02 mm", m.max_gouge_mm));
        }
        if m.max_leftover_mm > m.leftover_bar_mm + 1e-9 {
            f.push(format!(
                "leftover {:.4} mm > {:.4} mm",
                m.max_leftover_mm, m.leftover_bar_mm
            ));
        }
        if m.collisions > 0 {
            f.push(format!("{} collisions", m.collisions));
        }
        if m.plunges > 0 {
            f.push(format!("{} plunges", m.plunges));
        }
        let d = &self.deposit;
        if d.coverage < 0.99 {
            f.push(format!("coverage {:.4} < 0.99", d.coverage));
        }
        if d.arc_on_rapids > 0 || d.unsafe_moves > 0 || d.arc_left_on {
            f.push(format!(
                "deposit: {} rapids with the arc on, {} unsafe moves, arc left on: {}",
                d.arc_on_rapids, d.unsafe_moves, d.arc_left_on
            ));
        }
        f
    }
}

pub(crate) struct Twin {
    pub report: VerifyReport,
    pub cloud: PointCloud,
    pub deviation_mm: Vec<f64>,
    pub mill_summary: ProgramSummary,
    pub deposit_summary: ProgramSummary,
}

fn read(text: &str, program: &'static str, cfg: &ToolpathConfig) -> Result<Program, ToolpathError> {
    let p =
        gcode::parse_program(text, &cfg.gcode_config()).map_err(|e| ToolpathError::ReadBack {
            program,
            message: e.to_string(),
        })?;
    Ok(p)
}

fn moves_of(ev: &Event) -> Result<Vec<CanonicalMove>, ToolpathError> {
    match ev {
        Event::Move(m) if matches!(m.kind, MoveKind::Arc { .. }) => {
            gcode::flatten_arcs(&[*m], 0.001).map_err(|e| ToolpathError::ReadBack {
                program: "",
                message: e.to_string(),
            })
        }
        Event::Move(m) => Ok(vec![*m]),
        _ => Ok(Vec::new()),
    }
}

fn same_pose(m: &CanonicalMove, r: &PosedRegion) -> bool {
    (m.end.a - r.a_deg).abs() < 1e-3 && (m.end.b - r.b_deg).abs() < 1e-3
}

fn table_moves(m: &CanonicalMove) -> bool {
    (m.start.a - m.end.a).abs() > 1e-9 || (m.start.b - m.end.b).abs() > 1e-9
}

pub(crate) fn verify(
    mill_nc: &str,
    deposit_nc: &str,
    regions: &[PosedRegion],
    cfg: &ToolpathConfig,
) -> Result<Twin, ToolpathError> {
    let mill = read(mill_nc, "mill", cfg)?;
    let deposit = read(deposit_nc, "deposit", cfg)?;
    let mill_summary = summary(&mill, cfg);
    let deposit_summary = summary(&deposit, cfg);
    let (mut mill_check, cloud, deviation_mm) = simulate_mill(&mill, regions, cfg)?;
    mill_check.leftover_bar_mm = cfg.mill.step_down_mm;
    mill_check.grid_mm = cfg.verify_grid_mm;
    let deposit_check = simulate_deposit(&deposit, regions, cfg)?;
    let report = VerifyReport {
        mill: mill_check,
        deposit: deposit_check,
        est_time_s: mill_summary.est_time_s + deposit_summary.est_time_s,
        mill_program: mill_summary.clone(),
        deposit_program: deposit_summary.clone(),
    };
    Ok(Twin {
        report,
        cloud,
        deviation_mm,
        mill_summary,
        deposit_summary,
    })
}

/// Time of one move at `rate` per minute with acceleration `accel` per s²,
/// starting and ending at rest.
fn trapezoid(distance: f64, rate_per_min: f64, accel: f64) -> f64 {
    if distance <= 0.0 || rate_per_min <= 0.0 {
        return 0.0;
    }
    let v = rate_per_min / 60.0;
    if distance >= v * v / accel {
        distance / v + v / accel
    } else {
        2.0 * (distance / accel).sqrt()
    }
}

pub(crate) fn summary(p: &Program, cfg: &ToolpathConfig) -> ProgramSummary {
    let mut s = ProgramSummary::default();
    for ev in &p.events {
        match ev {
            Event::Move(m) => {
                s.moves += 1;
                let length = m.length_mm();
                s.length_mm += length;
                let rotary = m.start.rotary_distance(&m.end);
                let linear_t = match m.feed_mm_per_min {
                    Some(f) => trapezoid(length, f, cfg.accel_mm_per_s2),
                    None => trapezoid(length, cfg.rapid_mm_per_min, cfg.accel_mm_per_s2),
                };
                let rotary_rate = m.feed_mm_per_min.unwrap_or(cfg.rotary_rapid_deg_per_min);
                let rotary_t = trapezoid(
                    rotary,
                    rotary_rate.min(cfg.rotary_rapid_deg_per_min),
                    cfg.rotary_accel_deg_per_s2,
                );
                s.est_time_s += linear_t.max(rotary_t);
            }
            Event::Dwell { seconds, .. } => s.est_time_s += seconds,
            _ => {}
        }
    }
    s
}

struct MillSim<'a> {
    region: &'a PosedRegion,
    g: Grid,
    prepared_top: Grid,
    footprint: Vec<bool>,
    h: Grid,
    stock_max: f64,
}

/// Lowers the height field under a flat cylinder of radius `r` swept from
/// `a` to `b` (tip positions, z linear along the move); returns the largest
/// depth removed and the volume, mm / mm³.
pub(crate) fn sweep(h: &mut Grid, a: &Point3, b: &Point3, r: f64) -> (f64, f64) {
    let (x0, x1) = (a.x.min(b.x) - r, a.x.max(b.x) + r);
    let (y0, y1) = (a.y.min(b.y) - r, a.y.max(b.y) + r);
    let (Some((i0, i1)), Some((j0, j1))) = (h.range_x(x0, x1), h.range_y(y0, y1)) else {
        return (0.0, 0.0);
    };
    let (dx, dy, dz) = (b.x - a.x, b.y - a.y, b.z - a.z);
    let aa = dx * dx + dy * dy;
    let r2 = r * r;
    let area = h.cell * h.cell;
    let mut deepest = 0.0f64;
    let mut volume = 0.0;
    for j in j0..=j1 {
        for i in i0..=i1 {
            let (qx, qy) = h.xy(i, j);
            let (fx, fy) = (a.x - qx, a.y - qy);
            let c = fx * fx + fy * fy - r2;
            let zmin = if aa < 1e-18 {
                if c > 0.0 {
                    continue;
                }
                a.z.min(b.z)
            } else {
                let bb = 2.0 * (dx * fx + dy * fy);
                let disc = bb * bb - 4.0 * aa * c;
                if disc < 0.0 {
                    continue;
                }
                let s = disc.sqrt();
                let t1 = ((-bb - s) / (2.0 * aa)).max(0.0);
                let t2 = ((-bb + s) / (2.0 * aa)).min(1.0);
                if t1 > t2 {
                    continue;
                }
                (a.z + dz * t1).min(a.z + dz * t2)
            };
            let k = h.idx(i, j);
            if zmin < h.v[k] {
                let depth = h.v[k] - zmin;
                deepest = deepest.max(depth);
                volume += depth * area;
                h.v[k] = zmin;
            }
        }
    }
    (deepest, volume)
}

type MillResult = (MillCheck, PointCloud, Vec<f64>);

fn simulate_mill(
    p: &Program,
    regions: &[PosedRegion],
    cfg: &ToolpathConfig,
) -> Result<MillResult, ToolpathError> {
    let tool = cfg.mill_tool()?;
    let r = tool.diameter_mm / 2.0;
    let holder_r = tool.holder_diameter_mm / 2.0;
    let mut sims = Vec::new();
    for region in regions {
        let g = region_grid(region, r.max(holder_r) + 1.0, cfg.verify_grid_mm)?;
        let (prepared_top, _) = grid::zbuffer(&g, &region.prepared);
        let (deposit_top, _) = grid::zbuffer(&g, &region.deposit);
        let h = stock_heights(&g, &region.stock, &prepared_top, &deposit_top, STOCK_GAP_MM);
        let stock_max = h.v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        sims.push(MillSim {
            region,
            footprint: deposit_top.v.iter().map(|z| z.is_finite()).collect(),
            g,
            prepared_top,
            h,
            stock_max,
        });
    }
    let mut check = MillCheck::default();
    let safe = cfg.safe_z_mm - 0.01;
    let mut spindle = false;
    let mut first = true;
    for ev in &p.events {
        if let Event::Spindle { state, .. } = ev {
            spindle = *state != SpindleState::Off;
        }
        for mut m in moves_of(ev)? {
            // Where the machine stands before the program is unknown; the
            // first move only says where it goes.
            if std::mem::take(&mut first) {
                m.start = m.end;
            }
            let before = check.holder_collisions
                + check.rapid_cuts
                + check.spindle_off_cuts
                + check.unsafe_table_moves
                + check.unplanned_moves
                + check.plunges;
            if table_moves(&m) {
                if m.start.z.min(m.end.z) < safe {
                    check.unsafe_table_moves += 1;
                }
                continue;
            }
            let mut matched = false;
            for sim in sims.iter_mut().filter(|s| same_pose(&m, s.region)) {
                matched = true;
                let (a, b) = (m.start.xyz(), m.end.xyz());
                let (depth, volume) = sweep(&mut sim.h, &a, &b, r);
                check.removed_mm3 += volume;
                let cut = depth > 1e-4;
                match m.kind {
                    MoveKind::Rapid if cut => check.rapid_cuts += 1,
                    _ if cut && !spindle => check.spindle_off_cuts += 1,
                    _ => {}
                }
                let vertical = (a.x - b.x).hypot(a.y - b.y) < 1e-6 && b.z < a.z;
                if cut && vertical && m.kind != MoveKind::Rapid {
                    check.plunges += 1;
                }
                // The holder: a cylinder from stickout above the tip.
                let holder_bottom = a.z.min(b.z) + tool.stickout_mm;
                if holder_bottom <= sim.stock_max {
                    let hit = [a, b]
                        .iter()
                        .any(|q| sim.h.max_in_disk(q.x, q.y, holder_r) > q.z + tool.stickout_mm);
                    if hit {
                        check.holder_collisions += 1;
                    }
                }
            }
            if !matched && m.start.z.min(m.end.z) < safe {
                check.unplanned_moves += 1;
            }
            let after = check.holder_collisions
                + check.rapid_cuts
                + check.spindle_off_cuts
                + check.unsafe_table_moves
                + check.unplanned_moves
                + check.plunges;
            if after > before && check.problem_lines.len() < 20 {
                check.problem_lines.push(m.line);
            }
        }
    }
    check.collisions = check.holder_collisions
        + check.rapid_cuts
        + check.spindle_off_cuts
        + check.unsafe_table_moves
        + check.unplanned_moves;
    let mut cloud = PointCloud::default();
    let mut colors = Vec::new();
    let mut deviation = Vec::new();
    let bar = cfg.mill.step_down_mm;
    for sim in &sims {
        let home_from_posed = sim.region.posed_from_home.inverse();
        for k in 0..sim.g.v.len() {
            let p = sim.prepared_top.v[k];
            let h = sim.h.v[k];
            if !p.is_finite() || !h.is_finite() {
                continue;
            }
            let dev = h - p;
            if -dev > check.max_gouge_mm {
                check.max_gouge_mm = -dev;
            }
            if !sim.footprint[k] && dev > -1e-4 {
                continue;
            }
            let (x, y) = sim.g.xy(k % sim.g.nx, k / sim.g.nx);
            if sim.footprint[k] && dev > check.max_leftover_mm {
                check.max_leftover_mm = dev;
                check.max_leftover_at_mm = (home_from_posed * Point3::new(x, y, h)).coords.into();
            }
            cloud.points.push(home_from_posed * Point3::new(x, y, h));
            colors.push(colour(dev, bar));
            deviation.push(dev);
        }
    }
    cloud.colors = Some(colors);
    Ok((check, cloud, deviation))
}

/// Blue (gouge of 0.02 mm or more) → green (on size) → red (a full step-down left).
fn colour(dev: f64, bar: f64) -> [u8; 3] {
    if dev < 0.0 {
        let t = (-dev / 0.02).min(1.0);
        [0, (255.0 * (1.0 - t)) as u8, (255.0 * t) as u8]
    } else {
        let t = (dev / bar.max(1e-6)).min(1.0);
        [(255.0 * t) as u8, (255.0 * (1.0 - t)) as u8, 0]
    }
}

struct DepositSim<'a> {
    region: &'a PosedRegion,
    g: Grid,
    base: Vec<f64>,
    a: Vec<(f64, f64)>,
    beads: Vec<Vec<(f64, f64)>>,
}

fn simulate_deposit(
    p: &Program,
    regions: &[PosedRegion],
    cfg: &ToolpathConfig,
) -> Result<DepositCheck, ToolpathError> {
    let dc = &cfg.deposit;
    let half = dc.bead_width_mm / 2.0;
    let mut sims = Vec::new();
    for region in regions {
        let g = region_grid(region, dc.bead_width_mm + 1.0, cfg.verify_grid_mm)?;
        let (prepared_top, _) = grid::zbuffer(&g, &region.prepared);
        let (a_top, a_bottom) = grid::zbuffer(&g, &region.deposit);
        let n = g.v.len();
        let a: Vec<(f64, f64)> = (0..n)
            .map(|k| {
                if a_top.v[k].is_finite() {
                    (a_bottom.v[k], a_top.v[k])
                } else {
                    (0.0, 0.0)
                }
            })
            .collect();
        // Beads count as overfill above the deposit volume where there is
        // one, above the prepared part elsewhere.
        let base: Vec<f64> = (0..n)
            .map(|k| {
                if a_top.v[k].is_finite() {
                    a_top.v[k].max(prepared_top.v[k])
                } else {
                    prepared_top.v[k]
                }
            })
            .collect();
        sims.push(DepositSim {
            region,
            beads: vec![Vec::new(); n],
            g,
            base,
            a,
        });
    }
    let mut check = DepositCheck::default();
    let safe = cfg.safe_z_mm - 0.01;
    let mut arc = false;
    let mut first = true;
    for ev in &p.events {
        if let Event::Action { code, .. } = ev {
            if *code == cfg.post.arc_on {
                arc = true;
            } else if *code == cfg.post.arc_off {
                arc = false;
            }
        }
        for mut m in moves_of(ev)? {
            if std::mem::take(&mut first) {
                m.start = m.end;
            }
            if table_moves(&m) {
                if m.start.z.min(m.end.z) < safe {
                    check.unsafe_moves += 1;
                }
                continue;
            }
            if arc && m.kind == MoveKind::Rapid {
                check.arc_on_rapids += 1;
            }
            let mut matched = false;
            for sim in sims.iter_mut().filter(|s| same_pose(&m, s.region)) {
                matched = true;
                if arc && m.kind != MoveKind::Rapid {
                    let zb = (m.start.z + m.end.z) / 2.0 - dc.standoff_mm;
                    stamp_bead(
                        sim,
                        &m.start.xyz(),
                        &m.end.xyz(),
                        half,
                        (zb, zb + dc.layer_height_mm),
                    );
                }
            }
            if !matched && m.start.z.min(m.end.z) < safe {
                check.unsafe_moves += 1;
            }
        }
    }
    check.arc_left_on = arc;
    let mut a_total = 0.0;
    let mut a_covered = 0.0;
    for sim in &mut sims {
        let area = sim.g.cell * sim.g.cell;
        for k in 0..sim.g.v.len() {
            let beads = merge(&mut sim.beads[k]);
            let (lo, hi) = sim.a[k];
            a_total += (hi - lo).max(0.0) * area;
            let mut covered = 0.0;
            let mut over = 0.0;
            let mut all = 0.0;
            for &(b0, b1) in &beads {
                all += b1 - b0;
                covered += (b1.min(hi) - b0.max(lo)).max(0.0);
                let base = if sim.base[k].is_finite() {
                    sim.base[k]
                } else {
                    f64::NEG_INFINITY
                };
                over += (b1 - b0.max(base)).max(0.0);
            }
            a_covered += covered * area;
            check.overfill_mm3 += over * area;
            check.deposited_mm3 += all * area;
        }
    }
    check.deposit_volume_mm3 = a_total;
    check.coverage = if a_total > 0.0 {
        a_covered / a_total
    } else {
        1.0
    };
    Ok(check)
}

fn stamp_bead(sim: &mut DepositSim, a: &Point3, b: &Point3, half: f64, band: (f64, f64)) {
    let g = &sim.g;
    let (Some((i0, i1)), Some((j0, j1))) = (
        g.range_x(a.x.min(b.x) - half, a.x.max(b.x) + half),
        g.range_y(a.y.min(b.y) - half, a.y.max(b.y) + half),
    ) else {
        return;
    };
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let len2 = dx * dx + dy * dy;
    for j in j0..=j1 {
        for i in i0..=i1 {
            let (qx, qy) = g.xy(i, j);
            let t = if len2 > 0.0 {
                (((qx - a.x) * dx + (qy - a.y) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (px, py) = (a.x + dx * t, a.y + dy * t);
            if (qx - px).powi(2) + (qy - py).powi(2) <= half * half {
                let k = g.idx(i, j);
                let list = &mut sim.beads[k];
                if !list
                    .iter()
                    .any(|&(l, h)| (l - band.0).abs() < 1e-6 && (h - band.1).abs() < 1e-6)
                {
                    list.push(band);
                }
            }
        }
    }
}

/// Union of intervals, sorted and disjoint.
fn merge(list: &mut [(f64, f64)]) -> Vec<(f64, f64)> {
    list.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<(f64, f64)> = Vec::new();
    for &(a, b) in list.iter() {
        match out.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    out
}
