//! The simulated stock: cuts, arcs and beads measured back the way the
//! scanner sees them (ray casts), volumes against closed forms, and the
//! errors a bad tool or move gets.

use std::f64::consts::PI;
use std::time::Instant;

use mend_geometry::math::{Point3, Vector3};
use mend_geometry::stock::{Bead, Cutter, Stock, StockConfig, StockError, ToolMove};
use mend_geometry::synth::parts::PartKind;
use mend_geometry::TriMesh;

const H: f64 = 0.1;

/// A 60 × 40 × 30 mm block, [0, 60] × [0, 40] × [0, 30].
fn block() -> Stock {
    let mesh = TriMesh::cuboid(Vector3::new(60.0, 40.0, 30.0));
    Stock::from_mesh(&mesh, &StockConfig::default()).expect("stock")
}

fn down(stock: &Stock, x: f64, y: f64) -> Option<(f64, Vector3)> {
    stock
        .cast_ray(&Point3::new(x, y, 100.0), &-Vector3::z(), 500.0)
        .map(|(t, n)| (100.0 - t, n))
}

/// Width of the region along y (at x) where the surface seen from above is
/// below `below_z`, sampled every 0.01 mm.
fn measured_width(stock: &Stock, x: f64, y_range: (f64, f64), below_z: f64) -> f64 {
    let n = ((y_range.1 - y_range.0) / 0.01) as usize;
    let hits = (0..=n)
        .filter(|k| {
            let y = y_range.0 + *k as f64 * 0.01;
            down(stock, x, y).is_some_and(|(z, _)| z < below_z)
        })
        .count();
    hits as f64 * 0.01
}

/// What a dexel grid can get wrong on a prism of this footprint perimeter
/// and height: a dexel stands for its whole cell, so the outline is known
/// to half a cell (features here sit on dexel centres, the worst case).
fn boundary_tolerance(perimeter_mm: f64, height_mm: f64) -> f64 {
    perimeter_mm * (H / 2.0) * height_mm * 1.05
}

#[test]
fn a_block_holds_its_volume_and_its_surface() {
    let stock = block();
    let v = stock.volume_mm3();
    assert!((v - 72_000.0).abs() / 72_000.0 < 0.005, "volume {v}");
    let (z, n) = down(&stock, 30.0, 20.0).expect("top");
    assert!((z - 30.0).abs() < 1e-4, "top at {z}");
    assert!((n - Vector3::z()).norm() < 0.05, "normal {n}");
    // From the side: the x = 0 face, normal −x.
    let (t, n) = stock
        .cast_ray(&Point3::new(-20.0, 20.0, 15.0), &Vector3::x(), 100.0)
        .expect("side");
    assert!((t - 20.0).abs() <= H, "side at {t}");
    assert!((n + Vector3::x()).norm() < 0.05, "normal {n}");
    // A ray that misses, and one too short to arrive.
    assert!(stock
        .cast_ray(&Point3::new(-20.0, 20.0, 45.0), &Vector3::x(), 100.0)
        .is_none());
    assert!(stock
        .cast_ray(&Point3::new(-20.0, 20.0, 15.0), &Vector3::x(), 19.0)
        .is_none());
}

#[test]
fn meshes_of_the_synthetic_parts_keep_their_volume() {
    for kind in [PartKind::Die, PartKind::Bracket, PartKind::Wedge] {
        let mesh = kind.nominal();
        let stock = Stock::from_mesh(&mesh, &StockConfig::default()).expect("stock");
        let want = mesh.signed_volume();
        let got = stock.volume_mm3();
        assert!(
            (got - want).abs() / want < 0.01,
            "{}: {got} mm³ vs {want} mm³",
            kind.name()
        );
    }
}

