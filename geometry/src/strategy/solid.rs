//! Exact mesh booleans through Manifold (the pure-Rust port of Manifold 3.5,
//! crate `manifold-rust`): guaranteed-manifold results, symbolic
//! perturbation for coplanar and coincident faces, so the prepared part and
//! the deposit are closed and their volumes add up to the nominal's.

use std::collections::HashMap;

use manifold_rust::manifold::Manifold;
use manifold_rust::types::{Error as ManifoldError, MeshGL64};

use super::{HeightField, StrategyError};
use crate::math::{Isometry3, Point3};
use crate::mesh::TriMesh;

/// A solid with the id its own faces carry through booleans.
#[derive(Clone)]
pub(crate) struct Solid {
    manifold: Manifold,
    id: u32,
}

fn status_error(what: &str, status: ManifoldError) -> StrategyError {
    StrategyError::Boolean {
        what: what.to_string(),
        status: format!("{status:?}"),
    }
}

impl Solid {
    pub fn from_mesh(mesh: &TriMesh, what: &str) -> Result<Solid, StrategyError> {
        let id = Manifold::reserve_ids(1);
        let gl = MeshGL64 {
            num_prop: 3,
            vert_properties: mesh.vertices.iter().flat_map(|p| [p.x, p.y, p.z]).collect(),
            tri_verts: mesh
                .triangles
                .iter()
                .flat_map(|t| t.map(u64::from))
                .collect(),
            run_original_id: vec![id],
            ..MeshGL64::default()
        };
        let manifold = Manifold::from_mesh_gl64(&gl);
        match manifold.status() {
            ManifoldError::NoError => Ok(Solid { manifold, id }),
            status => Err(status_error(what, status)),
        }
    }

    /// The closed envelope solid of a floor (see [`HeightField::solid_mesh`]).
    pub fn envelope(
        floor: &HeightField,
        machine_from_tool: &Isometry3,
    ) -> Result<Solid, StrategyError> {
        Solid::from_mesh(&floor.solid_mesh(machine_from_tool), "envelope")
    }

    pub fn volume(&self) -> f64 {
        self.manifold.volume()
    }

    pub fn intersection(&self, other: &Solid) -> Solid {
        Solid {
            manifold: self.manifold.intersection(&other.manifold),
            id: self.id,
        }
    }

    pub fn difference(&self, other: &Solid) -> Solid {
        Solid {
            manifold: self.manifold.difference(&other.manifold),
            id: self.id,
        }
    }

    pub fn union_all(solids: &[&Solid]) -> Solid {
        let all: Vec<Manifold> = solids.iter().map(|s| s.manifold.clone()).collect();
        Solid {
            manifold: Manifold::batch_boolean(&all, manifold_rust::types::OpType::Add),
            id: solids.first().map_or(0, |s| s.id),
        }
    }

    /// The two share volume (more than rounding: 1e-3 mm³).
    pub fn overlaps(&self, other: &Solid) -> bool {
        let (a, b) = (self.manifold.bounding_box(), other.manifold.bounding_box());
        let apart = (0..3).any(|k| a.max[k] < b.min[k] || b.max[k] < a.min[k]);
        if apart || self.manifold.is_empty() || other.manifold.is_empty() {
            return false;
        }
        self.manifold.intersection(&other.manifold).volume() > 1e-3
    }

