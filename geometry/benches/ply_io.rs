//! Reads and writes a 3.2-million-point binary PLY with normals, colour and
//! confidence: the size of one full PhoXi frame. Goal (issue 2): read ≤ 0.4 s,
//! write ≤ 0.3 s on the 2-core reference machine, peak memory of a read
//! ≤ 1.5× the decoded arrays (measured with a counting allocator below).
//!
//! `MENDCELL_BENCH_POINTS` overrides the size (CI runs a small one).

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use mend_geometry::io::{read_ply_file, write_ply_file, PlyWriteOptions};
use mend_geometry::math::{Point3, Vector3};
use mend_geometry::PointCloud;

/// Tracks live and peak heap bytes.
struct CountingAllocator;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size > layout.size() {
                let live = LIVE.fetch_add(new_size - layout.size(), Ordering::Relaxed) + new_size
                    - layout.size();
                PEAK.fetch_max(live, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn frame(n: usize) -> PointCloud {
    // A wavy 2 m² sheet seen by the scanner: realistic value ranges, no two
    // points alike (so nothing compresses or caches unrealistically).
    let side = (n as f64).sqrt().ceil() as usize;
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        normals: Some(Vec::with_capacity(n)),
        colors: Some(Vec::with_capacity(n)),
        alpha: None,
        confidence: Some(Vec::with_capacity(n)),
    };
    for i in 0..n {
        let (u, v) = ((i % side) as f64 * 0.25, (i / side) as f64 * 0.25);
        let z = 400.0 + 3.0 * (u * 0.05).sin() * (v * 0.03).cos();
        // The scanner writes f32: quantise like it does.
        let q = |v: f64| v as f32 as f64;
        cloud
            .points
            .push(Point3::new(q(u - 250.0), q(v - 250.0), q(z)));
        let n = Vector3::new(-0.15 * (u * 0.05).cos(), 0.09 * (v * 0.03).sin(), 1.0).normalize();
        cloud.normals.as_mut().unwrap().push(n.map(q));
        cloud
            .colors
            .as_mut()
            .unwrap()
            .push([(i % 251) as u8, (i % 241) as u8, (i % 239) as u8]);
        cloud
            .confidence
            .as_mut()
            .unwrap()
            .push((i % 1000) as f32 / 1000.0);
    }
    cloud
}

fn ply_io(c: &mut Criterion) {
    let n: usize = std::env::var("MENDCELL_BENCH_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3_200_000);
    let dir = tempfile::tempdir().expect("temporary directory");
    let path = dir.path().join("frame.ply");
    let cloud = frame(n);
    let options = PlyWriteOptions::default();
    write_ply_file(&path, &cloud, &[], &options).expect("write the frame");
    let file_bytes = std::fs::metadata(&path).expect("frame written").len();

    // Peak heap of one read, above what was live before it.
    let before = LIVE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let decoded = read_ply_file(&path).expect("read the frame");
    let peak = PEAK.load(Ordering::Relaxed) - before;
    let arrays = decoded.cloud.decoded_bytes();
    assert!(decoded.cloud == cloud, "the frame must read back exactly");
    eprintln!(
        "ply_io: {n} points, file {:.1} MB, decoded arrays {:.1} MB, peak heap during read {:.1} MB = {:.2}x the arrays (goal <= 1.5x)",
        file_bytes as f64 / 1e6,
        arrays as f64 / 1e6,
        peak as f64 / 1e6,
        peak as f64 / arrays as f64
    );
    drop(decoded);

    let mut group = c.benchmark_group("ply_io");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(8));
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function(format!("read_binary_le_{n}_points"), |b| {
        b.iter(|| black_box(read_ply_file(&path).expect("read")))
    });
    let out = dir.path().join("out.ply");
    group.bench_function(format!("write_binary_le_{n}_points"), |b| {
        b.iter(|| write_ply_file(&out, black_box(&cloud), &[], &options).expect("write"))
    });
    group.finish();
}

criterion_group!(benches, ply_io);
criterion_main!(benches);