#[test]
fn a_straight_slot_has_its_width_and_depth() {
    let mut stock = block();
    let before = stock.volume_mm3();
    // 6 mm flat end mill, 2 mm deep, across the whole block along x.
    let cutter = Cutter::flat(6.0, 15.0);
    let stats = stock
        .cut(
            &cutter,
            &[ToolMove::line(
                Point3::new(-10.0, 20.0, 28.0),
                Point3::new(70.0, 20.0, 28.0),
            )],
        )
        .expect("cut");
    assert!(stats.columns_changed > 0);
    let (z, n) = down(&stock, 30.0, 20.0).expect("floor");
    assert!((z - 28.0).abs() < 1e-4, "floor at {z}");
    assert!((n - Vector3::z()).norm() < 0.05, "floor normal {n}");
    let w = measured_width(&stock, 30.0, (14.0, 26.0), 29.0);
    assert!((w - 6.0).abs() <= H + 0.011, "slot width {w}");
    // The wall seen from inside the slot: at y = 23, facing −y.
    let (t, n) = stock
        .cast_ray(&Point3::new(30.0, 20.0, 29.0), &Vector3::y(), 50.0)
        .expect("wall");
    assert!((t - 3.0).abs() <= H, "wall at {t}");
    assert!((n + Vector3::y()).norm() < 0.1, "wall normal {n}");
    // Removed: 60 × 6 × 2.
    let removed = before - stock.volume_mm3();
    assert!((removed - 720.0).abs() / 720.0 < 0.02, "removed {removed}");
}

#[test]
fn volume_removed_matches_the_closed_forms() {
    // A flat slot ending inside the block: a box and two half disks.
    let mut stock = block();
    let before = stock.volume_mm3();
    let (r, depth) = (3.0, 2.0);
    stock
        .cut(
            &Cutter::flat(2.0 * r, 15.0),
            &[ToolMove::line(
                Point3::new(15.0, 20.0, 30.0 - depth),
                Point3::new(45.0, 20.0, 30.0 - depth),
            )],
        )
        .expect("cut");
    let want = 30.0 * 2.0 * r * depth + PI * r * r * depth;
    let got = before - stock.volume_mm3();
    let perimeter = 2.0 * 30.0 + 2.0 * PI * r;
    assert!(
        (got - want).abs() <= boundary_tolerance(perimeter, depth),
        "flat slot {got} vs {want}"
    );

    // A ball plunged 1.5 mm from above: a spherical cap.
    let mut stock = block();
    let before = stock.volume_mm3();
    let (r, d) = (4.0, 1.5);
    stock
        .cut(
            &Cutter::ball(2.0 * r, 15.0),
            &[ToolMove::line(
                Point3::new(30.0, 20.0, 40.0),
                Point3::new(30.0, 20.0, 30.0 - d),
            )],
        )
        .expect("cut");
    let want = PI * d * d * (3.0 * r - d) / 3.0;
    let got = before - stock.volume_mm3();
    assert!((got - want).abs() / want < 0.02, "ball cap {got} vs {want}");

    // A bull nose (8 mm, 1 mm corners) plunged 0.5 mm: the flat part's
    // cylinder plus the torus ring's cap, by the profile integrated here.
    let mut stock = block();
    let before = stock.volume_mm3();
    let (r, rc, d) = (4.0, 1.0, 0.5);
    stock
        .cut(
            &Cutter::bull_nose(2.0 * r, rc, 15.0),
            &[ToolMove::line(
                Point3::new(30.0, 20.0, 40.0),
                Point3::new(30.0, 20.0, 30.0 - d),
            )],
        )
        .expect("cut");
    let profile = |x: f64| {
        if x <= r - rc {
            0.0
        } else {
            rc - (rc * rc - (x - (r - rc)).powi(2)).max(0.0).sqrt()
        }
    };
    let n = 100_000;
    let want: f64 = (0..n)
        .map(|k| {
            let x = (k as f64 + 0.5) / n as f64 * r;
            2.0 * PI * x * (d - profile(x)).max(0.0) * r / n as f64
        })
        .sum();
    let got = before - stock.volume_mm3();
    assert!(
        (got - want).abs() / want < 0.02,
        "bull nose {got} vs {want}"
    );
}