    /// The indexed mesh (vertices shared, so it is watertight when the
    /// solid is), and per triangle the id of the input solid it lies on.
    pub fn to_mesh_with_origin(&self) -> (TriMesh, Vec<u32>) {
        let gl = self.manifold.get_mesh_gl64(-1);
        let np = (gl.num_prop as usize).max(3);
        let n_vert = gl.vert_properties.len() / np;
        let mut vertices: Vec<Point3> = (0..n_vert)
            .map(|v| {
                let p = &gl.vert_properties[v * np..v * np + 3];
                Point3::new(p[0], p[1], p[2])
            })
            .collect();
        // Vertices split for properties are merged back (positions only here).
        let mut merge: HashMap<u64, u64> = HashMap::new();
        for (from, to) in gl.merge_from_vert.iter().zip(&gl.merge_to_vert) {
            merge.insert(*from, *to);
        }
        let triangles: Vec<[u32; 3]> = gl
            .tri_verts
            .chunks_exact(3)
            .map(|t| {
                let f = |v: u64| *merge.get(&v).unwrap_or(&v) as u32;
                [f(t[0]), f(t[1]), f(t[2])]
            })
            .collect();
        let mut origin = vec![u32::MAX; triangles.len()];
        let runs = gl.run_original_id.len();
        for r in 0..runs {
            let start = gl.run_index.get(r).map_or(0, |&v| v as usize / 3);
            let end = gl
                .run_index
                .get(r + 1)
                .map_or(triangles.len(), |&v| v as usize / 3);
            for o in origin.iter_mut().take(end.min(triangles.len())).skip(start) {
                *o = gl.run_original_id[r];
            }
        }
        let mut mesh = TriMesh {
            vertices: std::mem::take(&mut vertices),
            triangles,
        };
        if !gl.merge_from_vert.is_empty() {
            mesh.remove_unreferenced_vertices();
        }
        (mesh, origin)
    }

    pub fn to_mesh(&self) -> TriMesh {
        self.to_mesh_with_origin().0
    }

    /// The triangles of this solid that lie on faces of `source`.
    pub fn faces_from(&self, source: &Solid) -> Vec<[Point3; 3]> {
        let (mesh, origin) = self.to_mesh_with_origin();
        (0..mesh.triangles.len())
            .filter(|&t| origin[t] == source.id)
            .map(|t| mesh.corners(t))
            .collect()
    }
}

/// Checks the nominal and closes small holes (open edges in CAD exports):
/// each boundary loop of at most `max_hole_edges` edges is filled with a fan
/// from its centroid; an inside-out nominal is turned the right way out.
/// Returns the mesh and what was done to it.
pub fn prepare_nominal(
    mesh: &TriMesh,
    max_hole_edges: usize,
) -> Result<(TriMesh, Vec<String>), StrategyError> {
    let mut mesh = mesh.clone();
    let mut notes = Vec::new();
    if !mesh.max_index_ok() || mesh.triangles.is_empty() {
        return Err(StrategyError::NominalEmpty { volume_mm3: 0.0 });
    }
    let not_closed = |t: crate::mesh::Topology| StrategyError::NominalNotClosed {
        boundary_edges: t.boundary_edges,
        non_manifold_edges: t.non_manifold_edges,
        misoriented_edges: t.misoriented_edges,
        max_hole_edges,
    };
    let topology = mesh.topology();
    if topology.boundary_edges > 0 && max_hole_edges > 0 {
        let filled = fill_holes(&mut mesh, max_hole_edges);
        if filled > 0 {
            notes.push(format!(
                "closed {filled} hole(s) of at most {max_hole_edges} edges ({} open edges)",
                topology.boundary_edges
            ));
        }
    }
    let topology = mesh.topology();
    if !topology.is_watertight() {
        return Err(not_closed(topology));
    }
    let volume = mesh.signed_volume();
    if !volume.is_finite() || volume.abs() < 1e-9 {
        return Err(StrategyError::NominalEmpty { volume_mm3: volume });
    }
    if volume < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        notes.push("the nominal was inside out; its triangles were reversed".into());
    }
    Ok((mesh, notes))
}

