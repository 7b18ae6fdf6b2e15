//! The simulated stock: the material of the part on the table as the
//! programs really leave it.
//!
//! A dexel model (van Hook, SIGGRAPH 1986): a grid of vertical lines
//! ("dexels") every `cell_mm` in x and y of the stock's frame, each holding
//! the sorted, disjoint z-intervals where there is material. Cutting
//! subtracts, per line, the one interval where a move's swept cutter meets it
//! (see [`tool`]); a bead adds one. Accuracy is exact along z and `cell_mm`
//! across, so a 0.1 mm grid meets the ≤ 0.1 mm bar.
//!
//! Why dexels and not voxels, measured on a 100 × 100 × 60 mm block at
//! 0.1 mm (test `dexel_memory_and_speed_on_a_100_mm_block`, debug build on
//! a loaded 2-core box): 1041 × 1041 dexels with one interval each take
//! 58 MB and build in 0.5 s; a 10 000-move raster with a 6 mm cutter cuts
//! in 3.6 s (39 M closed-form dexel evaluations); a ray cast takes ~6 µs.
//! A dense voxel grid of the same box is 6.5 × 10⁸ cells (81 MB as bits,
//! 650 MB as bytes), and a move costs one test per voxel of its swept
//! volume instead of one per dexel: ~(depth / cell) times the work, and
//! its surface is a staircase in z as well as across.
//!
//! The stock's frame is the frame it was built in: F0 with the table at
//! home ("as clamped"), so a move made with the table at (a, b) enters here
//! through `home_from_machine(a, b)` and its tool axis is turned with it.
//!
//! Pure: no I/O, no clock.

mod tool;

use parry3d_f64::query::gjk::VoronoiSimplex;
use rayon::prelude::*;

use crate::math::{Aabb, Point3, Vector3};
use crate::mesh::TriMesh;

pub use tool::{Bead, Cutter};
use tool::{Shape, Sweep};

/// Why a stock could not be built or changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StockError {
    /// The mesh is not a closed, outward-oriented solid.
    #[error("the stock mesh is not a closed solid ({reason}); repair the mesh (close holes, orient faces outwards) before simulating on it")]
    NotASolid { reason: String },
    /// A resolution or margin out of range.
    #[error("stock {name} = {value}: expected {expected}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// The grid would be too big for memory.
    #[error("a stock of {columns} dexels ({nx} × {ny}) is more than the {limit} allowed; use a coarser stock cell or a smaller part")]
    TooLarge {
        columns: usize,
        nx: usize,
        ny: usize,
        limit: usize,
    },
    /// A cutter or bead that cannot exist.
    #[error("tool {name} = {value}: expected {expected}; fix the tool table in config.toml")]
    InvalidTool {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// A move with a non-finite coordinate or a zero tool axis.
    #[error("move {index} has a non-finite coordinate or a zero tool axis; the program or the controller position is broken")]
    InvalidMove { index: usize },
    /// An arc whose end is not on its circle.
    #[error("arc move {index}: start radius {r_start:.4} mm and end radius {r_end:.4} mm differ; the arc centre is wrong")]
    InvalidArc {
        index: usize,
        r_start: f64,
        r_end: f64,
    },
}

/// Most dexels a stock may hold (about 2.5 GB of columns at worst).
const MAX_COLUMNS: usize = 100_000_000;

/// How the stock is sampled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StockConfig {
    /// Dexel spacing in x and y, mm (≤ 0.1 for the re-scan bars).
    pub cell_mm: f64,
    /// The grid reaches this far beyond the part's box, for beads laid
    /// past its outline, mm.
    pub margin_mm: f64,
}

impl Default for StockConfig {
    fn default() -> Self {
        StockConfig {
            cell_mm: 0.1,
            margin_mm: 5.0,
        }
    }
}

/// One move of a tool's programmed point (tool tip or torch tip) in the
/// stock's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolMove {
    pub from: Point3,
    pub to: Point3,
    /// A circular or helical arc about `centre`, counter-clockwise about
    /// `normal` (right hand), from `from` to `to`; `to == from` in the
    /// arc's plane is a full turn. `None`: a straight move.
    pub arc: Option<ArcCentre>,
    /// From the tool tip towards the spindle (or torch body), stock frame.
    pub tool_axis: Vector3,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArcCentre {
    pub centre: Point3,
    pub normal: Vector3,
}

