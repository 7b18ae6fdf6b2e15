//! Sampling the nominal mesh to a point density that matches the scan:
//! Poisson-disk sample elimination (Yuksel 2015, "Sample Elimination for
//! Generating Poisson Disk Sample Sets", Eurographics), as Open3D's
//! `sample_points_poisson_disk` does: draw many uniform samples, then remove
//! the most crowded one until the target count remains.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::PointCloud;
use crate::math::Point3;
use crate::mesh::TriMesh;

/// `n` points uniformly distributed over the surface, with the face normal
/// of each (area-weighted triangle choice, uniform barycentric coordinates).
pub fn sample_uniform(mesh: &TriMesh, n: usize, seed: u64) -> PointCloud {
    let areas: Vec<f64> = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            (b - a).cross(&(c - a)).norm() / 2.0
        })
        .collect();
    let total: f64 = areas.iter().sum();
    let mut cloud = PointCloud {
        normals: Some(Vec::with_capacity(n)),
        ..Default::default()
    };
    if total.is_nan() || total <= 0.0 || n == 0 {
        return cloud;
    }
    let mut cumulative = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a;
        cumulative.push(acc);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    cloud.points.reserve(n);
    for _ in 0..n {
        let target = rng.random::<f64>() * total;
        let t = cumulative
            .partition_point(|&c| c < target)
            .min(areas.len() - 1);
        let [a, b, c] = mesh.corners(t);
        let (r1, r2): (f64, f64) = (rng.random(), rng.random());
        let s = r1.sqrt();
        let p = a.coords * (1.0 - s) + b.coords * (s * (1.0 - r2)) + c.coords * (s * r2);
        cloud.points.push(Point3::from(p));
        if let Some(normals) = &mut cloud.normals {
            normals.push(mesh.triangle_normal(t));
        }
    }
    cloud
}

/// Candidates drawn per output sample (Yuksel 2015 §5 uses 5×, as Open3D).
const CANDIDATE_FACTOR: usize = 5;
/// Weight exponent α (eq. 2).
const ALPHA: i32 = 8;
/// Weight limiting: r_min = r_max · (1 − (n/m)^γ) · β (eq. 3, paper defaults).
const BETA: f64 = 0.65;
const GAMMA: f64 = 1.5;
/// Weights are summed in 32.32 fixed point: every sum is exact, so a
/// sample's weight after removals is the same whatever order its neighbours
/// were found or removed in, and the elimination is reproducible bit for bit.
const WEIGHT_ONE: f64 = (1u64 << 32) as f64;
/// The neighbour grid never has more cells than this (4 bytes each); a
/// larger part gets coarser cells, which only costs more distance tests.
const MAX_GRID_CELLS: usize = 1 << 23;

/// `n` Poisson-disk distributed samples on the surface (Yuksel 2015 with
/// the paper's defaults: 5× candidates, α = 8, β = 0.65, γ = 1.5).
pub fn sample_poisson_disk(mesh: &TriMesh, n: usize, seed: u64) -> PointCloud {
    let candidates = sample_uniform(mesh, n.saturating_mul(CANDIDATE_FACTOR), seed);
    if candidates.len() <= n {
        return candidates;
    }
    let alive = eliminate(
        &candidates.points,
        n,
        mesh.area(),
        MAX_GRID_CELLS,
        MAX_PAIRS_PER_POINT,
    );
    candidates.filter_by(&alive)
}