/// Fills boundary loops of at most `max_edges` edges; returns how many.
fn fill_holes(mesh: &mut TriMesh, max_edges: usize) -> usize {
    let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
    for &[a, b, c] in &mesh.triangles {
        for e in [(a, b), (b, c), (c, a)] {
            *directed.entry(e).or_insert(0) += 1;
        }
    }
    // Boundary half-edges a→b (no b→a): a hole's rim, traversed as its
    // triangles traverse it.
    let mut next: HashMap<u32, Vec<u32>> = HashMap::new();
    for &(a, b) in directed.keys() {
        if !directed.contains_key(&(b, a)) {
            next.entry(a).or_default().push(b);
        }
    }
    let mut used: HashMap<u32, bool> = HashMap::new();
    let mut starts: Vec<u32> = next.keys().copied().collect();
    starts.sort_unstable();
    let mut filled = 0;
    for start in starts {
        if used.contains_key(&start) {
            continue;
        }
        let mut loop_ = vec![start];
        let mut ok = true;
        let mut v = start;
        loop {
            let outs = match next.get(&v) {
                Some(o) if o.len() == 1 => o[0],
                _ => {
                    ok = false;
                    break;
                }
            };
            if outs == start {
                break;
            }
            if loop_.len() > max_edges || loop_.contains(&outs) {
                ok = false;
                break;
            }
            loop_.push(outs);
            v = outs;
        }
        for &u in &loop_ {
            used.insert(u, true);
        }
        if !ok || loop_.len() < 3 || loop_.len() > max_edges {
            continue;
        }
        let centroid = loop_.iter().fold(crate::math::Vector3::zeros(), |acc, &i| {
            acc + mesh.vertices[i as usize].coords
        }) / loop_.len() as f64;
        let c = mesh.vertices.len() as u32;
        mesh.vertices.push(Point3::from(centroid));
        for k in 0..loop_.len() {
            let (a, b) = (loop_[k], loop_[(k + 1) % loop_.len()]);
            mesh.triangles.push([b, a, c]);
        }
        filled += 1;
    }
    filled
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::parts::die;

    #[test]
    fn a_die_with_a_missing_triangle_is_closed_again() {
        let whole = die(40.0).expect("die");
        let mut open = whole.clone();
        open.triangles.remove(3);
        assert!(!open.topology().is_watertight());
        let (fixed, notes) = prepare_nominal(&open, 8).expect("small hole");
        assert!(fixed.topology().is_watertight());
        assert!(!notes.is_empty());
        let rel = (fixed.signed_volume() - whole.signed_volume()).abs() / whole.signed_volume();
        assert!(rel < 1e-9, "{rel}");
    }

    #[test]
    fn an_open_nominal_is_rejected_with_its_edge_counts() {
        let mut open = die(40.0).expect("die");
        open.triangles.remove(3);
        let err = prepare_nominal(&open, 0).unwrap_err();
        assert!(matches!(
            err,
            StrategyError::NominalNotClosed {
                boundary_edges: 3,
                ..
            }
        ));
        assert!(err.to_string().contains("repair the STL"), "{err}");
    }

    #[test]
    fn inside_out_is_turned_round() {
        let mut m = die(40.0).expect("die");
        for t in &mut m.triangles {
            t.swap(1, 2);
        }
        let (fixed, _) = prepare_nominal(&m, 0).expect("flipped");
        assert!(fixed.signed_volume() > 0.0);
    }

    #[test]
    fn booleans_balance() {
        let a = die(40.0).expect("die");
        let mut b = die(20.0).expect("die");
        for p in &mut b.vertices {
            *p += crate::math::Vector3::new(15.0, 5.0, 30.0);
        }
        let sa = Solid::from_mesh(&a, "a").expect("a");
        let sb = Solid::from_mesh(&b, "b").expect("b");
        let inter = sa.intersection(&sb);
        let diff = sa.difference(&sb);
        let rel = (inter.volume() + diff.volume() - sa.volume()).abs() / sa.volume();
        assert!(rel < 1e-9, "{rel}");
        assert!(inter.volume() > 0.0);
        let (mesh, origin) = inter.to_mesh_with_origin();
        assert!(mesh.topology().is_watertight());
        assert!(origin.contains(&sb.id) && origin.contains(&sa.id));
        assert!(sa.overlaps(&sb));
    }
}