impl ToolMove {
    /// A straight move with the tool along +z.
    pub fn line(from: Point3, to: Point3) -> ToolMove {
        ToolMove {
            from,
            to,
            arc: None,
            tool_axis: Vector3::z(),
        }
    }

    /// An arc counter-clockwise about `normal` (G3 in the XY plane is
    /// `normal = +z`, G2 is `−z`), the tool along +z.
    pub fn arc(from: Point3, to: Point3, centre: Point3, normal: Vector3) -> ToolMove {
        ToolMove {
            from,
            to,
            arc: Some(ArcCentre { centre, normal }),
            tool_axis: Vector3::z(),
        }
    }

    pub fn with_axis(self, tool_axis: Vector3) -> ToolMove {
        ToolMove { tool_axis, ..self }
    }

    /// This move, given in the frame `source`, in the stock's frame: for a
    /// move the machine made with the table at (a, b), `stock_from_source`
    /// is `table.posed_from_home(a, b).inverse()` (the stock turns with the
    /// table, the spindle does not).
    pub fn transformed(self, stock_from_source: &crate::math::Isometry3) -> ToolMove {
        ToolMove {
            from: stock_from_source * self.from,
            to: stock_from_source * self.to,
            arc: self.arc.map(|a| ArcCentre {
                centre: stock_from_source * a.centre,
                normal: stock_from_source * a.normal,
            }),
            tool_axis: stock_from_source * self.tool_axis,
        }
    }
}

/// What a batch of moves did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ApplyStats {
    /// Straight pieces after arcs were cut into chords.
    pub segments: usize,
    /// Dexel evaluations made.
    pub column_tests: u64,
    /// Dexels whose material changed (counted once per segment).
    pub columns_changed: u64,
}

/// A dexel's material: sorted, disjoint [z0, z1] intervals (f32 keeps a
/// column small; at 300 mm it resolves 3·10⁻⁵ mm).
type Column = Vec<[f32; 2]>;

/// The material model (see the module docs).
#[derive(Clone)]
pub struct Stock {
    /// Centre of dexel (0, 0).
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    columns: Vec<Column>,
    /// Every interval lies in [z_min, z_max] (kept conservatively).
    z_min: f64,
    z_max: f64,
}

/// A summary: a million dexels do not belong in a log line.
impl std::fmt::Debug for Stock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stock")
            .field("cell_mm", &self.cell)
            .field("dexels", &(self.nx, self.ny))
            .field("bounds", &self.bounds())
            .finish_non_exhaustive()
    }
}

#[derive(Clone, Copy)]
enum Op {
    Remove,
    Add,
}

struct Piece {
    sweep: Sweep,
    op: Op,
    lo: Point3,
    hi: Point3,
}

impl Stock {
    /// The material inside a closed, outward-oriented mesh (stock frame =
    /// the mesh's frame), sampled along each dexel by the mesh's crossings.
    pub fn from_mesh(mesh: &TriMesh, config: &StockConfig) -> Result<Stock, StockError> {
        let topo = mesh.topology();
        if !topo.is_watertight() || !mesh.max_index_ok() {
            return Err(StockError::NotASolid {
                reason: format!("{topo:?}"),
            });
        }
        let volume = mesh.signed_volume();
        if volume.is_nan() || volume <= 0.0 {
            return Err(StockError::NotASolid {
                reason: format!("enclosed volume {volume} mm³ (inward-facing triangles?)"),
            });
        }
        let bb = mesh.bounding_box().ok_or_else(|| StockError::NotASolid {
            reason: "no vertices".to_owned(),
        })?;
        let mut stock = Stock::empty(bb, config)?;
        let (x0, y0, cell, nx) = (stock.x0, stock.y0, stock.cell, stock.nx);
        // Each row of dexels takes the triangles whose y-range covers it.
        let tris: Vec<[Point3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.corners(t)).collect();
        let mut rows: Vec<Vec<u32>> = vec![Vec::new(); stock.ny];
        for (t, c) in tris.iter().enumerate() {
            let lo = c[0].y.min(c[1].y).min(c[2].y);
            let hi = c[0].y.max(c[1].y).max(c[2].y);
            let j0 = ((lo - y0) / cell).ceil().max(0.0) as usize;
            let j1 = ((hi - y0) / cell).floor();
            if j1 < 0.0 {
                continue;
            }
            for row in rows
                .iter_mut()
                .take((j1 as usize).min(stock.ny - 1) + 1)
                .skip(j0)
            {
                row.push(t as u32);
            }
        }
        stock
            .columns
            .par_chunks_mut(nx)
            .zip(rows.par_iter())
            .enumerate()
            .for_each(|(j, (row, tri_ids))| {
                let y = y0 + j as f64 * cell;
                let mut crossings: Vec<Vec<(f64, i32)>> = vec![Vec::new(); nx];
                for &t in tri_ids {
                    let c = &tris[t as usize];
                    rasterise_row(c, y, x0, cell, nx, &mut crossings);
                }
                for (col, mut xs) in row.iter_mut().zip(crossings) {
                    if xs.is_empty() {
                        continue;
                    }
                    xs.sort_by(|a, b| a.0.total_cmp(&b.0));
                    // Upwards along the dexel, a downward-facing triangle
                    // enters the solid (+1) and an upward-facing one leaves.
                    let mut winding = 0;
                    let mut start = 0.0;
                    for (z, w) in xs {
                        let before = winding;
                        winding += w;
                        if before <= 0 && winding > 0 {
                            start = z;
                        } else if before > 0 && winding <= 0 && z > start {
                            col.push([start as f32, z as f32]);
                        }
                    }
                }
            });
        Ok(stock)
    }