/// Yuksel's weighted sample elimination of `points` (uniform samples of a
/// surface of `area_mm2`) down to `n`: which points survive.
///
/// Every candidate i carries the weight w_i = Σ_j (1 − d̂_ij / 2r_max)^α over
/// the candidates j within 2r_max (eq. 2, d̂ = max(d, r_min)); the heaviest
/// (most crowded) is removed and its neighbours' weights drop by what it
/// contributed, until n remain (§4, Algorithm 1). The fixed-radius queries
/// go through a uniform grid of cells ≥ 2r_max: all neighbours of a point lie
/// in its own cell and the 26 around it, and the grid costs two passes over
/// the points to build, where a k-d tree query per removal dominated.
fn eliminate(
    points: &[Point3],
    n: usize,
    area_mm2: f64,
    max_cells: usize,
    max_pairs_per_point: usize,
) -> Vec<bool> {
    let m = points.len();
    let mut alive = vec![true; m];
    if m <= n {
        return alive;
    }
    // Eq. (5) for a 2-D domain: the largest radius n disks can have.
    let r_max = (area_mm2 / (2.0 * 3f64.sqrt() * n.max(1) as f64)).sqrt();
    if !(r_max.is_finite() && r_max > 0.0) {
        // No area to spread over: keep the first n (nothing to tell them apart).
        alive.iter_mut().skip(n).for_each(|a| *a = false);
        return alive;
    }
    let r_min = r_max * (1.0 - (n as f64 / m as f64).powf(GAMMA)) * BETA;
    let reach = 2.0 * r_max;
    // Below one (d̂ ≥ r_min > 0), so a weight fits 32 fractional bits.
    let weight = |d: f64| -> u32 {
        let d = d.max(r_min);
        ((1.0 - d / reach).powi(ALPHA) * WEIGHT_ONE) as u32
    };
    let grid = CellGrid::new(points, reach, max_cells);

    // Everything from here works on the grid's order, where a point's
    // neighbours sit a few cache lines away (their weights and flags too);
    // ties between equal weights still go by the original index.
    //
    // Each candidate's neighbours and the weights they contribute are found
    // once, in parallel, and kept as one compressed row per candidate (on
    // average ~18 pairs of 8 bytes: π·(2r_max)²·5n/A ≈ 18 for a flat
    // surface, eq. 5). A removal then only walks its own row: rescanning the
    // 27 cells around it (~50–90 points, 9 rows of the grid, each a cache miss
    // of coordinates plus one into the cell table) and recomputing the
    // distances took most of the single-threaded loop.
    //
    // A surface folded many times within the reach (duplicated faces, a
    // crumpled mesh) would make the rows arbitrarily long: past
    // `max_pairs_per_point` on average over a task's run of points, they are
    // not kept and each removal rescans the cells instead (same pairs, same
    // result).
    let rows = NeighbourRows::new(&grid, reach, &weight, max_pairs_per_point);
    let for_each_neighbour = |k: usize, f: &mut dyn FnMut(u32, u32)| match &rows {
        Some(rows) => rows.row(k).iter().for_each(|&(j, w)| f(j, w)),
        None => grid.for_each_within(&grid.sorted[k], reach, |j, d| {
            let w = weight(d);
            if j as usize != k && w > 0 {
                f(j, w);
            }
        }),
    };
    let key: Vec<u64> = (0..m)
        .into_par_iter()
        .map(|k| {
            let mut sum = 0u64;
            for_each_neighbour(k, &mut |_, w| sum += u64::from(w));
            sum
        })
        .collect();

    let mut heap = LazyMaxHeap::new(key, &grid.order);
    let mut alive_sorted = vec![true; m];
    let mut remaining = m;
    while remaining > n {
        let Some(k) = heap.pop() else { break };
        alive_sorted[k as usize] = false;
        remaining -= 1;
        // A removed neighbour's weight is never read again (it has no entry
        // left in the queue), so it is lowered too rather than looked up.
        for_each_neighbour(k as usize, &mut |j, w| heap.decrease(j, u64::from(w)));
    }
    for (&i, &a) in grid.order.iter().zip(&alive_sorted) {
        alive[i as usize] = a;
    }
    alive
}

/// For each point of a [`CellGrid`] (by its place in `sorted`), the other
/// points within the elimination's reach and the nonzero weight each adds
/// to it, in one flat array (compressed rows).
struct NeighbourRows {
    /// Row k is `pairs[starts[k]..starts[k + 1]]` (u32: half the cache
    /// misses of a removal's look-up, and ~18 pairs a point stay far below
    /// 2³² for any grid the elimination is given).
    starts: Vec<u32>,
    pairs: Vec<(u32, u32)>,
}

/// One task's run of rows: the length of each and their pairs end to end.
type RowChunk = (Vec<usize>, Vec<(u32, u32)>);

