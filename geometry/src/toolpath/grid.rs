//! Height fields on a regular xy grid in the region frame (machine frame
//! after the table move, tool along +z): z-buffered meshes, the exact
//! drop-cutter height of a flat end mill, distance transforms and iso-contours.
//! The z-level and raster methods of CAM (Choi & Jerard, "Sculptured Surface
//! Machining", 1998, ch. 4 and 7) on samples rather than polygons.

use crate::math::Point3;

/// Samples at `(x0 + i·cell, y0 + j·cell)`, `i < nx`, `j < ny`, row-major in j.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Grid {
    pub x0: f64,
    pub y0: f64,
    pub cell: f64,
    pub nx: usize,
    pub ny: usize,
    pub v: Vec<f64>,
}

impl Grid {
    pub fn new(x0: f64, y0: f64, cell: f64, nx: usize, ny: usize, fill: f64) -> Grid {
        Grid {
            x0,
            y0,
            cell,
            nx,
            ny,
            v: vec![fill; nx * ny],
        }
    }

    pub fn like(&self, fill: f64) -> Grid {
        Grid::new(self.x0, self.y0, self.cell, self.nx, self.ny, fill)
    }

    #[inline]
    pub fn idx(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    #[inline]
    pub fn at(&self, i: usize, j: usize) -> f64 {
        self.v[j * self.nx + i]
    }

    #[inline]
    pub fn xy(&self, i: usize, j: usize) -> (f64, f64) {
        (
            self.x0 + i as f64 * self.cell,
            self.y0 + j as f64 * self.cell,
        )
    }

    /// Highest value within `radius` (mm) of (x, y): what a flat disc of
    /// that radius rests on (the mill's drop height, the holder's clearance).
    pub fn max_in_disk(&self, x: f64, y: f64, radius: f64) -> f64 {
        let mut best = f64::NEG_INFINITY;
        if let (Some((i0, i1)), Some((j0, j1))) = (
            self.range_x(x - radius, x + radius),
            self.range_y(y - radius, y + radius),
        ) {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let (qx, qy) = self.xy(i, j);
                    if (qx - x).powi(2) + (qy - y).powi(2) <= radius * radius {
                        best = best.max(self.at(i, j));
                    }
                }
            }
        }
        best
    }

    /// Index range of samples whose coordinate lies in `[lo, hi]` along x.
    pub fn range_x(&self, lo: f64, hi: f64) -> Option<(usize, usize)> {
        range(self.x0, self.cell, self.nx, lo, hi)
    }

    pub fn range_y(&self, lo: f64, hi: f64) -> Option<(usize, usize)> {
        range(self.y0, self.cell, self.ny, lo, hi)
    }

    /// Nearest sample to (x, y), if on the grid.
    pub fn nearest(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let i = ((x - self.x0) / self.cell).round();
        let j = ((y - self.y0) / self.cell).round();
        if i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny {
            Some((i as usize, j as usize))
        } else {
            None
        }
    }

    /// Largest value within `radius` of each sample (a morphological
    /// dilation by a disk), row by row with the disk's half-widths.
    pub fn max_filter_disk(&self, radius: f64) -> Grid {
        let k = (radius / self.cell).floor() as isize;
        let mut out = self.like(f64::NEG_INFINITY);
        for dj in -k..=k {
            let half = ((radius / self.cell).powi(2) - (dj * dj) as f64)
                .max(0.0)
                .sqrt()
                .floor() as isize;
            for j in 0..self.ny as isize {
                let sj = j + dj;
                if sj < 0 || sj >= self.ny as isize {
                    continue;
                }
                let row = &self.v[sj as usize * self.nx..(sj as usize + 1) * self.nx];
                let maxed = sliding_max(row, half as usize);
                let o = &mut out.v[j as usize * self.nx..(j as usize + 1) * self.nx];
                for (a, b) in o.iter_mut().zip(maxed) {
                    if b > *a {
                        *a = b;
                    }
                }
            }
        }
        out
    }
}

fn range(origin: f64, cell: f64, n: usize, lo: f64, hi: f64) -> Option<(usize, usize)> {
    if n == 0 || lo.is_nan() || hi.is_nan() || lo > hi {
        return None;
    }
    let a = ((lo - origin) / cell).ceil().max(0.0);
    let b = ((hi - origin) / cell).floor().min(n as f64 - 1.0);
    (a <= b).then_some((a as usize, b as usize))
}

