//! PTA deposition of the missing volume: slice the deposit into layers of
//! `layer_height_mm`, lay a contour bead half a bead inside each layer's
//! outline, fill inside it with raster beads `bead_width·(1 − overlap)`
//! apart, rows along x on even layers and along y on odd ones (crossing
//! rasters, as in the thesis's Aplus paths), arc off on every travel move,
//! a dwell between layers, the torch at its standoff above the layer below.

use super::grid::{self, Grid};
use super::{region_grid, Op, PosedRegion, RegionStats, ToolpathConfig, ToolpathError};
use crate::math::Point3;

pub(crate) fn plan(
    r: &PosedRegion,
    cfg: &ToolpathConfig,
    stats: &mut RegionStats,
) -> Result<Vec<Op>, ToolpathError> {
    let dc = &cfg.deposit;
    let post = &cfg.post;
    let w = dc.bead_width_mm;
    let h = dc.layer_height_mm;
    let g = region_grid(r, w + 1.0, cfg.grid_mm)?;
    let (prepared_top, _) = grid::zbuffer(&g, &r.prepared);
    let (a_top, a_bottom) = grid::zbuffer(&g, &r.deposit);
    let mut z_min = f64::INFINITY;
    let mut z_max = f64::NEG_INFINITY;
    for k in 0..g.v.len() {
        if a_top.v[k].is_finite() && a_top.v[k] - a_bottom.v[k] > 1e-3 {
            z_min = z_min.min(a_bottom.v[k]);
            z_max = z_max.max(a_top.v[k]);
        }
    }
    let mut ops = vec![Op::Comment(format!(
        "region {}: deposit at table a={:.3} b={:.3}",
        r.id, r.a_deg, r.b_deg
    ))];
    if !(z_min.is_finite() && z_max > z_min) {
        ops.push(Op::Comment(format!("region {}: nothing to deposit", r.id)));
        return Ok(ops);
    }
    let layers = ((z_max - z_min) / h - 1e-6).ceil().max(1.0) as usize;
    let roi_top = prepared_top
        .v
        .iter()
        .copied()
        .filter(|z| z.is_finite())
        .fold(z_max, f64::max);
    // Travel height: over the finished deposit and everything near it.
    let z_clear = roi_top.max(z_min + layers as f64 * h) + dc.standoff_mm + dc.clearance_mm;
    let current = post.current_code(dc.arc_current_a)?;
    let gas = post.gas_code(dc.powder_gas_l_per_min)?;
    ops.push(Op::SafeZ);
    ops.push(Op::Table {
        a: r.a_deg,
        b: r.b_deg,
    });
    let pitch = (w * (1.0 - dc.overlap)).max(g.cell);
    let row_step = (pitch / g.cell).floor().max(1.0) as usize;
    for layer in 0..layers {
        let zb = z_min + layer as f64 * h;
        let zt = zb + h;
        let inside: Vec<bool> = (0..g.v.len())
            .map(|k| a_top.v[k].is_finite() && a_bottom.v[k] < zt - 0.01 && a_top.v[k] > zb + 0.01)
            .collect();
        if !inside.iter().any(|&b| b) {
            continue;
        }
        let depth = grid::distance_to_outside(&g, &inside);
        let deepest = depth.v.iter().copied().fold(0.0, f64::max);
        // The contour runs half a bead inside the outline; a layer thinner
        // than a bead gets one bead along its middle.
        let inset = (w / 2.0).min(0.9 * deepest);
        let field: Vec<f64> = depth.v.iter().map(|d| inset - d).collect();
        let mut paths: Vec<Vec<(f64, f64)>> = Vec::new();
        for mut ring in grid::contours(&g, &field) {
            let first = ring[0];
            ring.push(first);
            paths.push(ring);
        }
        paths.extend(raster(&g, &field, row_step, layer % 2 == 1, pitch));
        let z_torch = zb + dc.standoff_mm;
        ops.push(Op::Comment(format!(
            "layer {} of {layers}: beads {zb:.3} to {zt:.3}",
            layer + 1
        )));
        for path in &paths {
            if path.len() < 2 {
                continue;
            }
            stats.deposit_beads += 1;
            let (x, y) = path[0];
            ops.push(Op::Rapid(Point3::new(x, y, z_clear)));
            ops.push(Op::Rapid(Point3::new(x, y, z_torch)));
            // Arc-on sequence (thesis §4.4, PROTOCOLS.md): gas set-point, gas
            // on and its pre-flow, pilot, current set-point, arc. The cell
            // refuses M100 unless the gas has flowed `pre_flow_s` with the
            // pilot lit, so the dwell sits between gas on and the arc.
            ops.push(Op::Cell {
                code: post.gas_flow,
                p: Some(gas),
                what: "powder-gas flow set-point",
            });
            ops.push(Op::Cell {
                code: post.powder_on,
                p: None,
                what: "powder gas on",
            });
            ops.push(Op::Dwell(dc.preflow_s));
            ops.push(Op::Cell {
                code: post.pilot_on,
                p: None,
                what: "pilot arc on",
            });
            ops.push(Op::Cell {
                code: post.arc_current,
                p: Some(current),
                what: "arc current set-point",
            });
            ops.push(Op::Cell {
                code: post.arc_on,
                p: None,
                what: "arc on",
            });
            for &(x, y) in &path[1..] {
                ops.push(Op::Feed(Point3::new(x, y, z_torch), dc.feed_mm_per_min));
            }
            // Arc-off sequence: arc off, gas post-flow, gas off, pilot off.
            ops.push(Op::Cell {
                code: post.arc_off,
                p: None,
                what: "arc off",
            });
            ops.push(Op::Dwell(dc.postflow_s));
            ops.push(Op::Cell {
                code: post.powder_off,
                p: None,
                what: "powder gas off",
            });
            ops.push(Op::Cell {
                code: post.pilot_off,
                p: None,
                what: "pilot arc off",
            });
            let (x, y) = path[path.len() - 1];
            ops.push(Op::Rapid(Point3::new(x, y, z_clear)));
        }
        stats.deposit_layers += 1;
        if layer + 1 < layers {
            ops.push(Op::Dwell(dc.interlayer_dwell_s));
        }
    }
    ops.push(Op::SafeZ);
    Ok(ops)
}