/// Points whose rows are gathered by one task of [`NeighbourRows::new`].
const ROWS_PER_TASK: usize = 4096;
/// Neighbour pairs kept per candidate at most, on average over a task's
/// points (~18 expected on a surface, twice that on both sides of a wall
/// thinner than the reach): 48 × 8 bytes per candidate, ~0.8 GB at the
/// largest sampling (400k samples, 2M candidates); the benchmark's parts
/// have ~16 (60–80 MB).
const MAX_PAIRS_PER_POINT: usize = 48;

impl NeighbourRows {
    /// The rows, or None when a task's run of points has more than
    /// `max_pairs_per_point` pairs each on average, or all of them 2³² or more.
    fn new(
        grid: &CellGrid,
        reach: f64,
        weight: &(impl Fn(f64) -> u32 + Sync),
        max_pairs_per_point: usize,
    ) -> Option<NeighbourRows> {
        let m = grid.sorted.len();
        // Each task gathers a run of rows into its own buffer; the buffers
        // are then laid end to end in order.
        let chunks: Vec<RowChunk> = (0..m.div_ceil(ROWS_PER_TASK))
            .into_par_iter()
            .map(|c| {
                let rows = c * ROWS_PER_TASK..((c + 1) * ROWS_PER_TASK).min(m);
                let budget = rows.len().saturating_mul(max_pairs_per_point);
                let mut lengths = Vec::with_capacity(rows.len());
                let mut pairs = Vec::new();
                for k in rows {
                    if pairs.len() > budget {
                        return None;
                    }
                    let before = pairs.len();
                    grid.for_each_within(&grid.sorted[k], reach, |j, d| {
                        let w = weight(d);
                        // A zero weight would change nothing when removed.
                        if j as usize != k && w > 0 {
                            pairs.push((j, w));
                        }
                    });
                    lengths.push(pairs.len() - before);
                }
                (pairs.len() <= budget).then_some((lengths, pairs))
            })
            .collect::<Option<_>>()?;
        let total: usize = chunks.iter().map(|(_, p)| p.len()).sum();
        u32::try_from(total).ok()?;
        let mut starts = Vec::with_capacity(m + 1);
        let mut pairs = Vec::with_capacity(total);
        starts.push(0);
        for (lengths, chunk) in chunks {
            for len in lengths {
                starts.push(starts[starts.len() - 1] + len as u32);
            }
            pairs.extend_from_slice(&chunk);
        }
        Some(NeighbourRows { starts, pairs })
    }

    fn row(&self, k: usize) -> &[(u32, u32)] {
        &self.pairs[self.starts[k] as usize..self.starts[k + 1] as usize]
    }
}

/// Points bucketed by a uniform grid of cubic cells (counting sort by cell).
struct CellGrid {
    origin: [f64; 3],
    cell_mm: f64,
    dims: [usize; 3],
    /// Cell c holds `order[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    /// Point indices, sorted by cell.
    order: Vec<u32>,
    /// Their coordinates, in the same order (one cache line per cell visit).
    sorted: Vec<[f64; 3]>,
}

impl CellGrid {
    /// A grid with cells of at least `min_cell_mm` and at most `max_cells`
    /// cells over the bounding box of `points` (all finite, fewer than 2³²).
    fn new(points: &[Point3], min_cell_mm: f64, max_cells: usize) -> CellGrid {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let dims_for = |cell: f64| -> [usize; 3] {
            std::array::from_fn(|k| ((hi[k] - lo[k]) / cell).floor() as usize + 1)
        };
        let mut cell_mm = min_cell_mm;
        let mut dims = dims_for(cell_mm);
        // Coarsen until the grid fits (each step at least 1% coarser).
        loop {
            let cells = dims.iter().fold(1usize, |a, &d| a.saturating_mul(d));
            if cells <= max_cells.max(1) {
                break;
            }
            cell_mm *= (cells as f64 / max_cells.max(1) as f64).cbrt().max(1.01);
            dims = dims_for(cell_mm);
        }
        let cells = dims[0] * dims[1] * dims[2];
        let mut grid = CellGrid {
            origin: lo,
            cell_mm,
            dims,
            starts: vec![0; cells + 1],
            order: Vec::new(),
            sorted: Vec::new(),
        };
        let cell_ids: Vec<u32> = points
            .iter()
            .map(|p| {
                let c = grid.cell_of(&[p.x, p.y, p.z]);
                ((c[2] * dims[1] + c[1]) * dims[0] + c[0]) as u32
            })
            .collect();
        for &c in &cell_ids {
            grid.starts[c as usize + 1] += 1;
        }
        for c in 0..cells {
            grid.starts[c + 1] += grid.starts[c];
        }
        let mut next: Vec<u32> = grid.starts[..cells].to_vec();
        grid.order = vec![0; points.len()];
        for (i, &c) in cell_ids.iter().enumerate() {
            let slot = &mut next[c as usize];
            grid.order[*slot as usize] = i as u32;
            *slot += 1;
        }
        grid.sorted = grid
            .order
            .iter()
            .map(|&i| {
                let p = points[i as usize];
                [p.x, p.y, p.z]
            })
            .collect();
        grid
    }