#[test]
fn a_ball_groove_has_the_ball_profile_and_normals() {
    let mut stock = block();
    let r = 3.0;
    // Tip 2 mm deep: the ball's centre at z = 31.
    stock
        .cut(
            &Cutter::ball(2.0 * r, 15.0),
            &[ToolMove::line(
                Point3::new(-10.0, 20.0, 28.0),
                Point3::new(70.0, 20.0, 28.0),
            )],
        )
        .expect("cut");
    for dy in [-2.0, -1.0, 0.0, 0.5, 1.5, 2.0] {
        let y = 20.0 + dy;
        let want = 31.0 - (r * r - dy * dy).sqrt();
        let (z, n) = down(&stock, 30.0, y).expect("groove");
        // Exact along z at each dexel; across, the dexel is ≤ h/2 away.
        let slope = dy.abs() / (r * r - dy * dy).sqrt();
        assert!(
            (z - want).abs() <= 1e-3 + slope * H,
            "groove at dy {dy}: {z} vs {want}"
        );
        let true_n = (Point3::new(30.0, 20.0, 31.0) - Point3::new(30.0, y, want)).normalize();
        let angle = n.dot(&true_n).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 10.0, "normal at dy {dy} is {angle:.1}° off");
    }
    let w = measured_width(&stock, 30.0, (14.0, 26.0), 29.99);
    let want = 2.0 * (r * r - 1.0f64).sqrt();
    assert!((w - want).abs() <= H + 0.02, "groove width {w} vs {want}");
}

#[test]
fn arc_moves_cut_circles() {
    // A full G3 circle of radius 15 with a 4 mm flat mill, 1 mm deep: an
    // annulus 13–17 mm around (30, 20).
    let mut stock = block();
    let before = stock.volume_mm3();
    let c = Point3::new(30.0, 20.0, 29.0);
    let start = Point3::new(45.0, 20.0, 29.0);
    stock
        .cut(
            &Cutter::flat(4.0, 15.0),
            &[ToolMove::arc(start, start, c, Vector3::z())],
        )
        .expect("cut");
    for deg in [10.0f64, 100.0, 200.0, 300.0] {
        let (s, co) = deg.to_radians().sin_cos();
        let at = |r: f64| down(&stock, 30.0 + r * co, 20.0 + r * s).expect("hit").0;
        assert!((at(15.0) - 29.0).abs() < 1e-4, "groove at {deg}°");
        assert!((at(12.5) - 30.0).abs() < 1e-4, "inside at {deg}°");
        assert!((at(17.5) - 30.0).abs() < 1e-4, "outside at {deg}°");
    }
    let want = PI * (17.0f64.powi(2) - 13.0f64.powi(2));
    let got = before - stock.volume_mm3();
    assert!((got - want).abs() / want < 0.01, "annulus {got} vs {want}");

    // Half a G2 (clockwise about +z) from (45, 20) to (15, 20) passes
    // through (30, 5), not (30, 35).
    let mut stock = block();
    stock
        .cut(
            &Cutter::flat(4.0, 15.0),
            &[ToolMove::arc(
                start,
                Point3::new(15.0, 20.0, 29.0),
                c,
                -Vector3::z(),
            )],
        )
        .expect("cut");
    assert!((down(&stock, 30.0, 5.0).expect("hit").0 - 29.0).abs() < 1e-4);
    assert!((down(&stock, 30.0, 35.0).expect("hit").0 - 30.0).abs() < 1e-4);
}