/// Raster rows inside `field < 0`, `row_step` samples apart, boustrophedon;
/// a row joins the previous bead when the step between them stays inside.
fn raster(
    g: &Grid,
    field: &[f64],
    row_step: usize,
    along_y: bool,
    pitch: f64,
) -> Vec<Vec<(f64, f64)>> {
    // Rows along y: run the x-row code on the transposed grid.
    let (tg, tf);
    let (grid, f): (&Grid, &[f64]) = if along_y {
        let mut t = Grid::new(g.y0, g.x0, g.cell, g.ny, g.nx, 0.0);
        for j in 0..g.ny {
            for i in 0..g.nx {
                t.v[i * g.ny + j] = field[j * g.nx + i];
            }
        }
        tf = t.v.clone();
        tg = t;
        (&tg, &tf)
    } else {
        (g, field)
    };
    let inside_at = |u: f64, v: f64| -> bool {
        grid.nearest(u, v)
            .is_some_and(|(i, j)| f[grid.idx(i, j)] < 0.0)
    };
    let mut paths: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut reverse = false;
    let mut j = 0usize;
    while j < grid.ny {
        let v = grid.y0 + j as f64 * grid.cell;
        let mut segs = grid::row_segments(grid, f, j);
        segs.retain(|s| s.1 - s.0 > 1e-3);
        if reverse {
            segs.reverse();
        }
        for (a, b) in segs {
            let (s, e) = if reverse {
                ((b, v), (a, v))
            } else {
                ((a, v), (b, v))
            };
            let joined = paths.last_mut().is_some_and(|last| {
                let end = last[last.len() - 1];
                let gap = (end.0 - s.0).hypot(end.1 - s.1);
                let mid = ((end.0 + s.0) / 2.0, (end.1 + s.1) / 2.0);
                if gap <= 1.5 * pitch && inside_at(mid.0, mid.1) && (end.1 - s.1).abs() > 1e-9 {
                    last.push(s);
                    last.push(e);
                    true
                } else {
                    false
                }
            });
            if !joined {
                paths.push(vec![s, e]);
            }
        }
        reverse = !reverse;
        j += row_step;
    }
    if along_y {
        for p in &mut paths {
            for q in p.iter_mut() {
                *q = (q.1, q.0);
            }
        }
    }
    paths
}