    fn cell_of(&self, p: &[f64; 3]) -> [usize; 3] {
        std::array::from_fn(|k| {
            let c = ((p[k] - self.origin[k]) / self.cell_mm).floor();
            (c.max(0.0) as usize).min(self.dims[k] - 1)
        })
    }

    /// Calls `f(position, distance)` for every point closer than `radius_mm`
    /// (at most one cell) to `p`, `p` itself included when it is a point;
    /// `position` is the point's place in `sorted` (`order` maps it back).
    fn for_each_within(&self, p: &[f64; 3], radius_mm: f64, mut f: impl FnMut(u32, f64)) {
        debug_assert!(radius_mm <= self.cell_mm);
        let r2 = radius_mm * radius_mm;
        let c = self.cell_of(p);
        let range = |k: usize| c[k].saturating_sub(1)..=(c[k] + 1).min(self.dims[k] - 1);
        for z in range(2) {
            for y in range(1) {
                let row = (z * self.dims[1] + y) * self.dims[0];
                let xs = range(0);
                // The cells of one x-run are contiguous in `order`.
                let start = self.starts[row + xs.start()] as usize;
                let end = self.starts[row + xs.end() + 1] as usize;
                for k in start..end {
                    let q = &self.sorted[k];
                    let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
                    if d2 < r2 {
                        f(k as u32, d2.sqrt());
                    }
                }
            }
        }
    }
}

/// The heaviest remaining sample, found lazily: the queue holds one entry
/// per live sample whose stored weight is never below its current weight
/// (weights only drop). A popped entry that is out of date goes back with its
/// current weight; one that is current is heavier than every stored, hence
/// every current, weight: the true maximum. Dropping a weight is then O(1)
/// instead of a sift through a heap per neighbour (the cache misses of an
/// indexed heap cost more than the grid saved). Ties go to the larger index,
/// so the order of removals depends on nothing but the weights.
///
/// The queue is a radix heap (Ahuja et al. 1990): the maxima taken out never
/// increase (the one taken was above every other weight, and weights only
/// drop), so entries can sit in buckets by the highest bit in which they
/// differ from the last one taken, and a pop costs a few pushes onto short
/// vectors where a binary heap of every candidate sifted through ~20 levels
/// of a table far larger than the cache.
struct LazyMaxHeap {
    queue: RadixHeap,
    /// Current weight of each slot.
    key: Vec<u64>,
}

impl LazyMaxHeap {
    /// `tie[slot]` breaks a tie between slots of equal weight (the larger
    /// wins); each entry carries its own.
    fn new(key: Vec<u64>, tie: &[u32]) -> LazyMaxHeap {
        let mut queue = RadixHeap::new();
        for (slot, (&k, &t)) in key.iter().zip(tie).enumerate() {
            queue.push(RadixHeap::entry(k, t, slot as u32));
        }
        LazyMaxHeap { queue, key }
    }

    /// The slot of the heaviest weight.
    fn pop(&mut self) -> Option<u32> {
        loop {
            let (stored, tie, slot) = RadixHeap::parts(self.queue.pop()?);
            let current = self.key[slot as usize];
            if stored == current {
                return Some(slot);
            }
            // The tie comes with the entry: one random read fewer.
            self.queue.push(RadixHeap::entry(current, tie, slot));
        }
    }

    /// Lowers the weight of `slot` (still in the queue) by `by`.
    fn decrease(&mut self, slot: u32, by: u64) {
        let k = &mut self.key[slot as usize];
        *k = k.saturating_sub(by);
    }
}

