//! Z-level pocketing of the cut (thesis §5, future work: "bring Mastercam's
//! step into the sequence"): from the top of the stock down to the prepared
//! floor in steps ≤ `step_down_mm`, one-way raster rows ≤ 40 % of the
//! diameter apart, climb milling, ramp entries, then finishing contours on
//! the walls of every level and a finishing raster on the floor.
//!
//! Gouge-free by construction: every commanded tip height is the exact
//! drop-cutter height of the flat end mill over the prepared mesh or higher
//! (`grid::DropCutter`), and the level's work area is where that height is
//! at or below the level.

use rayon::prelude::*;

use super::grid::{self, DropCutter, Grid};
use super::{
    region_grid, stock_heights, Op, PosedRegion, RegionStats, ToolpathConfig, ToolpathError,
    STOCK_GAP_MM,
};
use crate::math::Point3;

/// A sampled drop-cutter height field plus the exact cutter for the path.
struct Clamp {
    cutter: DropCutter,
    lift: f64,
    field: Grid,
}

impl Clamp {
    fn new(g: &Grid, triangles: &[[Point3; 3]], radius: f64, lift: f64) -> Clamp {
        let cutter = DropCutter::new(triangles.to_vec(), radius);
        let mut field = g.like(0.0);
        let nx = g.nx;
        field.v.par_iter_mut().enumerate().for_each(|(k, v)| {
            let (x, y) = g.xy(k % nx, k / nx);
            *v = cutter.height(x, y) + lift;
        });
        Clamp {
            cutter,
            lift,
            field,
        }
    }

    fn at(&self, x: f64, y: f64) -> f64 {
        self.cutter.height(x, y) + self.lift
    }
}