    /// An empty grid over `bb` grown by the margin.
    fn empty(bb: Aabb, config: &StockConfig) -> Result<Stock, StockError> {
        if !(config.cell_mm.is_finite() && config.cell_mm >= 0.005 && config.cell_mm <= 5.0) {
            return Err(StockError::InvalidParameter {
                name: "cell_mm",
                value: config.cell_mm,
                expected: "a dexel spacing of 0.005–5 mm (0.1 for the re-scan bars)",
            });
        }
        if !(config.margin_mm.is_finite() && config.margin_mm >= 0.0) {
            return Err(StockError::InvalidParameter {
                name: "margin_mm",
                value: config.margin_mm,
                expected: "a margin ≥ 0 mm",
            });
        }
        if !bb
            .min
            .coords
            .iter()
            .chain(bb.max.coords.iter())
            .all(|v| v.is_finite())
        {
            return Err(StockError::NotASolid {
                reason: "non-finite vertex coordinates".to_owned(),
            });
        }
        let cell = config.cell_mm;
        let m = config.margin_mm;
        let nx = ((bb.max.x - bb.min.x + 2.0 * m) / cell).ceil() as usize + 1;
        let ny = ((bb.max.y - bb.min.y + 2.0 * m) / cell).ceil() as usize + 1;
        let columns = nx.saturating_mul(ny);
        if columns > MAX_COLUMNS {
            return Err(StockError::TooLarge {
                columns,
                nx,
                ny,
                limit: MAX_COLUMNS,
            });
        }
        Ok(Stock {
            x0: bb.min.x - m,
            y0: bb.min.y - m,
            cell,
            nx,
            ny,
            columns: vec![Vec::new(); columns],
            z_min: bb.min.z,
            z_max: bb.max.z,
        })
    }

    pub fn cell_mm(&self) -> f64 {
        self.cell
    }

    /// Dexels in x and y.
    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// The box the grid covers (x, y) and the material's z bounds.
    pub fn bounds(&self) -> Aabb {
        let h = self.cell / 2.0;
        Aabb {
            min: Point3::new(self.x0 - h, self.y0 - h, self.z_min),
            max: Point3::new(
                self.x0 + (self.nx as f64 - 0.5) * self.cell,
                self.y0 + (self.ny as f64 - 0.5) * self.cell,
                self.z_max,
            ),
        }
    }

    /// The material volume, mm³ (each dexel stands for a cell² prism).
    pub fn volume_mm3(&self) -> f64 {
        let len: f64 = self
            .columns
            .par_iter()
            .map(|c| c.iter().map(|s| (s[1] - s[0]) as f64).sum::<f64>())
            .sum();
        len * self.cell * self.cell
    }