#[test]
fn a_bead_line_has_the_bead_width_and_layer_height() {
    let mut stock = block();
    let before = stock.volume_mm3();
    let bead = Bead {
        width_mm: 3.0,
        layer_height_mm: 0.8,
        standoff_mm: 8.0,
    };
    // The torch 8 mm above the top face: the bead lies on it.
    stock
        .deposit(
            &bead,
            &[ToolMove::line(
                Point3::new(10.0, 20.0, 38.0),
                Point3::new(50.0, 20.0, 38.0),
            )],
        )
        .expect("deposit");
    let (z, n) = down(&stock, 30.0, 20.0).expect("bead");
    assert!((z - 30.8).abs() < 1e-4, "bead top {z}");
    assert!((n - Vector3::z()).norm() < 0.05);
    let measured = {
        let n = 1200;
        (0..=n)
            .filter(|k| {
                let y = 14.0 + *k as f64 * 0.01;
                down(&stock, 30.0, y).is_some_and(|(z, _)| z > 30.4)
            })
            .count() as f64
            * 0.01
    };
    assert!((measured - 3.0).abs() <= H + 0.011, "bead width {measured}");
    let want = 40.0 * 3.0 * 0.8 + PI * 1.5 * 1.5 * 0.8;
    let got = stock.volume_mm3() - before;
    let perimeter = 2.0 * 40.0 + PI * 3.0;
    assert!(
        (got - want).abs() <= boundary_tolerance(perimeter, 0.8),
        "bead {got} vs {want}"
    );
    // Beads past the part's outline grow the stock there (within the margin).
    stock
        .deposit(
            &bead,
            &[ToolMove::line(
                Point3::new(61.0, 20.0, 8.0),
                Point3::new(62.0, 20.0, 8.0),
            )],
        )
        .expect("deposit");
    assert!(stock.contains(&Point3::new(61.5, 20.0, 0.4)));
}

#[test]
fn a_tilted_cutter_cuts_where_its_ball_is() {
    // With the table turned, the tool axis is tilted in the stock's frame.
    // A shallow ball cut engages only the ball, so it must remove what the
    // same ball removes upright.
    let r = 3.0;
    let centre_z = 31.0;
    let mut upright = block();
    let mut tilted = block();
    let before = upright.volume_mm3();
    let axis = Vector3::new(0.0, -0.5, 3f64.sqrt() / 2.0);
    let tip_up = |x: f64| Point3::new(x, 20.0, centre_z - r);
    let tip_tilt = |x: f64| Point3::new(x, 20.0, centre_z) - axis * r;
    upright
        .cut(
            &Cutter::ball(2.0 * r, 15.0),
            &[ToolMove::line(tip_up(20.0), tip_up(40.0))],
        )
        .expect("cut");
    tilted
        .cut(
            &Cutter::ball(2.0 * r, 15.0),
            &[ToolMove::line(tip_tilt(20.0), tip_tilt(40.0)).with_axis(axis)],
        )
        .expect("cut");
    let a = before - upright.volume_mm3();
    let b = before - tilted.volume_mm3();
    assert!(a > 100.0, "upright removed {a}");
    assert!((a - b).abs() / a < 0.01, "upright {a} vs tilted {b}");
    let (z, _) = down(&tilted, 30.0, 20.0).expect("groove");
    assert!((z - 28.0).abs() < 1e-3, "tilted groove floor {z}");
}

#[test]
fn moves_that_miss_the_stock_change_nothing() {
    let mut stock = block();
    let before = stock.volume_mm3();
    let cutter = Cutter::flat(6.0, 15.0);
    // Above the block, beside it, and far outside the grid.
    let stats = stock
        .cut(
            &cutter,
            &[
                ToolMove::line(
                    Point3::new(-10.0, 20.0, 30.5),
                    Point3::new(70.0, 20.0, 30.5),
                ),
                ToolMove::line(
                    Point3::new(70.0, -10.0, 10.0),
                    Point3::new(70.0, 50.0, 10.0),
                ),
                ToolMove::line(
                    Point3::new(500.0, 500.0, 10.0),
                    Point3::new(600.0, 500.0, 10.0),
                ),
            ],
        )
        .expect("cut");
    assert_eq!(stats.columns_changed, 0);
    assert_eq!(stock.volume_mm3(), before);
    // The same cutter 1 mm lower does cut: the test can fail.
    let stats = stock
        .cut(
            &cutter,
            &[ToolMove::line(
                Point3::new(-10.0, 20.0, 29.5),
                Point3::new(70.0, 20.0, 29.5),
            )],
        )
        .expect("cut");
    assert!(stats.columns_changed > 0);
    assert!(stock.volume_mm3() < before);
}