pub(crate) fn plan(
    r: &PosedRegion,
    cfg: &ToolpathConfig,
    stats: &mut RegionStats,
) -> Result<Vec<Op>, ToolpathError> {
    let tool = cfg.mill_tool()?;
    let mc = &cfg.mill;
    let radius = tool.diameter_mm / 2.0;
    let g = region_grid(r, radius + 1.0, cfg.grid_mm)?;
    let (prepared_top, _) = grid::zbuffer(&g, &r.prepared);
    let (deposit_top, _) = grid::zbuffer(&g, &r.deposit);
    let stock = stock_heights(&g, &r.stock, &prepared_top, &deposit_top, STOCK_GAP_MM);
    let footprint: Vec<bool> = deposit_top.v.iter().map(|z| z.is_finite()).collect();

    // Where the stock stands above the prepared part inside the footprint.
    let mut z_top = f64::NEG_INFINITY;
    let mut z_floor = f64::INFINITY;
    let mut roi_top = f64::NEG_INFINITY;
    for ((&s, &p), &inside) in stock.v.iter().zip(&prepared_top.v).zip(&footprint) {
        if s.is_finite() {
            roi_top = roi_top.max(s);
        }
        if inside && p.is_finite() {
            z_floor = z_floor.min(p);
            if s > p + 0.01 {
                z_top = z_top.max(s);
            }
        }
    }
    let mut ops = vec![Op::Comment(format!(
        "region {}: mill at table a={:.3} b={:.3}",
        r.id, r.a_deg, r.b_deg
    ))];
    if !(z_top.is_finite() && z_floor.is_finite() && z_top > z_floor) {
        ops.push(Op::Comment(format!(
            "region {}: no material above the prepared part",
            r.id
        )));
        return Ok(ops);
    }
    let z_clear = roi_top + mc.clearance_mm;
    let levels_n = ((z_top - z_floor) / mc.step_down_mm - 1e-9).ceil().max(1.0) as usize;
    let step = (z_top - z_floor) / levels_n as f64;
    let levels: Vec<f64> = (1..=levels_n).map(|k| z_top - k as f64 * step).collect();
    stats.mill_levels = levels_n;

    let rough = Clamp::new(
        &g,
        &r.prepared,
        radius + mc.wall_allowance_mm,
        mc.floor_allowance_mm,
    );
    let finish = Clamp::new(&g, &r.prepared, radius, 0.0);
    // Material at height z that must go: stock above z, prepared below it.
    let material_distance = |z: f64| {
        let m: Vec<bool> = (0..g.v.len())
            .map(|k| footprint[k] && stock.v[k] > z + 1e-6 && prepared_top.v[k] < z + 1e-3)
            .collect();
        let any = m.iter().any(|&b| b);
        (grid::distance_to_set(&g, &m), any)
    };
    // A centre is in the level's work area where the cutter may sit at z
    // (1 µm slack so a flat floor at exactly z counts; every commanded
    // point is still clamped to the exact drop-cutter height) and reaches
    // material.
    let work_field = |clamp: &Clamp, z: f64, dist: &Grid| -> Vec<f64> {
        (0..g.v.len())
            .map(|k| (clamp.field.v[k] - z - 1e-3).max(dist.v[k] - radius))
            .collect()
    };
    let pass = Pass {
        z_clear,
        entry_above: step + 0.2,
        tan_ramp: mc.ramp_angle_deg.to_radians().tan(),
        feed: tool.feed_mm_per_min,
        plunge: tool.plunge_mm_per_min,
        spacing: cfg.grid_mm,
    };
    ops.push(Op::SafeZ);
    ops.push(Op::Table {
        a: r.a_deg,
        b: r.b_deg,
    });
    ops.push(Op::SpindleOn(tool.rpm));
    let mut last_rough = f64::INFINITY;
    let row_step = ((mc.step_over_fraction * tool.diameter_mm) / g.cell)
        .floor()
        .max(1.0) as usize;
    let finish_row_step = ((mc.finish_step_over_fraction * tool.diameter_mm) / g.cell)
        .floor()
        .max(1.0) as usize;
    let rows = |ops: &mut Vec<Op>,
                clamp: &Clamp,
                z: f64,
                field: &[f64],
                row_step: usize,
                stats: &mut RegionStats| {
        // Rows from +y to -y, each cut towards +x: the uncut material is
        // on the cutter's right, climb milling with an M3 spindle.
        let mut j = g.ny as isize - 1;
        while j >= 0 {
            let y = g.y0 + j as f64 * g.cell;
            for (xa, xb) in grid::row_segments(&g, field, j as usize) {
                let path = vec![(xa, y), (xb, y)];
                if pass.emit(ops, &path, z, clamp) {
                    stats.mill_passes += 1;
                } else {
                    stats.mill_skipped_passes += 1;
                }
            }
            j -= row_step as isize;
        }
    };
    for &z in &levels {
        let zr = z.max(z_floor + mc.floor_allowance_mm);
        if zr >= last_rough - 1e-6 {
            continue;
        }
        last_rough = zr;
        let (dist, any) = material_distance(zr);
        if !any {
            continue;
        }
        ops.push(Op::Comment(format!("rough level z={zr:.3}")));
        let field = work_field(&rough, zr, &dist);
        rows(&mut ops, &rough, zr, &field, row_step, stats);
    }
    // Finishing: the walls (counter-clockwise: wall on the right, climb)
    // at finish_step_down_mm levels, then the floor. A finer step than the
    // roughing keeps the terrace a z-level step leaves on a sloped wall well
    // inside the step-down even where the sampled contour falls a few µm
    // short of the wall.
    let finish_n = ((z_top - z_floor) / mc.finish_step_down_mm - 1e-9)
        .ceil()
        .max(1.0) as usize;
    let finish_levels: Vec<f64> = (1..=finish_n)
        .map(|k| z_top - k as f64 * (z_top - z_floor) / finish_n as f64)
        .collect();
    for &z in &finish_levels {
        let (dist, any) = material_distance(z);
        if !any {
            continue;
        }
        ops.push(Op::Comment(format!("finish walls z={z:.3}")));
        let field = work_field(&finish, z, &dist);
        for ring in grid::contours(&g, &field) {
            let mut path = ring.clone();
            path.push(ring[0]);
            if pass.emit(&mut ops, &path, z, &finish) {
                stats.mill_passes += 1;
            } else {
                stats.mill_skipped_passes += 1;
            }
        }
    }
    // The floor: a raster at the exact drop-cutter height over every cell
    // of the footprint with material above the prepared part, not only at
    // the lowest floor. A cut made of many cones (a scanned cavity: one per
    // damaged point, each at its own depth) has floors at every height; a
    // z-level pass finishes a floor only where it lies on a level, and
    // between levels the roughing's floor allowance plus part of a finish
    // step stay behind (0.3–0.5 mm on a pipeline-made die cavity). The
    // commanded heights never go below the drop-cutter height (`Pass::emit`
    // takes the larger of z_floor and the clamp), so this cannot gouge.
    let left: Vec<bool> = (0..g.v.len())
        .map(|k| footprint[k] && stock.v[k] > prepared_top.v[k] + 1e-3)
        .collect();
    if left.iter().any(|&b| b) {
        let dist = grid::distance_to_set(&g, &left);
        let field: Vec<f64> = (0..g.v.len())
            .map(|k| {
                if finish.field.v[k].is_finite() {
                    dist.v[k] - radius
                } else {
                    1.0
                }
            })
            .collect();
        ops.push(Op::Comment(format!("finish floors from z={z_floor:.3}")));
        rows(&mut ops, &finish, z_floor, &field, finish_row_step, stats);
        // Rest machining. A floor only as wide as the cutter (the floor of
        // the cone at one damaged point: a scanned cavity's floor is many of
        // them, at the depths of its noisy points) is reached only with the
        // cutter centred on it: off centre by e the cutter rests on the
        // wall, e · cot θ higher (0.3 mm for e = 0.1 mm at 18°), so neither
        // a raster row (up to half a row step away) nor a z-level contour
        // (only at its levels) finishes it; on a pipeline-made die cavity
        // they left 0.35 mm. So the passes so far run on the stock (the
        // twin's dexel sweep), and wherever they leave more than
        // `rest_target` above the prepared part the cutter is sent, on a
        // short pass, to the centre within its radius where it comes down
        // lowest, found to 1 µm on the exact drop-cutter height: the best
        // any cutter can do there (the prepared surface closed by the
        // cutter's disk). A spot's pass moves the cutter over its
        // neighbours too: a few rounds, each on what the ones before left.
        // The terraces the wall contours leave between their levels are up
        // to a finishing step high by design: rest machining goes after
        // what stands above them, well inside the leftover bar (the
        // step-down).
        let rest_target = mc.finish_step_down_mm;
        let mut machined = stock.clone();
        let mut at: Option<Point3> = None;
        let mut simulated = 0;
        for _round in 0..3 {
            for op in &ops[simulated..] {
                match op {
                    Op::Rapid(p) | Op::Feed(p, _) => {
                        let from = at.unwrap_or(*p);
                        super::verify::sweep(&mut machined, &from, p, radius);
                        at = Some(*p);
                    }
                    Op::SafeZ => at = at.map(|p| Point3::new(p.x, p.y, z_clear)),
                    _ => {}
                }
            }
            simulated = ops.len();
            let spots = rest_positions(
                &g,
                &finish,
                &machined,
                &prepared_top,
                &footprint,
                radius,
                rest_target,
            );
            if spots.is_empty() {
                break;
            }
            stats.mill_spot_passes += spots.len();
            ops.push(Op::Comment(format!(
                "rest machining: {} spots",
                spots.len()
            )));
            for (x, y) in spots {
                let half = g.cell;
                let path = [(x - half, y), (x, y), (x + half, y)];
                // Enter just above what the passes so far left under the
                // cutter (a rapid may not touch it).
                let left = machined.max_in_disk(x - half, y, radius + half);
                let spot_pass = Pass {
                    entry_above: (left - finish.at(x - half, y)).max(0.0) + 0.05,
                    ..pass
                };
                if spot_pass.emit(&mut ops, &path, z_floor, &finish) {
                    stats.mill_passes += 1;
                } else {
                    stats.mill_skipped_passes += 1;
                }
            }
        }
    }
    ops.push(Op::SafeZ);
    // The next region's table move runs with the spindle stopped.
    ops.push(Op::SpindleOff);
    Ok(ops)
}