/// Max over the window `[i - half, i + half]` (van Herk / Gil-Werman would
/// be O(n); a monotone deque is as fast and simpler).
fn sliding_max(row: &[f64], half: usize) -> Vec<f64> {
    let n = row.len();
    let mut out = vec![f64::NEG_INFINITY; n];
    let mut deque: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
    let mut next = 0;
    for (i, slot) in out.iter_mut().enumerate() {
        let hi = (i + half).min(n - 1);
        while next <= hi {
            while deque.back().is_some_and(|&b| row[b] <= row[next]) {
                deque.pop_back();
            }
            deque.push_back(next);
            next += 1;
        }
        let lo = i.saturating_sub(half);
        while deque.front().is_some_and(|&f| f < lo) {
            deque.pop_front();
        }
        if let Some(&f) = deque.front() {
            *slot = row[f];
        }
    }
    out
}

/// Top (largest z) and bottom (smallest z) of a triangle set over each
/// sample, `-inf` / `+inf` where no triangle covers it (a z-buffer).
pub(crate) fn zbuffer(grid: &Grid, triangles: &[[Point3; 3]]) -> (Grid, Grid) {
    let mut top = grid.like(f64::NEG_INFINITY);
    let mut bottom = grid.like(f64::INFINITY);
    for t in triangles {
        let [a, b, c] = *t;
        let det = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
        if det.abs() < 1e-12 {
            continue; // vertical: seen edge-on from the tool
        }
        let (xmin, xmax) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
        let (ymin, ymax) = (a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y));
        let (Some((i0, i1)), Some((j0, j1))) = (
            grid.range_x(xmin - 1e-9, xmax + 1e-9),
            grid.range_y(ymin - 1e-9, ymax + 1e-9),
        ) else {
            continue;
        };
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (x, y) = grid.xy(i, j);
                let l1 = ((x - a.x) * (c.y - a.y) - (c.x - a.x) * (y - a.y)) / det;
                let l2 = ((b.x - a.x) * (y - a.y) - (x - a.x) * (b.y - a.y)) / det;
                let l0 = 1.0 - l1 - l2;
                let eps = -1e-9;
                if l0 < eps || l1 < eps || l2 < eps {
                    continue;
                }
                let z = l0 * a.z + l1 * b.z + l2 * c.z;
                let k = grid.idx(i, j);
                if z > top.v[k] {
                    top.v[k] = z;
                }
                if z < bottom.v[k] {
                    bottom.v[k] = z;
                }
            }
        }
    }
    (top, bottom)
}

/// Exact drop-cutter height of a flat end mill of radius `r` over a
/// triangle set: the lowest tip height at (x, y) that touches no triangle.
/// A linear function's maximum over triangle ∩ disk lies at a triangle
/// corner inside the disk, an edge–circle crossing, or the rim point in the
/// plane's steepest-ascent direction (the vertex, edge and facet tests of
/// drop-cutter, e.g. OpenCAMLib's `CylCutter`).
pub(crate) struct DropCutter {
    triangles: Vec<[Point3; 3]>,
    /// First bin (i, j) each triangle's box covers: a query visiting
    /// several bins tests a triangle only in the first of them it shares
    /// with the triangle, so no triangle is tested twice.
    first_bin: Vec<(usize, usize)>,
    /// Per triangle: xy box and highest z, for cheap rejection.
    boxes: Vec<[f64; 5]>,
    /// Triangle indices per bin, highest first: a query stops reading a bin
    /// at the first triangle that cannot lift the cutter higher.
    bins: Vec<Vec<u32>>,
    bx0: f64,
    by0: f64,
    bin: f64,
    bnx: usize,
    bny: usize,
    pub radius: f64,
}

