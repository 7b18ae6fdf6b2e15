#![no_main]
//! Any bytes into the PLY reader: an error is fine, a panic, hang or huge
//! allocation is a bug. Also re-writes whatever loads and checks it re-reads.
use libfuzzer_sys::fuzz_target;
use mend_geometry::io::{read_ply, write_ply, PlyWriteOptions};

fuzz_target!(|data: &[u8]| {
    // With and without a known size: the size bound is a second code path.
    let _ = read_ply(data, None, "fuzz");
    if let Ok(ply) = read_ply(data, Some(data.len() as u64), "fuzz") {
        let options = PlyWriteOptions {
            coordinate_type: ply.coordinate_type,
            ..PlyWriteOptions::default()
        };
        let mut out = Vec::new();
        write_ply(&mut out, &ply.cloud, &ply.triangles, &options, "fuzz").expect("a loaded file writes");
        let again = read_ply(&out[..], Some(out.len() as u64), "fuzz").expect("a written file re-reads");
        assert_eq!(again.cloud.len(), ply.cloud.len());
        assert_eq!(again.triangles, ply.triangles);
    }
});