/// A monotone min-queue of u128: every value pushed is at least the last
/// one popped. Bucket b > 0 holds the values whose highest bit differing
/// from `last` is bit b − 1; bucket 0 holds copies of `last`.
struct RadixHeap {
    last: u128,
    buckets: Vec<Vec<u128>>,
    len: usize,
}

impl RadixHeap {
    fn new() -> RadixHeap {
        RadixHeap {
            last: 0,
            buckets: vec![Vec::new(); 129],
            len: 0,
        }
    }

    /// (weight, tie, slot) as a value whose minimum is the heaviest weight,
    /// the larger tie first among equal weights.
    fn entry(weight: u64, tie: u32, slot: u32) -> u128 {
        !((u128::from(weight) << 64) | (u128::from(tie) << 32) | u128::from(slot))
    }

    /// (weight, tie, slot) of an entry.
    fn parts(entry: u128) -> (u64, u32, u32) {
        let v = !entry;
        ((v >> 64) as u64, (v >> 32) as u32, v as u32)
    }

    fn bucket(&self, value: u128) -> usize {
        (128 - (value ^ self.last).leading_zeros()) as usize
    }

    fn push(&mut self, value: u128) {
        debug_assert!(
            value >= self.last,
            "radix heap: value below the last popped"
        );
        let b = self.bucket(value);
        self.buckets[b].push(value);
        self.len += 1;
    }

    fn pop(&mut self) -> Option<u128> {
        if self.len == 0 {
            return None;
        }
        if self.buckets[0].is_empty() {
            // The lowest non-empty bucket holds the minimum; every value in
            // it moves to a lower bucket once `last` is that minimum.
            let b = self.buckets.iter().position(|v| !v.is_empty())?;
            let moved = std::mem::take(&mut self.buckets[b]);
            self.last = moved.iter().copied().min()?;
            for &v in &moved {
                let nb = self.bucket(v);
                self.buckets[nb].push(v);
            }
            // Keep the allocation for the next time this bucket fills.
            let mut moved = moved;
            moved.clear();
            if self.buckets[b].is_empty() {
                self.buckets[b] = moved;
            }
        }
        self.len -= 1;
        self.buckets[0].pop()
    }
}