impl DropCutter {
    pub fn new(triangles: Vec<[Point3; 3]>, radius: f64) -> DropCutter {
        let bin = (2.0 * radius).max(1.0);
        let mut xmin = f64::INFINITY;
        let mut ymin = f64::INFINITY;
        let mut xmax = f64::NEG_INFINITY;
        let mut ymax = f64::NEG_INFINITY;
        for t in &triangles {
            for p in t {
                xmin = xmin.min(p.x);
                xmax = xmax.max(p.x);
                ymin = ymin.min(p.y);
                ymax = ymax.max(p.y);
            }
        }
        if triangles.is_empty() {
            return DropCutter {
                triangles,
                first_bin: Vec::new(),
                boxes: Vec::new(),
                bins: Vec::new(),
                bx0: 0.0,
                by0: 0.0,
                bin,
                bnx: 0,
                bny: 0,
                radius,
            };
        }
        let bnx = (((xmax - xmin) / bin).floor() as usize + 1).min(4096);
        let bny = (((ymax - ymin) / bin).floor() as usize + 1).min(4096);
        let bin = bin
            .max((xmax - xmin) / bnx as f64)
            .max((ymax - ymin) / bny as f64)
            + 1e-9;
        let mut bins = vec![Vec::new(); bnx * bny];
        let mut first_bin = Vec::with_capacity(triangles.len());
        let boxes: Vec<[f64; 5]> = triangles
            .iter()
            .map(|t| {
                [
                    t[0].x.min(t[1].x).min(t[2].x),
                    t[0].y.min(t[1].y).min(t[2].y),
                    t[0].x.max(t[1].x).max(t[2].x),
                    t[0].y.max(t[1].y).max(t[2].y),
                    t[0].z.max(t[1].z).max(t[2].z),
                ]
            })
            .collect();
        for (k, t) in triangles.iter().enumerate() {
            let (tx0, tx1) = (
                t[0].x.min(t[1].x).min(t[2].x),
                t[0].x.max(t[1].x).max(t[2].x),
            );
            let (ty0, ty1) = (
                t[0].y.min(t[1].y).min(t[2].y),
                t[0].y.max(t[1].y).max(t[2].y),
            );
            let i0 = (((tx0 - xmin) / bin) as usize).min(bnx - 1);
            let i1 = (((tx1 - xmin) / bin) as usize).min(bnx - 1);
            let j0 = (((ty0 - ymin) / bin) as usize).min(bny - 1);
            let j1 = (((ty1 - ymin) / bin) as usize).min(bny - 1);
            first_bin.push((i0, j0));
            for j in j0..=j1 {
                for i in i0..=i1 {
                    bins[j * bnx + i].push(k as u32);
                }
            }
        }
        for list in &mut bins {
            list.sort_by(|&a, &b| boxes[b as usize][4].total_cmp(&boxes[a as usize][4]));
        }
        DropCutter {
            triangles,
            first_bin,
            boxes,
            bins,
            bx0: xmin,
            by0: ymin,
            bin,
            bnx,
            bny,
            radius,
        }
    }

    /// Lowest safe tip z at (x, y); `-inf` where the disk touches nothing.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let r = self.radius;
        let mut best = f64::NEG_INFINITY;
        if self.bnx == 0 {
            return best;
        }
        let fi0 = ((x - r - self.bx0) / self.bin).floor();
        let fi1 = ((x + r - self.bx0) / self.bin).floor();
        let fj0 = ((y - r - self.by0) / self.bin).floor();
        let fj1 = ((y + r - self.by0) / self.bin).floor();
        if fi1 < 0.0 || fj1 < 0.0 || fi0 >= self.bnx as f64 || fj0 >= self.bny as f64 {
            return best;
        }
        let i0 = fi0.max(0.0) as usize;
        let j0 = fj0.max(0.0) as usize;
        let i1 = (fi1 as usize).min(self.bnx - 1);
        let j1 = (fj1 as usize).min(self.bny - 1);
        for j in j0..=j1 {
            for i in i0..=i1 {
                for &k in &self.bins[j * self.bnx + i] {
                    let bx = &self.boxes[k as usize];
                    if bx[4] <= best {
                        break; // sorted: nothing further in this bin is higher
                    }
                    if bx[0] > x + r || bx[2] < x - r || bx[1] > y + r || bx[3] < y - r {
                        continue;
                    }
                    let (ti, tj) = self.first_bin[k as usize];
                    if (ti.max(i0), tj.max(j0)) != (i, j) {
                        continue;
                    }
                    let z = disk_max_on_triangle(&self.triangles[k as usize], x, y, r);
                    if z > best {
                        best = z;
                    }
                }
            }
        }
        best
    }
}