/// For every sample of the footprint where `machined` stands more than
/// `target` above `prepared`, the cutter centre within `radius`
/// of it where the cutter comes down lowest (best sample, then a pattern
/// search on the exact height kept within the radius), when that is lower
/// than what is left; nearly coincident centres merged.
fn rest_positions(
    g: &Grid,
    clamp: &Clamp,
    machined: &Grid,
    prepared: &Grid,
    footprint: &[bool],
    radius: f64,
    target: f64,
) -> Vec<(f64, f64)> {
    let (nx, ny) = (g.nx, g.ny);
    let left: Vec<usize> = (0..nx * ny)
        .filter(|&k| {
            footprint[k] && prepared.v[k].is_finite() && machined.v[k] - prepared.v[k] > target
        })
        .collect();
    let reach = (radius / g.cell).floor() as isize;
    let f = &clamp.field.v;
    let found: Vec<Option<(f64, f64)>> = left
        .par_iter()
        .map(|&k| {
            let (i, j) = ((k % nx) as isize, (k / nx) as isize);
            let (px, py) = g.xy(i as usize, j as usize);
            let within = (radius - 1e-3).max(0.0);
            let mut best = (f64::INFINITY, 0usize);
            for dj in -reach..=reach {
                for di in -reach..=reach {
                    let (a, b) = (i + di, j + dj);
                    if a < 0 || b < 0 || a >= nx as isize || b >= ny as isize {
                        continue;
                    }
                    // Strictly inside: the cutter must cover the sample
                    // beyond rounding.
                    if ((di * di + dj * dj) as f64).sqrt() * g.cell > within {
                        continue;
                    }
                    let n = b as usize * nx + a as usize;
                    if f[n] < best.0 {
                        best = (f[n], n);
                    }
                }
            }
            if !best.0.is_finite() {
                return None;
            }
            let (mut x, mut y) = g.xy(best.1 % nx, best.1 / nx);
            let mut h = best.0;
            let mut step = g.cell / 2.0;
            while step > 1e-3 {
                let mut moved = false;
                for (dx, dy) in COMPASS {
                    let (cx, cy) = (x + dx * step, y + dy * step);
                    if (cx - px).hypot(cy - py) > within {
                        continue;
                    }
                    let hc = clamp.at(cx, cy);
                    if hc < h {
                        (x, y, h) = (cx, cy, hc);
                        moved = true;
                    }
                }
                if !moved {
                    step /= 2.0;
                }
            }
            (h < machined.v[k] - 0.01).then_some((x, y))
        })
        .collect();
    let mut out: Vec<(f64, f64)> = Vec::new();
    for (x, y) in found.into_iter().flatten() {
        if !out.iter().any(|&(a, b)| (a - x).hypot(b - y) < 0.02) {
            out.push((x, y));
        }
    }
    out
}

