#![no_main]
//! Any bytes into the STL reader (both encodings, welding, topology).
use libfuzzer_sys::fuzz_target;
use mend_geometry::io::{parse_stl, write_stl, StlFormat};

fuzz_target!(|data: &[u8]| {
    if let Ok(stl) = parse_stl(data, "fuzz", 1e-5) {
        let _ = stl.mesh.topology();
        let _ = stl.mesh.signed_volume();
        let mut out = Vec::new();
        write_stl(&mut out, &stl.mesh, StlFormat::Binary, "fuzz").expect("a loaded mesh writes");
        let again = parse_stl(&out, "fuzz", 0.0).expect("a written mesh re-reads");
        assert_eq!(again.mesh.triangles.len(), stl.mesh.triangles.len());
    }
});