/// Largest z of the triangle over the disk of radius r about (x, y).
fn disk_max_on_triangle(t: &[Point3; 3], x: f64, y: f64, r: f64) -> f64 {
    let r2 = r * r;
    let mut best = f64::NEG_INFINITY;
    // Vertex test.
    for p in t {
        if (p.x - x).powi(2) + (p.y - y).powi(2) <= r2 && p.z > best {
            best = p.z;
        }
    }
    // Edge test: crossings of each edge with the circle.
    for e in 0..3 {
        let (p, q) = (t[e], t[(e + 1) % 3]);
        let (dx, dy) = (q.x - p.x, q.y - p.y);
        let a = dx * dx + dy * dy;
        if a < 1e-18 {
            continue;
        }
        let (fx, fy) = (p.x - x, p.y - y);
        let b = 2.0 * (dx * fx + dy * fy);
        let c = fx * fx + fy * fy - r2;
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 {
            continue;
        }
        let s = disc.sqrt();
        for tt in [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)] {
            if (0.0..=1.0).contains(&tt) {
                let z = p.z + (q.z - p.z) * tt;
                if z > best {
                    best = z;
                }
            }
        }
    }
    // Facet test: the centre (a level facet) and the steepest-ascent rim point.
    let [a, b, c] = *t;
    let det = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
    if det.abs() < 1e-12 {
        return best;
    }
    let bary = |px: f64, py: f64| {
        let l1 = ((px - a.x) * (c.y - a.y) - (c.x - a.x) * (py - a.y)) / det;
        let l2 = ((b.x - a.x) * (py - a.y) - (px - a.x) * (b.y - a.y)) / det;
        (1.0 - l1 - l2, l1, l2)
    };
    // z = a.z + gx (x - a.x) + gy (y - a.y) on the plane.
    let n = (b - a).cross(&(c - a));
    let (gx, gy) = (-n.x / n.z, -n.y / n.z);
    let g = gx.hypot(gy);
    let (px, py) = if g > 1e-12 {
        (x + r * gx / g, y + r * gy / g)
    } else {
        (x, y)
    };
    let (l0, l1, l2) = bary(px, py);
    if l0 >= -1e-12 && l1 >= -1e-12 && l2 >= -1e-12 {
        let z = l0 * a.z + l1 * b.z + l2 * c.z;
        if z > best {
            best = z;
        }
    }
    best
}

/// Exact Euclidean distance (in mm) from each sample to the nearest sample
/// where `inside` is false (0 on those), by Felzenszwalb & Huttenlocher's
/// separable lower-envelope transform ("Distance Transforms of Sampled
/// Functions", 2012).
pub(crate) fn distance_to_outside(grid: &Grid, inside: &[bool]) -> Grid {
    // Far below f64's precision limit for squared sample distances.
    let big = 1e12;
    let mut f: Vec<f64> = inside.iter().map(|&b| if b { big } else { 0.0 }).collect();
    let (nx, ny) = (grid.nx, grid.ny);
    let mut col = vec![0.0; ny];
    for i in 0..nx {
        for j in 0..ny {
            col[j] = f[j * nx + i];
        }
        let d = edt_1d(&col);
        for j in 0..ny {
            f[j * nx + i] = d[j];
        }
    }
    for j in 0..ny {
        let d = edt_1d(&f[j * nx..(j + 1) * nx]);
        f[j * nx..(j + 1) * nx].copy_from_slice(&d);
    }
    let mut out = grid.like(0.0);
    for (o, v) in out.v.iter_mut().zip(f) {
        *o = v.sqrt() * grid.cell;
    }
    out
}

/// Same, distance to the nearest sample where `inside` is true.
pub(crate) fn distance_to_set(grid: &Grid, set: &[bool]) -> Grid {
    let outside: Vec<bool> = set.iter().map(|&b| !b).collect();
    distance_to_outside(grid, &outside)
}