/// Eight directions of a pattern search.
const COMPASS: [(f64, f64); 8] = [
    (1.0, 0.0),
    (-1.0, 0.0),
    (0.0, 1.0),
    (0.0, -1.0),
    (
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
    ),
    (
        -std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
    ),
    (
        std::f64::consts::FRAC_1_SQRT_2,
        -std::f64::consts::FRAC_1_SQRT_2,
    ),
    (
        -std::f64::consts::FRAC_1_SQRT_2,
        -std::f64::consts::FRAC_1_SQRT_2,
    ),
];

#[derive(Clone, Copy)]
struct Pass {
    z_clear: f64,
    /// Ramps start this far above the level: above what the level above left.
    entry_above: f64,
    tan_ramp: f64,
    feed: f64,
    plunge: f64,
    spacing: f64,
}

impl Pass {
    /// One pass along `path` at level `z` (never below the clamp): rapid at
    /// clearance, rapid down to the ramp start, ramp in along the path
    /// (back and forth when short), back to the start, the cut, retract.
    /// Returns false (and emits nothing) for a path too short to ramp on.
    fn emit(&self, ops: &mut Vec<Op>, path: &[(f64, f64)], z: f64, clamp: &Clamp) -> bool {
        let zc = |p: (f64, f64)| z.max(clamp.at(p.0, p.1));
        let mut pts = refine(&densify(path, self.spacing), &zc);
        // Samples closer than the post's 0.1 µm resolution (a contour
        // through a grid sample crosses two cell edges at the same point)
        // would post as a vertical move: a plunge where it descends.
        pts.dedup_by(|b, a| dist(*a, *b) < 1e-4);
        let length: f64 = pts.windows(2).map(|w| dist(w[0], w[1])).sum();
        if length < 0.05 {
            return false;
        }
        let cut: Vec<Point3> = pts.iter().map(|&p| Point3::new(p.0, p.1, zc(p))).collect();
        let start_z = (cut[0].z + self.entry_above).min(self.z_clear);
        ops.push(Op::Rapid(Point3::new(cut[0].x, cut[0].y, self.z_clear)));
        ops.push(Op::Rapid(Point3::new(cut[0].x, cut[0].y, start_z)));
        // Ramp: walk the path forwards and backwards, descending at the
        // ramp angle, until the ramp reaches the cut height.
        let mut zr = start_z;
        let mut at = 0usize;
        let mut forward = true;
        let mut guard = 0;
        let mut ramp: Vec<Point3> = Vec::new();
        while zr > cut[at].z + 1e-9 && guard < 100_000 {
            guard += 1;
            let next = if forward {
                if at + 1 >= cut.len() {
                    forward = false;
                    continue;
                }
                at + 1
            } else {
                if at == 0 {
                    forward = true;
                    continue;
                }
                at - 1
            };
            let d = dist(pts[at], pts[next]);
            let drop = d * self.tan_ramp;
            let target = cut[next].z;
            if zr <= target {
                // The path rises above the ramp here (a wall's clamp): the
                // ramp has reached the cut.
                ramp.push(cut[next]);
                at = next;
                break;
            }
            if zr - drop <= target {
                // Reaches the cut height on this span.
                let t = if drop > 0.0 {
                    ((zr - target) / drop).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let (x, y) = (
                    pts[at].0 + (pts[next].0 - pts[at].0) * t,
                    pts[at].1 + (pts[next].1 - pts[at].1) * t,
                );
                // A ramp that reaches the cut at the span's end (t = 1 up to
                // rounding) goes straight on: a second point on the same
                // spot, posted to 4 decimals, would be a vertical feed of a
                // few 0.1 µm into material, i.e. a plunge.
                if dist((x, y), pts[next]) > 1e-4 {
                    let zl = z.max(clamp.at(x, y));
                    ramp.push(Point3::new(x, y, zl));
                }
                // Finish the span at cut height.
                ramp.push(cut[next]);
                at = next;
                break;
            }
            zr -= drop;
            ramp.push(Point3::new(pts[next].0, pts[next].1, zr.max(cut[next].z)));
            at = next;
        }
        for p in ramp {
            ops.push(Op::Feed(p, self.plunge));
        }
        // Back to the start along the ramped track, at cut height.
        for k in (0..at).rev() {
            ops.push(Op::Feed(cut[k], self.feed));
        }
        let kept = simplify(&cut);
        for p in kept.into_iter().skip(1) {
            ops.push(Op::Feed(p, self.feed));
        }
        let end = *cut.last().unwrap_or(&cut[0]);
        ops.push(Op::Rapid(Point3::new(end.x, end.y, self.z_clear)));
        true
    }
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Points along the polyline at most `spacing` apart (ends kept).
fn densify(path: &[(f64, f64)], spacing: f64) -> Vec<(f64, f64)> {
    let mut out = vec![path[0]];
    for w in path.windows(2) {
        let n = (dist(w[0], w[1]) / spacing).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push((
                w[0].0 + (w[1].0 - w[0].0) * t,
                w[0].1 + (w[1].1 - w[0].1) * t,
            ));
        }
    }
    out
}

/// Splits spans where the straight move between two samples would dip
/// under the clamp at their middle by more than 2 µm: over a ridge (two
/// cones of a scanned cavity meet) the drop-cutter height bends down, and a
/// chord between samples 0.1 mm apart cuts a few hundredths into it.
fn refine(pts: &[(f64, f64)], zc: &impl Fn((f64, f64)) -> f64) -> Vec<(f64, f64)> {
    fn split(
        a: (f64, f64),
        b: (f64, f64),
        za: f64,
        zb: f64,
        zc: &impl Fn((f64, f64)) -> f64,
        depth: u32,
        out: &mut Vec<(f64, f64)>,
    ) {
        let m = ((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0);
        let zm = zc(m);
        if depth < 10 && zm > (za + zb) / 2.0 + 0.002 {
            split(a, m, za, zm, zc, depth + 1, out);
            split(m, b, zm, zb, zc, depth + 1, out);
        } else {
            out.push(b);
        }
    }
    let mut out = vec![pts[0]];
    for w in pts.windows(2) {
        split(w[0], w[1], zc(w[0]), zc(w[1]), zc, 0, &mut out);
    }
    out
}

/// Drops interior points on a straight, level run (same z, collinear).
fn simplify(p: &[Point3]) -> Vec<Point3> {
    if p.len() <= 2 {
        return p.to_vec();
    }
    let mut out = vec![p[0]];
    for k in 1..p.len() - 1 {
        let (a, b, c) = (out[out.len() - 1], p[k], p[k + 1]);
        let level = (a.z - b.z).abs() < 1e-6 && (b.z - c.z).abs() < 1e-6;
        let ab = b - a;
        let bc = c - b;
        let cross = ab.x * bc.y - ab.y * bc.x;
        let collinear = cross.abs() <= 1e-9 * ab.norm().max(1e-9) * bc.norm().max(1e-9) * 1e3
            && ab.dot(&bc) > 0.0;
        if !(level && collinear) {
            out.push(b);
        }
    }
    out.push(p[p.len() - 1]);
    out
}