#[test]
fn bad_tools_moves_and_meshes_are_typed_errors() {
    let mut stock = block();
    let m = [ToolMove::line(
        Point3::new(0.0, 0.0, 28.0),
        Point3::new(10.0, 0.0, 28.0),
    )];
    for bad in [
        Cutter::flat(0.0, 10.0),
        Cutter::flat(-4.0, 10.0),
        Cutter::flat(f64::NAN, 10.0),
        Cutter::bull_nose(4.0, 2.5, 10.0),
        Cutter::bull_nose(4.0, -0.1, 10.0),
        Cutter::ball(4.0, 1.0),
        Cutter::flat(4.0, f64::INFINITY),
    ] {
        let e = stock.cut(&bad, &m).expect_err("invalid tool accepted");
        assert!(matches!(e, StockError::InvalidTool { .. }), "{bad:?}: {e}");
        assert!(e.to_string().contains("config.toml"), "{e}");
    }
    let bead = Bead {
        width_mm: 0.0,
        layer_height_mm: 0.8,
        standoff_mm: 8.0,
    };
    assert!(matches!(
        stock.deposit(&bead, &m),
        Err(StockError::InvalidTool { .. })
    ));
    let ok = Cutter::flat(4.0, 10.0);
    let nan = ToolMove::line(Point3::new(0.0, f64::NAN, 28.0), Point3::origin());
    assert_eq!(
        stock.cut(&ok, &[m[0], nan]),
        Err(StockError::InvalidMove { index: 1 })
    );
    let no_axis = m[0].with_axis(Vector3::zeros());
    assert_eq!(
        stock.cut(&ok, &[no_axis]),
        Err(StockError::InvalidMove { index: 0 })
    );
    let off_circle = ToolMove::arc(
        Point3::new(10.0, 0.0, 28.0),
        Point3::new(0.0, 12.0, 28.0),
        Point3::origin(),
        Vector3::z(),
    );
    assert!(matches!(
        stock.cut(&ok, &[off_circle]),
        Err(StockError::InvalidArc { index: 0, .. })
    ));
    // Nothing changed by any refused batch.
    assert!((stock.volume_mm3() - 72_000.0).abs() / 72_000.0 < 0.005);

    let mut open = TriMesh::cuboid(Vector3::new(10.0, 10.0, 10.0));
    open.triangles.pop();
    assert!(matches!(
        Stock::from_mesh(&open, &StockConfig::default()),
        Err(StockError::NotASolid { .. })
    ));
    let cube = TriMesh::cuboid(Vector3::new(10.0, 10.0, 10.0));
    for cell_mm in [0.0, -0.1, f64::NAN, 100.0] {
        let config = StockConfig {
            cell_mm,
            ..StockConfig::default()
        };
        assert!(matches!(
            Stock::from_mesh(&cube, &config),
            Err(StockError::InvalidParameter { .. })
        ));
    }
    let huge = TriMesh::cuboid(Vector3::new(5000.0, 5000.0, 10.0));
    assert!(matches!(
        Stock::from_mesh(&huge, &StockConfig::default()),
        Err(StockError::TooLarge { .. })
    ));
}

/// A raster program: rows `step` apart across the block, each row cut into
/// moves `seg` long, at depth `depth` below the top.
fn raster(
    x: (f64, f64),
    y: (f64, f64),
    top: f64,
    depth: f64,
    step: f64,
    seg: f64,
) -> Vec<ToolMove> {
    let mut moves = Vec::new();
    let rows = ((y.1 - y.0) / step) as usize;
    let per_row = ((x.1 - x.0) / seg) as usize;
    for r in 0..=rows {
        let yy = y.0 + r as f64 * step;
        for k in 0..per_row {
            let (a, b) = (x.0 + k as f64 * seg, x.0 + (k + 1) as f64 * seg);
            let (a, b) = if r % 2 == 0 {
                (a, b)
            } else {
                (x.1 - a + x.0, x.1 - b + x.0)
            };
            moves.push(ToolMove::line(
                Point3::new(a, yy, top - depth),
                Point3::new(b, yy, top - depth),
            ));
        }
    }
    moves
}