fn edt_1d(f: &[f64]) -> Vec<f64> {
    let n = f.len();
    let mut d = vec![0.0; n];
    if n == 0 {
        return d;
    }
    let mut v = vec![0usize; n];
    let mut z = vec![0.0f64; n + 1];
    let mut k = 0usize;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let sq = |i: usize| (i * i) as f64;
    for q in 1..n {
        let mut s;
        loop {
            let p = v[k];
            s = ((f[q] + sq(q)) - (f[p] + sq(p))) / (2.0 * (q as f64 - p as f64));
            // z[0] is -inf, so k never goes below 0.
            if s <= z[k] {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, slot) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        *slot = (q as f64 - p as f64).powi(2) + f[p];
    }
    d
}

/// Closed iso-lines `field = 0` of a sampled field (marching squares,
/// linear interpolation on cell edges), each walked with the region
/// `field < 0` on its left: counter-clockwise around a pocket seen from +z,
/// so a cutter following it has the wall on its right (climb milling with
/// an M3 spindle). Samples off the grid count as outside (`field > 0`).
pub(crate) fn contours(grid: &Grid, field: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let (nx, ny) = (grid.nx as isize, grid.ny as isize);
    // Pad by one sample so every loop closes.
    let val = |i: isize, j: isize| -> f64 {
        if i < 0 || j < 0 || i >= nx || j >= ny {
            1.0
        } else {
            let v = field[(j * nx + i) as usize];
            if v == 0.0 {
                1e-12
            } else {
                v
            }
        }
    };
    // Edge ids: horizontal edge (i,j)-(i+1,j) = 2*key, vertical (i,j)-(i,j+1) = 2*key+1.
    let w = nx + 2;
    let key = |i: isize, j: isize, vertical: bool| -> i64 {
        (((j + 1) * w + (i + 1)) * 2 + isize::from(vertical)) as i64
    };
    let point = |i: isize, j: isize, vertical: bool| -> (f64, f64) {
        let (a, b) = if vertical {
            (val(i, j), val(i, j + 1))
        } else {
            (val(i, j), val(i + 1, j))
        };
        let t = a / (a - b);
        let (x, y) = (
            grid.x0 + i as f64 * grid.cell,
            grid.y0 + j as f64 * grid.cell,
        );
        if vertical {
            (x, y + t * grid.cell)
        } else {
            (x + t * grid.cell, y)
        }
    };
    // next[from_edge] = to_edge, walking with inside on the left.
    let mut next: std::collections::HashMap<i64, i64> = std::collections::HashMap::new();
    for j in -1..ny {
        for i in -1..nx {
            // Corners counter-clockwise: 0 (i,j) 1 (i+1,j) 2 (i+1,j+1) 3 (i,j+1).
            let c = [
                val(i, j) < 0.0,
                val(i + 1, j) < 0.0,
                val(i + 1, j + 1) < 0.0,
                val(i, j + 1) < 0.0,
            ];
            // Edges counter-clockwise: 0 bottom, 1 right, 2 top, 3 left.
            let e = [
                key(i, j, false),
                key(i + 1, j, true),
                key(i, j + 1, false),
                key(i, j, true),
            ];
            let crossing = |k: usize| c[k] != c[(k + 1) % 4];
            let crossed: Vec<usize> = (0..4).filter(|&k| crossing(k)).collect();
            if crossed.is_empty() {
                continue;
            }
            // Along edge k (corner k -> k+1, ccw) the walk enters the cell
            // where corner k is inside and leaves where corner k+1 is.
            let mut enters = Vec::new();
            let mut exits = Vec::new();
            for &k in &crossed {
                if c[(k + 1) % 4] {
                    exits.push(k);
                } else {
                    enters.push(k);
                }
            }
            if crossed.len() == 2 {
                next.insert(e[enters[0]], e[exits[0]]);
            } else {
                // Saddle: decide by the centre value.
                let centre = (val(i, j) + val(i + 1, j) + val(i + 1, j + 1) + val(i, j + 1)) / 4.0;
                let centre_inside = centre < 0.0;
                for &k in &enters {
                    // Inside centre: the outside corners are cut off, so the
                    // walk turns to the next edge ccw; else to the previous.
                    let candidates: Vec<usize> = if centre_inside {
                        vec![(k + 1) % 4, (k + 3) % 4]
                    } else {
                        vec![(k + 3) % 4, (k + 1) % 4]
                    };
                    let out = candidates
                        .into_iter()
                        .find(|x| exits.contains(x))
                        .unwrap_or(exits[0]);
                    next.insert(e[k], e[out]);
                }
            }
        }
    }
    let decode = |k: i64| -> (isize, isize, bool) {
        let vertical = k % 2 == 1;
        let rest = (k / 2) as isize;
        let (j, i) = (rest / w - 1, rest % w - 1);
        (i, j, vertical)
    };
    let mut loops = Vec::new();
    let mut keys: Vec<i64> = next.keys().copied().collect();
    keys.sort_unstable();
    for start in keys {
        if !next.contains_key(&start) {
            continue;
        }
        let mut ring = Vec::new();
        let mut at = start;
        while let Some(to) = next.remove(&at) {
            let (i, j, v) = decode(at);
            ring.push(point(i, j, v));
            at = to;
            if at == start {
                break;
            }
        }
        if ring.len() >= 3 {
            loops.push(ring);
        }
    }
    loops
}

/// Signed area of a closed polyline (positive counter-clockwise).
#[cfg(test)]
pub(crate) fn signed_area(ring: &[(f64, f64)]) -> f64 {
    let n = ring.len();
    (0..n)
        .map(|k| {
            let (a, b) = (ring[k], ring[(k + 1) % n]);
            a.0 * b.1 - b.0 * a.1
        })
        .sum::<f64>()
        / 2.0
}

/// Intervals `[x_start, x_end]` along row `j` where `field < 0`, with the
/// ends interpolated between samples.
pub(crate) fn row_segments(grid: &Grid, field: &[f64], j: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let nx = grid.nx;
    let row = &field[j * nx..(j + 1) * nx];
    let x = |i: usize| grid.x0 + i as f64 * grid.cell;
    let mut start: Option<f64> = None;
    for i in 0..nx {
        let inside = row[i] < 0.0;
        match (inside, start) {
            (true, None) => {
                start = Some(if i == 0 {
                    x(0)
                } else {
                    let (a, b) = (row[i - 1], row[i]);
                    x(i - 1) + a / (a - b) * grid.cell
                });
            }
            (false, Some(s)) => {
                let (a, b) = (row[i - 1], row[i]);
                out.push((s, x(i - 1) + a / (a - b) * grid.cell));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, x(nx - 1)));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contour_of_a_disk_is_ccw_and_round() {
        let g = Grid::new(-5.0, -5.0, 0.1, 101, 101, 0.0);
        let field: Vec<f64> = (0..g.ny)
            .flat_map(|j| (0..g.nx).map(move |i| (i, j)))
            .map(|(i, j)| {
                let (x, y) = g.xy(i, j);
                x.hypot(y) - 3.0
            })
            .collect();
        let loops = contours(&g, &field);
        assert_eq!(loops.len(), 1);
        assert!(signed_area(&loops[0]) > 0.0);
        assert!((signed_area(&loops[0]) - std::f64::consts::PI * 9.0).abs() < 0.05);
        for p in &loops[0] {
            assert!((p.0.hypot(p.1) - 3.0).abs() < 0.01);
        }
    }

    #[test]
    fn edt_and_disk_filter_measure_distance() {
        let g = Grid::new(0.0, 0.0, 0.5, 21, 21, 0.0);
        let mut set = vec![false; g.v.len()];
        set[g.idx(10, 10)] = true;
        let d = distance_to_set(&g, &set);
        assert!((d.at(13, 14) - 2.5).abs() < 1e-9);
        let mut h = g.like(0.0);
        h.v[g.idx(10, 10)] = 1.0;
        let m = h.max_filter_disk(1.6);
        assert_eq!(m.at(13, 10), 1.0);
        assert_eq!(m.at(13, 12), 0.0, "1.80 mm is outside the 1.6 mm disk");
        assert_eq!(m.at(12, 12), 1.0, "1.41 mm is inside");
        assert_eq!(m.at(11, 12), 1.0);
    }

    #[test]
    fn drop_cutter_rides_on_a_slope_by_its_rim() {
        // Plane z = 0.5 x, large triangle.
        let t = [
            Point3::new(-50.0, -50.0, -25.0),
            Point3::new(50.0, -50.0, 25.0),
            Point3::new(0.0, 50.0, 0.0),
        ];
        let dc = DropCutter::new(vec![t], 2.0);
        assert!((dc.height(0.0, 0.0) - 1.0).abs() < 1e-9);
        assert_eq!(dc.height(200.0, 0.0), f64::NEG_INFINITY);
    }
}