/// Poisson-disk samples spaced about `spacing_mm` apart (the scan's spacing).
pub fn sample_with_spacing(
    mesh: &TriMesh,
    spacing_mm: f64,
    max_points: usize,
    seed: u64,
) -> PointCloud {
    let n = if spacing_mm > 0.0 {
        (mesh.area() / (spacing_mm * spacing_mm)).ceil() as usize
    } else {
        max_points
    };
    sample_poisson_disk(mesh, n.clamp(1, max_points.max(1)), seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointIndex;
    use crate::math::Vector3;

    /// Yuksel's Algorithm 1 written the slow, obvious way: all pairs for the
    /// weights, a linear scan for the heaviest sample.
    fn eliminate_brute_force(points: &[Point3], n: usize, area: f64) -> Vec<bool> {
        let m = points.len();
        let r_max = (area / (2.0 * 3f64.sqrt() * n as f64)).sqrt();
        let r_min = r_max * (1.0 - (n as f64 / m as f64).powf(GAMMA)) * BETA;
        let w = |i: usize, j: usize| -> u64 {
            let d = (points[i] - points[j]).norm();
            if i == j || d >= 2.0 * r_max {
                return 0;
            }
            ((1.0 - d.max(r_min) / (2.0 * r_max)).powi(ALPHA) * WEIGHT_ONE) as u64
        };
        let mut key: Vec<u64> = (0..m).map(|i| (0..m).map(|j| w(i, j)).sum()).collect();
        let mut alive = vec![true; m];
        for _ in n..m {
            let i = (0..m)
                .filter(|&i| alive[i])
                .max_by_key(|&i| (key[i], i))
                .unwrap();
            alive[i] = false;
            for j in 0..m {
                if alive[j] {
                    key[j] -= w(i, j);
                }
            }
        }
        alive
    }

    #[test]
    fn grid_elimination_matches_the_algorithm_done_by_brute_force() {
        // A curved, folded surface so the grid sees points in every
        // direction: two faces of a box and a slope.
        let mesh = TriMesh {
            vertices: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(20.0, 0.0, 0.0),
                Point3::new(20.0, 12.0, 0.0),
                Point3::new(0.0, 12.0, 0.0),
                Point3::new(0.0, 12.0, 9.0),
                Point3::new(20.0, 12.0, 9.0),
                Point3::new(10.0, 20.0, 15.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3], [3, 2, 5], [3, 5, 4], [4, 5, 6]],
        };
        let n = 300;
        let candidates = sample_uniform(&mesh, n * CANDIDATE_FACTOR, 9);
        let expected = eliminate_brute_force(&candidates.points, n, mesh.area());
        assert_eq!(expected.iter().filter(|&&a| a).count(), n);
        // Fine cells (2r_max) and cells coarsened by a tiny grid cap, with
        // the neighbour rows kept and with them refused (a rescan per
        // removal): the same pairs must be found every way.
        for max_cells in [MAX_GRID_CELLS, 8] {
            for max_pairs in [MAX_PAIRS_PER_POINT, 0] {
                let got = eliminate(&candidates.points, n, mesh.area(), max_cells, max_pairs);
                assert_eq!(
                    got, expected,
                    "grid capped at {max_cells} cells, {max_pairs} pairs"
                );
            }
        }
    }

    #[test]
    fn degenerate_inputs_keep_the_requested_count() {
        let points = vec![Point3::new(1.0, 2.0, 3.0); 10];
        // No area: nothing to spread over, but still n points and no panic.
        assert_eq!(
            eliminate(&points, 4, 0.0, MAX_GRID_CELLS, MAX_PAIRS_PER_POINT)
                .iter()
                .filter(|&&a| a)
                .count(),
            4
        );
        // All coincident on a real area: weights tie, elimination still ends.
        assert_eq!(
            eliminate(&points, 4, 10.0, MAX_GRID_CELLS, MAX_PAIRS_PER_POINT)
                .iter()
                .filter(|&&a| a)
                .count(),
            4
        );
        assert!(sample_poisson_disk(&square(0.0), 10, 1).is_empty());
    }

    fn square(size: f64) -> TriMesh {
        let v = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(size, 0.0, 0.0),
            Point3::new(size, size, 0.0),
            Point3::new(0.0, size, 0.0),
        ];
        TriMesh {
            vertices: v,
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn poisson_disk_samples_are_spread_evenly() {
        let mesh = square(50.0);
        let n = 2500;
        let uniform = sample_uniform(&mesh, n, 1);
        let poisson = sample_poisson_disk(&mesh, n, 1);
        assert_eq!(poisson.len(), n);
        assert!(poisson
            .points
            .iter()
            .all(|p| p.x >= 0.0 && p.x <= 50.0 && p.z == 0.0));
        let min_gap = |c: &PointCloud| {
            let index = PointIndex::new(&c.points);
            let mut d: Vec<f64> = c
                .points
                .iter()
                .map(|p| index.nearest_k(p, 2)[1].1)
                .collect();
            d.sort_by(f64::total_cmp);
            (d[0], d[d.len() / 100])
        };
        let (u_min, u_p1) = min_gap(&uniform);
        let (p_min, p_p1) = min_gap(&poisson);
        // Uniform random samples clump; Poisson-disk ones keep a minimum gap
        // near the ideal r_max (≈ 1.07 mm for 2500 samples on 2500 mm²).
        assert!(p_p1 > 0.65, "1st percentile gap {p_p1}");
        assert!(
            p_min > 4.0 * u_min && p_p1 > 2.0 * u_p1,
            "poisson {p_min}/{p_p1} vs uniform {u_min}/{u_p1}"
        );
    }

    #[test]
    fn sampling_is_deterministic_and_carries_face_normals() {
        let mesh = square(10.0);
        let a = sample_poisson_disk(&mesh, 100, 7);
        let b = sample_poisson_disk(&mesh, 100, 7);
        assert_eq!(a, b);
        assert!(a
            .normals
            .unwrap()
            .iter()
            .all(|n| (n - Vector3::z()).norm() < 1e-12));
    }
}