    /// Bytes held by the grid and its intervals.
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of::<Stock>()
            + self.columns.capacity() * std::mem::size_of::<Column>()
            + self
                .columns
                .iter()
                .map(|c| c.capacity() * std::mem::size_of::<[f32; 2]>())
                .sum::<usize>()
    }

    /// The dexel nearest to (x, y), if inside the grid.
    fn index(&self, x: f64, y: f64) -> Option<usize> {
        let i = ((x - self.x0) / self.cell).round();
        let j = ((y - self.y0) / self.cell).round();
        if i < 0.0 || j < 0.0 || i >= self.nx as f64 || j >= self.ny as f64 {
            return None;
        }
        Some(j as usize * self.nx + i as usize)
    }

    /// The material intervals of the dexel nearest to (x, y), mm.
    pub fn column_at(&self, x: f64, y: f64) -> Vec<(f64, f64)> {
        self.index(x, y)
            .map(|k| {
                self.columns[k]
                    .iter()
                    .map(|s| (s[0] as f64, s[1] as f64))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Whether `p` is in material (the dexel prism model).
    pub fn contains(&self, p: &Point3) -> bool {
        let Some(k) = self.index(p.x, p.y) else {
            return false;
        };
        let z = p.z as f32;
        self.columns[k].iter().any(|s| s[0] <= z && z <= s[1])
    }

    /// Removes the volume `cutter` sweeps along `moves` (in order; the
    /// holder is ignored).
    pub fn cut(&mut self, cutter: &Cutter, moves: &[ToolMove]) -> Result<ApplyStats, StockError> {
        cutter.validate()?;
        let shape = cutter.shape();
        self.apply(moves, shape, Op::Remove)
    }

    /// Adds the beads the torch lays along `moves` (the arc-on moves).
    pub fn deposit(&mut self, bead: &Bead, moves: &[ToolMove]) -> Result<ApplyStats, StockError> {
        bead.validate()?;
        self.apply(moves, bead.shape(), Op::Add)
    }

    fn apply(
        &mut self,
        moves: &[ToolMove],
        shape: Shape,
        op: Op,
    ) -> Result<ApplyStats, StockError> {
        let chord = self.cell / 10.0;
        let mut pieces: Vec<Piece> = Vec::with_capacity(moves.len());
        for (index, m) in moves.iter().enumerate() {
            let finite = m
                .from
                .coords
                .iter()
                .chain(m.to.coords.iter())
                .chain(m.tool_axis.iter())
                .all(|v| v.is_finite());
            let axis = m.tool_axis.try_normalize(1e-12);
            let (true, Some(axis)) = (finite, axis) else {
                return Err(StockError::InvalidMove { index });
            };
            let mut push = |a: Point3, b: Point3| {
                let sweep = Sweep::new(a, b, axis, shape);
                let (lo, hi) = sweep.bounds();
                pieces.push(Piece { sweep, op, lo, hi });
            };
            match m.arc {
                None => push(m.from, m.to),
                Some(arc) => {
                    let points = arc_points(index, m, &arc, chord)?;
                    for w in points.windows(2) {
                        push(w[0], w[1]);
                    }
                }
            }
        }
        for p in &pieces {
            if let Op::Add = p.op {
                self.z_min = self.z_min.min(p.lo.z);
                self.z_max = self.z_max.max(p.hi.z);
            }
        }
        let (x0, y0, cell, nx, ny) = (self.x0, self.y0, self.cell, self.nx, self.ny);
        // Rows are independent: bands of rows run in parallel, each taking
        // the pieces in program order (adding and removing do not commute).
        const BAND: usize = 8;
        let counts: Vec<(u64, u64)> = self
            .columns
            .par_chunks_mut(nx * BAND)
            .enumerate()
            .map(|(band, cols)| {
                let j_first = band * BAND;
                let j_last = (j_first + BAND).min(ny) - 1;
                let mut simplex = VoronoiSimplex::new();
                let (mut tests, mut changed) = (0u64, 0u64);
                for p in &pieces {
                    let ja = ((p.lo.y - y0) / cell).ceil().max(j_first as f64);
                    let jb = ((p.hi.y - y0) / cell).floor().min(j_last as f64);
                    let ia = ((p.lo.x - x0) / cell).ceil().max(0.0);
                    let ib = ((p.hi.x - x0) / cell).floor().min(nx as f64 - 1.0);
                    if ja > jb || ia > ib {
                        continue;
                    }
                    for j in ja as usize..=jb as usize {
                        let y = y0 + j as f64 * cell;
                        let row = &mut cols[(j - j_first) * nx..(j - j_first + 1) * nx];
                        let (ia, ib) = (ia as usize, ib as usize);
                        for (i, col) in row.iter_mut().enumerate().take(ib + 1).skip(ia) {
                            tests += 1;
                            let x = x0 + i as f64 * cell;
                            let Some((z0, z1)) = p.sweep.column(x, y, &mut simplex) else {
                                continue;
                            };
                            let did = match p.op {
                                Op::Remove => subtract(col, z0 as f32, z1 as f32),
                                Op::Add => add(col, z0 as f32, z1 as f32),
                            };
                            changed += did as u64;
                        }
                    }
                }
                (tests, changed)
            })
            .collect();
        Ok(ApplyStats {
            segments: pieces.len(),
            column_tests: counts.iter().map(|c| c.0).sum(),
            columns_changed: counts.iter().map(|c| c.1).sum(),
        })
    }

    /// The first material surface along `origin + t dir` for
    /// 0 ≤ t ≤ `max_t` (`dir` normalised here): the distance and the
    /// outward unit normal there. A ray starting inside material hits at
    /// t = 0.
    ///
    /// The ray walks the dexel cells it crosses in order (Amanatides and
    /// Woo, "A fast voxel traversal algorithm", Eurographics 1987) and meets
    /// each cell's prisms exactly; the normal is the direction away from the
    /// material's centroid in a ball of three cells around the hit, which
    /// follows slopes and walls instead of the cells' staircase.
    pub fn cast_ray(&self, origin: &Point3, dir: &Vector3, max_t: f64) -> Option<(f64, Vector3)> {
        let d = dir.try_normalize(1e-300)?;
        if !origin.coords.iter().chain(d.iter()).all(|v| v.is_finite())
            || max_t.is_nan()
            || max_t < 0.0
        {
            return None;
        }
        let b = self.bounds();
        // Clip to the grid's box.
        let (mut t0, mut t1) = (0.0f64, max_t);
        for k in 0..3 {
            let (lo, hi) = (b.min[k], b.max[k]);
            if d[k].abs() < 1e-300 {
                if origin[k] < lo || origin[k] > hi {
                    return None;
                }
            } else {
                let (mut ta, mut tb) = ((lo - origin[k]) / d[k], (hi - origin[k]) / d[k]);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                t0 = t0.max(ta);
                t1 = t1.min(tb);
            }
        }
        if t0 > t1 {
            return None;
        }
        let h = self.cell;
        let start = origin + d * t0;
        let cell_of = |v: f64, o: f64, n: usize| {
            (((v - o) / h + 0.5).floor().max(0.0) as usize).min(n - 1) as i64
        };
        let (mut i, mut j) = (
            cell_of(start.x, self.x0, self.nx),
            cell_of(start.y, self.y0, self.ny),
        );
        let step = |dk: f64| if dk > 0.0 { 1i64 } else { -1 };
        let (si, sj) = (step(d.x), step(d.y));
        // Cell c spans centre ± h/2; the next face the ray crosses in k.
        let next_face = |c: i64, o: f64, dk: f64, ok: f64| {
            if dk.abs() < 1e-300 {
                f64::INFINITY
            } else {
                let centre = o + c as f64 * h;
                let face = centre + 0.5 * h * dk.signum();
                (face - ok) / dk
            }
        };
        let mut tx = next_face(i, self.x0, d.x, origin.x);
        let mut ty = next_face(j, self.y0, d.y, origin.y);
        let dtx = if d.x.abs() < 1e-300 {
            f64::INFINITY
        } else {
            h / d.x.abs()
        };
        let dty = if d.y.abs() < 1e-300 {
            f64::INFINITY
        } else {
            h / d.y.abs()
        };
        let mut t_cell = t0;
        loop {
            let t_exit = tx.min(ty).min(t1);
            let col = &self.columns[j as usize * self.nx + i as usize];
            let mut best = f64::INFINITY;
            for s in col {
                let (z0, z1) = (s[0] as f64, s[1] as f64);
                let (ta, tb) = if d.z.abs() < 1e-300 {
                    if origin.z >= z0 && origin.z <= z1 {
                        (f64::NEG_INFINITY, f64::INFINITY)
                    } else {
                        continue;
                    }
                } else {
                    let (a, b) = ((z0 - origin.z) / d.z, (z1 - origin.z) / d.z);
                    (a.min(b), a.max(b))
                };
                let lo = ta.max(t_cell);
                if lo <= tb.min(t_exit) {
                    best = best.min(lo);
                }
            }
            if best.is_finite() {
                let p = origin + d * best;
                return Some((best, self.normal_at(&p, &d)));
            }
            if t_exit >= t1 {
                return None;
            }
            if tx < ty {
                i += si;
                t_cell = tx;
                tx += dtx;
                if i < 0 || i >= self.nx as i64 {
                    return None;
                }
            } else {
                j += sj;
                t_cell = ty;
                ty += dty;
                if j < 0 || j >= self.ny as i64 {
                    return None;
                }
            }
        }
    }

    /// Outward normal at a surface point: away from the material centroid
    /// of the nearby cells; along −`ray` where that is undefined.
    fn normal_at(&self, p: &Point3, ray: &Vector3) -> Vector3 {
        let h = self.cell;
        let mut sum = Vector3::zeros();
        const R: i32 = 3;
        for dj in -R..=R {
            for di in -R..=R {
                let r2 = di * di + dj * dj;
                if r2 > R * R {
                    continue;
                }
                let (x, y) = (p.x + di as f64 * h, p.y + dj as f64 * h);
                let Some(k) = self.index(x, y) else {
                    continue;
                };
                let col = &self.columns[k];
                if col.is_empty() {
                    continue;
                }
                for dk in -R..=R {
                    if r2 + dk * dk > R * R {
                        continue;
                    }
                    let z = (p.z + dk as f64 * h) as f32;
                    if col.iter().any(|s| s[0] <= z && z <= s[1]) {
                        sum += Vector3::new(di as f64, dj as f64, dk as f64);
                    }
                }
            }
        }
        (-sum).try_normalize(1e-9).unwrap_or(-ray)
    }
}

/// Adds the crossings of the vertical dexels of row `y` with a triangle:
/// (z, +1) where it faces down (entering the solid going up), (z, −1)
/// where it faces up. Edges are owned by one side only (the top-left rule
/// of rasterisers), so a dexel through a shared edge or vertex crosses once.
fn rasterise_row(
    c: &[Point3; 3],
    y: f64,
    x0: f64,
    cell: f64,
    nx: usize,
    out: &mut [Vec<(f64, i32)>],
) {
    let area2 = (c[1].x - c[0].x) * (c[2].y - c[0].y) - (c[2].x - c[0].x) * (c[1].y - c[0].y);
    if area2 == 0.0 || !area2.is_finite() {
        return;
    }
    // Counter-clockwise in xy for the inside tests; the orientation gives
    // the crossing's sign.
    let (a, b, cc, sign) = if area2 > 0.0 {
        (c[0], c[1], c[2], -1)
    } else {
        (c[0], c[2], c[1], 1)
    };
    let lo = a.x.min(b.x).min(cc.x);
    let hi = a.x.max(b.x).max(cc.x);
    let ia = ((lo - x0) / cell).ceil().max(0.0);
    let ib = ((hi - x0) / cell).floor().min(nx as f64 - 1.0);
    if ia > ib {
        return;
    }
    let area = area2.abs();
    let edge = |p: &Point3, q: &Point3, x: f64| (q.x - p.x) * (y - p.y) - (x - p.x) * (q.y - p.y);
    // An edge owns the points on it if it is a "top" edge (horizontal, the
    // triangle below) or a "left" edge (going down, counter-clockwise).
    let owns = |p: &Point3, q: &Point3| {
        let (dx, dy) = (q.x - p.x, q.y - p.y);
        (dy == 0.0 && dx < 0.0) || dy < 0.0
    };
    for (i, crossings) in out
        .iter_mut()
        .enumerate()
        .take(ib as usize + 1)
        .skip(ia as usize)
    {
        let x = x0 + i as f64 * cell;
        let w0 = edge(&b, &cc, x);
        let w1 = edge(&cc, &a, x);
        let w2 = edge(&a, &b, x);
        let inside = |w: f64, p: &Point3, q: &Point3| w > 0.0 || (w == 0.0 && owns(p, q));
        if inside(w0, &b, &cc) && inside(w1, &cc, &a) && inside(w2, &a, &b) {
            let z = (w0 * a.z + w1 * b.z + w2 * cc.z) / area;
            crossings.push((z, sign));
        }
    }
}

/// Points along an arc, chords within `chord_mm` of the circle.
fn arc_points(
    index: usize,
    m: &ToolMove,
    arc: &ArcCentre,
    chord_mm: f64,
) -> Result<Vec<Point3>, StockError> {
    let n = arc
        .normal
        .try_normalize(1e-12)
        .filter(|n| n.iter().all(|v| v.is_finite()))
        .ok_or(StockError::InvalidMove { index })?;
    if !arc.centre.coords.iter().all(|v| v.is_finite()) {
        return Err(StockError::InvalidMove { index });
    }
    let rel = |p: &Point3| {
        let v = p - arc.centre;
        v - n * v.dot(&n)
    };
    let (u0, u1) = (rel(&m.from), rel(&m.to));
    let (r0, r1) = (u0.norm(), u1.norm());
    if (r0 - r1).abs() > 1e-3 + 1e-4 * r0.max(r1) {
        return Err(StockError::InvalidArc {
            index,
            r_start: r0,
            r_end: r1,
        });
    }
    if r0 < 1e-9 {
        return Ok(vec![m.from, m.to]);
    }
    let e0 = u0 / r0;
    let e1 = n.cross(&e0);
    let mut sweep = (u1.dot(&e1)).atan2(u1.dot(&e0));
    if sweep <= 1e-12 {
        sweep += std::f64::consts::TAU;
    }
    let rise = (m.to - m.from).dot(&n);
    let height0 = (m.from - arc.centre).dot(&n);
    let step = 2.0 * (1.0 - (chord_mm / r0).min(1.0)).acos();
    let k = ((sweep / step.max(1e-6)).ceil() as usize).clamp(1, 1_000_000);
    Ok((0..=k)
        .map(|s| {
            let f = s as f64 / k as f64;
            if s == k {
                return m.to;
            }
            let a = sweep * f;
            let r = r0 + (r1 - r0) * f;
            let radial = (e0 * a.cos() + e1 * a.sin()) * r;
            let along = height0 + rise * f;
            arc.centre + radial + n * along
        })
        .collect())
}

/// Removes [a, b] from a column; whether anything changed.
fn subtract(col: &mut Column, a: f32, b: f32) -> bool {
    if !col.iter().any(|s| s[0] < b && s[1] > a) {
        return false;
    }
    let mut out: Column = Vec::with_capacity(col.len() + 1);
    for &s in col.iter() {
        if s[1] <= a || s[0] >= b {
            out.push(s);
            continue;
        }
        if s[0] < a {
            out.push([s[0], a]);
        }
        if s[1] > b {
            out.push([b, s[1]]);
        }
    }
    *col = out;
    true
}

/// Adds [a, b] to a column; whether anything changed.
fn add(col: &mut Column, a: f32, b: f32) -> bool {
    if b <= a || col.iter().any(|s| s[0] <= a && b <= s[1]) {
        return false;
    }
    let (mut lo, mut hi) = (a, b);
    let mut out: Column = Vec::with_capacity(col.len() + 1);
    let mut placed = false;
    for &s in col.iter() {
        if s[1] < lo {
            out.push(s);
        } else if s[0] > hi {
            if !placed {
                out.push([lo, hi]);
                placed = true;
            }
            out.push(s);
        } else {
            lo = lo.min(s[0]);
            hi = hi.max(s[1]);
        }
    }
    if !placed {
        out.push([lo, hi]);
    }
    *col = out;
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_subtract_and_add() {
        let mut c: Column = vec![[0.0, 10.0]];
        assert!(subtract(&mut c, 2.0, 3.0));
        assert_eq!(c, vec![[0.0, 2.0], [3.0, 10.0]]);
        assert!(!subtract(&mut c, 2.0, 3.0));
        assert!(subtract(&mut c, -1.0, 1.0));
        assert_eq!(c, vec![[1.0, 2.0], [3.0, 10.0]]);
        assert!(add(&mut c, 1.5, 3.5));
        assert_eq!(c, vec![[1.0, 10.0]]);
        assert!(add(&mut c, 12.0, 13.0));
        assert!(add(&mut c, -3.0, -2.0));
        assert_eq!(c, vec![[-3.0, -2.0], [1.0, 10.0], [12.0, 13.0]]);
        assert!(!add(&mut c, 2.0, 9.0));
    }
}