/// The model's choice, measured: a 100 × 100 × 60 mm block at 0.1 mm and a
/// raster program over it. A reduced program here (debug builds); the full
/// 100 000-move program runs with `--ignored` in release.
#[test]
fn dexel_memory_and_speed_on_a_100_mm_block() {
    measure(100.0, 10_000);
}

#[test]
#[ignore = "release-mode measurement: cargo test --release -p mend-geometry --test stock -- --ignored"]
fn dexel_speed_on_a_100k_move_program() {
    measure(100.0, 100_000);
}

fn measure(edge: f64, moves_wanted: usize) {
    let mesh = TriMesh::cuboid(Vector3::new(edge, edge, 60.0));
    let t = Instant::now();
    let mut stock = Stock::from_mesh(
        &mesh,
        &StockConfig {
            cell_mm: 0.1,
            margin_mm: 2.0,
        },
    )
    .expect("stock");
    let build_s = t.elapsed().as_secs_f64();
    let (nx, ny) = stock.dims();
    let mem_mb = stock.memory_bytes() as f64 / 1e6;
    // A 6 mm cutter, rows 2.4 mm apart, 0.3 mm deep, moves as long as
    // needed to make `moves_wanted` of them.
    let rows = (edge / 2.4) as usize + 1;
    let seg = edge * rows as f64 / moves_wanted as f64;
    let program = raster((0.0, edge), (0.0, edge), 60.0, 0.3, 2.4, seg);
    let before = stock.volume_mm3();
    let t = Instant::now();
    let stats = stock.cut(&Cutter::flat(6.0, 15.0), &program).expect("cut");
    let cut_s = t.elapsed().as_secs_f64();
    let removed = before - stock.volume_mm3();
    let frame = Instant::now();
    let mut hits = 0;
    for k in 0..100_000 {
        let (x, y) = ((k % 316) as f64 * 0.3, (k / 316) as f64 * 0.3);
        let o = Point3::new(x - 50.0, y, 300.0);
        let d = Vector3::new(0.3, 0.1, -1.0);
        hits += stock.cast_ray(&o, &d, 1000.0).is_some() as usize;
    }
    let ray_us = frame.elapsed().as_secs_f64() * 10.0;
    println!(
        "dexel stock {edge}×{edge}×60 mm at 0.1 mm: {nx}×{ny} dexels, {mem_mb:.1} MB, built in {build_s:.2} s; \
         {} moves ({} segments, {} dexel tests) cut in {cut_s:.2} s, removed {removed:.0} mm³; \
         ray cast {ray_us:.2} µs each ({hits} hits of 100000); \
         a dense voxel grid at 0.1 mm would be {} cells ({:.0} MB as bits)",
        program.len(),
        stats.segments,
        stats.column_tests,
        (nx * ny) as f64 * 600.0,
        (nx * ny) as f64 * 600.0 / 8e6,
    );
    assert!(program.len() >= moves_wanted * 9 / 10);
    // Every raster row clears a 6 mm band 0.3 mm deep; rows overlap.
    let want = edge * edge * 0.3;
    assert!(
        removed > 0.95 * want && removed < 1.1 * want,
        "removed {removed} vs {want}"
    );
    assert!(mem_mb < 200.0, "memory {mem_mb} MB");
}

#[test]
fn the_scanner_sees_a_stock_as_it_sees_the_mesh() {
    use mend_geometry::synth::scan::{default_scene, simulate_view, PosedScene, ScannerModel};
    use mend_geometry::synth::{DamagedPart, PointTruth};

    let nominal = PartKind::Die.nominal();
    let mut scene = default_scene(DamagedPart::new(nominal.clone(), Vec::new()).expect("part"));
    // A narrow field on the part (about 0.6 mm between rays at 500 mm).
    let scanner = ScannerModel {
        columns: 200,
        rows: 160,
        horizontal_fov_deg: 14.0,
        vertical_fov_deg: 11.0,
        ..ScannerModel::default()
    }
    .noiseless();
    let (a, b) = (60.0, -20.0);
    let from_mesh = simulate_view(&scene, &scanner, a, b, 7).expect("mesh view");
    let mut in_machine = nominal.clone();
    for v in &mut in_machine.vertices {
        *v = scene.machine_from_nominal * *v;
    }
    let stock = Stock::from_mesh(&in_machine, &StockConfig::default()).expect("stock");
    scene.stock = Some(std::sync::Arc::new(stock));
    let from_stock = simulate_view(&scene, &scanner, a, b, 7).expect("stock view");
    let on_part = |v: &mend_geometry::synth::scan::SimView| {
        v.truth
            .iter()
            .filter(|t| matches!(t, PointTruth::Part { .. }))
            .count()
    };
    let (n_mesh, n_stock) = (on_part(&from_mesh), on_part(&from_stock));
    assert!(n_mesh > 1000, "{n_mesh} part points");
    assert!(
        (n_mesh as f64 - n_stock as f64).abs() / (n_mesh as f64) < 0.05,
        "mesh {n_mesh} vs stock {n_stock} part points"
    );
    // Every point of the stock's rendering lies on the part's surface, to
    // the dexel spacing.
    let posed = PosedScene::new(&scene, a, b);
    let mut worst: f64 = 0.0;
    for (p, t) in from_stock
        .cloud_in_scanner
        .points
        .iter()
        .zip(&from_stock.truth)
    {
        if matches!(t, PointTruth::Part { .. }) {
            let q = posed.nominal_from_scanner * p;
            worst = worst.max(scene.part.distance_to_nominal_surface(&q));
        }
    }
    assert!(
        worst <= 0.1 + 1e-6,
        "worst point {worst} mm off the surface"
    );
}

#[test]
fn a_move_made_with_the_table_turned_cuts_the_turned_stock() {
    use mend_geometry::kinematics::TableKinematics;

    // A block on the yaw axis; the machine cuts a slot along machine x
    // with the table yawed 90°, which is a slot along y of the stock.
    let table = TableKinematics::default();
    let c = table.yaw_axis_point;
    let mut mesh = TriMesh::cuboid(Vector3::new(40.0, 40.0, 20.0));
    for v in &mut mesh.vertices {
        *v += Vector3::new(c.x - 20.0, c.y - 20.0, c.z);
    }
    let mut stock = Stock::from_mesh(&mesh, &StockConfig::default()).expect("stock");
    let stock_from_machine = table.posed_from_home(90.0, 0.0).inverse();
    let top = c.z + 20.0;
    let m = ToolMove::line(
        Point3::new(c.x - 30.0, c.y + 5.0, top - 1.0),
        Point3::new(c.x + 30.0, c.y + 5.0, top - 1.0),
    )
    .transformed(&stock_from_machine);
    stock.cut(&Cutter::flat(4.0, 15.0), &[m]).expect("cut");
    let depth_at = |x: f64, y: f64| top - down(&stock, x, y).expect("hit").0;
    // Machine y = c.y + 5 at yaw 90° is stock x = c.x + 5 (yaw turns +x
    // onto +y), or c.x − 5 for the opposite sense: one of them is cut, all
    // along y.
    let (plus, minus) = (
        depth_at(c.x + 5.0, c.y + 12.0),
        depth_at(c.x - 5.0, c.y + 12.0),
    );
    assert!(
        ((plus - 1.0).abs() < 1e-3) ^ ((minus - 1.0).abs() < 1e-3),
        "cut depths {plus} / {minus}"
    );
    let x_cut = if (plus - 1.0).abs() < 1e-3 {
        c.x + 5.0
    } else {
        c.x - 5.0
    };
    assert!((depth_at(x_cut, c.y - 12.0) - 1.0).abs() < 1e-3);
    // Not along the machine's x in the stock.
    assert!(depth_at(c.x + 12.0, c.y + 5.0).abs() < 1e-3);
}
