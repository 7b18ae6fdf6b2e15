//! Indexed triangle meshes: vertex welding for STL soups, topology checks
//! (closed, manifold, consistently oriented) and enclosed volume.

use std::collections::HashMap;

use crate::math::{Aabb, Point3, Vector3};

/// An indexed triangle mesh in millimetres. Triangles are counter-clockwise
/// seen from outside (outward normals by the right-hand rule).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<Point3>,
    pub triangles: Vec<[u32; 3]>,
}

/// What welding a triangle soup did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WeldStats {
    /// Corners in the soup (3 per triangle).
    pub corners: usize,
    /// Distinct vertices after welding.
    pub vertices: usize,
    /// Triangles dropped because welding collapsed two of their corners.
    pub degenerate_dropped: usize,
}

/// Edge-based topology of a mesh.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Topology {
    /// Undirected edges.
    pub edges: usize,
    /// Edges used by one triangle only (holes, open CAD exports).
    pub boundary_edges: usize,
    /// Edges used by more than two triangles.
    pub non_manifold_edges: usize,
    /// Edges shared by two triangles that traverse them the same way
    /// (inconsistent winding).
    pub misoriented_edges: usize,
    /// Triangles with a repeated vertex index.
    pub degenerate_triangles: usize,
}

impl Topology {
    /// Closed, 2-manifold and consistently oriented: the mesh bounds a volume.
    pub fn is_watertight(&self) -> bool {
        self.edges > 0
            && self.boundary_edges == 0
            && self.non_manifold_edges == 0
            && self.misoriented_edges == 0
            && self.degenerate_triangles == 0
    }
}

/// The 12 triangles of the closed box [0, size.x] × [0, size.y] ×
/// [0, size.z] (mm), wound counter-clockwise seen from outside.
pub fn box_soup(size: Vector3) -> Vec<[Point3; 3]> {
    let p = |x: f64, y: f64, z: f64| Point3::new(x * size.x, y * size.y, z * size.z);
    let quads = [
        // -z, +z, -y, +y, -x, +x faces
        [p(0., 0., 0.), p(0., 1., 0.), p(1., 1., 0.), p(1., 0., 0.)],
        [p(0., 0., 1.), p(1., 0., 1.), p(1., 1., 1.), p(0., 1., 1.)],
        [p(0., 0., 0.), p(1., 0., 0.), p(1., 0., 1.), p(0., 0., 1.)],
        [p(0., 1., 0.), p(0., 1., 1.), p(1., 1., 1.), p(1., 1., 0.)],
        [p(0., 0., 0.), p(0., 0., 1.), p(0., 1., 1.), p(0., 1., 0.)],
        [p(1., 0., 0.), p(1., 1., 0.), p(1., 1., 1.), p(1., 0., 1.)],
    ];
    quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect()
}

impl TriMesh {
    /// The closed box of [`box_soup`] as a mesh (8 vertices, 12 faces).
    pub fn cuboid(size: Vector3) -> TriMesh {
        TriMesh::weld(&box_soup(size), 0.0).0
    }

    /// Welds a triangle soup: corners closer than `tolerance_mm` become one
    /// vertex (the first one seen keeps its exact coordinates, so welding is
    /// idempotent and a written mesh re-reads to the same vertices).
    /// `tolerance_mm == 0` merges bit-identical corners only.
    pub fn weld(soup: &[[Point3; 3]], tolerance_mm: f64) -> (TriMesh, WeldStats) {
        let mut welder = Welder::new(tolerance_mm);
        let mut triangles = Vec::with_capacity(soup.len());
        let mut degenerate_dropped = 0;
        for tri in soup {
            let idx = [
                welder.index_of(tri[0]),
                welder.index_of(tri[1]),
                welder.index_of(tri[2]),
            ];
            if idx[0] == idx[1] || idx[1] == idx[2] || idx[0] == idx[2] {
                degenerate_dropped += 1;
            } else {
                triangles.push(idx);
            }
        }
        let mut mesh = TriMesh {
            vertices: welder.vertices,
            triangles,
        };
        if degenerate_dropped > 0 {
            // A dropped triangle may have been the only user of a vertex.
            mesh.remove_unreferenced_vertices();
        }
        let stats = WeldStats {
            corners: soup.len() * 3,
            vertices: mesh.vertices.len(),
            degenerate_dropped,
        };
        (mesh, stats)
    }

    pub fn bounding_box(&self) -> Option<Aabb> {
        Aabb::from_points(&self.vertices)
    }

    /// Drops vertices no triangle uses and numbers the rest in order of first
    /// use by the triangles: the order a re-read of the written mesh gives.
    pub fn remove_unreferenced_vertices(&mut self) {
        let mut new_index = vec![u32::MAX; self.vertices.len()];
        let mut kept = Vec::with_capacity(self.vertices.len());
        for t in &mut self.triangles {
            for i in t.iter_mut() {
                let slot = &mut new_index[*i as usize];
                if *slot == u32::MAX {
                    *slot = kept.len() as u32;
                    kept.push(self.vertices[*i as usize]);
                }
                *i = *slot;
            }
        }
        self.vertices = kept;
    }

    /// The corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [Point3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Unit normal of triangle `t` (zero for a degenerate triangle).
    pub fn triangle_normal(&self, t: usize) -> Vector3 {
        let [a, b, c] = self.corners(t);
        (b - a)
            .cross(&(c - a))
            .try_normalize(0.0)
            .unwrap_or_else(Vector3::zeros)
    }

    pub fn topology(&self) -> Topology {
        // Per undirected edge: how often it is traversed low→high and high→low.
        let mut edges: HashMap<u64, (u32, u32)> = HashMap::with_capacity(self.triangles.len() * 2);
        let mut degenerate_triangles = 0;
        for &[a, b, c] in &self.triangles {
            if a == b || b == c || a == c {
                degenerate_triangles += 1;
                continue;
            }
            for (from, to) in [(a, b), (b, c), (c, a)] {
                let key = (u64::from(from.min(to)) << 32) | u64::from(from.max(to));
                let entry = edges.entry(key).or_insert((0, 0));
                if from < to {
                    entry.0 += 1;
                } else {
                    entry.1 += 1;
                }
            }
        }
        let mut topology = Topology {
            edges: edges.len(),
            degenerate_triangles,
            ..Default::default()
        };
        for &(forward, backward) in edges.values() {
            match forward + backward {
                1 => topology.boundary_edges += 1,
                2 if forward != 1 => topology.misoriented_edges += 1,
                2 => {}
                _ => topology.non_manifold_edges += 1,
            }
        }
        topology
    }

    /// Signed enclosed volume in mm³ (divergence theorem, summed about the
    /// centroid of the vertices for precision). Positive for outward
    /// normals; meaningful only for a watertight mesh.
    pub fn signed_volume(&self) -> f64 {
        if self.vertices.is_empty() {
            return 0.0;
        }
        let centroid = self
            .vertices
            .iter()
            .fold(Vector3::zeros(), |acc, p| acc + p.coords)
            / self.vertices.len() as f64;
        let mut six_volume = 0.0;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.corners(t);
            let (a, b, c) = (
                a.coords - centroid,
                b.coords - centroid,
                c.coords - centroid,
            );
            six_volume += a.dot(&b.cross(&c));
        }
        six_volume / 6.0
    }

    /// Surface area in mm².
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                (b - a).cross(&(c - a)).norm() / 2.0
            })
            .sum()
    }

    /// Checks that every index refers to a vertex.
    pub fn max_index_ok(&self) -> bool {
        let n = self.vertices.len();
        self.triangles
            .iter()
            .all(|t| t.iter().all(|&i| (i as usize) < n))
    }
}

/// Hash-grid welder: a corner is merged with an earlier vertex within the
/// tolerance found in its own or a neighbouring grid cell (cells are one
/// tolerance wide, so the 27-cell neighbourhood contains every candidate).
struct Welder {
    tolerance_sq: f64,
    inv_cell: f64,
    exact: HashMap<[u64; 3], u32>,
    grid: HashMap<[i64; 3], Vec<u32>>,
    vertices: Vec<Point3>,
}

impl Welder {
    fn new(tolerance_mm: f64) -> Self {
        let tolerance = if tolerance_mm.is_finite() && tolerance_mm > 0.0 {
            tolerance_mm
        } else {
            0.0
        };
        Welder {
            tolerance_sq: tolerance * tolerance,
            inv_cell: if tolerance > 0.0 {
                1.0 / tolerance
            } else {
                0.0
            },
            exact: HashMap::new(),
            grid: HashMap::new(),
            vertices: Vec::new(),
        }
    }

    fn cell(&self, p: &Point3) -> [i64; 3] {
        // `as` saturates for out-of-range values, so huge coordinates cannot panic.
        [
            (p.x * self.inv_cell).floor() as i64,
            (p.y * self.inv_cell).floor() as i64,
            (p.z * self.inv_cell).floor() as i64,
        ]
    }

    fn index_of(&mut self, p: Point3) -> u32 {
        if self.inv_cell == 0.0 {
            let key = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
            let next = self.vertices.len() as u32;
            let index = *self.exact.entry(key).or_insert(next);
            if index == next {
                self.vertices.push(p);
            }
            return index;
        }
        let cell = self.cell(&p);
        for dx in -1..=1i64 {
            for dy in -1..=1i64 {
                for dz in -1..=1i64 {
                    let key = [
                        cell[0].saturating_add(dx),
                        cell[1].saturating_add(dy),
                        cell[2].saturating_add(dz),
                    ];
                    if let Some(candidates) = self.grid.get(&key) {
                        for &i in candidates {
                            if (self.vertices[i as usize] - p).norm_squared() <= self.tolerance_sq {
                                return i;
                            }
                        }
                    }
                }
            }
        }
        let index = self.vertices.len() as u32;
        self.vertices.push(p);
        self.grid.entry(cell).or_default().push(index);
        index
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cube, 12 outward-facing triangles, as a soup.
    pub(crate) fn cube_soup(size: f64) -> Vec<[Point3; 3]> {
        box_soup(Vector3::new(size, size, size))
    }

    #[test]
    fn welded_cube_is_watertight_with_its_volume() {
        let (mesh, stats) = TriMesh::weld(&cube_soup(10.0), 0.0);
        assert_eq!(stats.vertices, 8);
        assert_eq!(mesh.triangles.len(), 12);
        let topo = mesh.topology();
        assert!(topo.is_watertight(), "{topo:?}");
        assert_eq!(topo.edges, 18);
        assert!((mesh.signed_volume() - 1000.0).abs() < 1e-9);
        assert!((mesh.area() - 600.0).abs() < 1e-9);
    }

    #[test]
    fn tolerance_welds_near_corners_and_drops_collapsed_triangles() {
        let mut soup = cube_soup(10.0);
        // Nudge one corner by less than the tolerance.
        soup[0][0].x += 4e-4;
        let (mesh, _) = TriMesh::weld(&soup, 1e-3);
        assert_eq!(mesh.vertices.len(), 8);
        assert!(mesh.topology().is_watertight());
        // Without tolerance the nudged corner opens the mesh.
        let (open, _) = TriMesh::weld(&soup, 0.0);
        assert_eq!(open.vertices.len(), 9);
        assert!(open.topology().boundary_edges > 0);
        // A sliver thinner than the tolerance collapses and is dropped.
        let sliver = [[
            Point3::new(0., 0., 0.),
            Point3::new(1., 0., 0.),
            Point3::new(0.5, 1e-5, 0.),
        ]];
        let (mesh, stats) = TriMesh::weld(&sliver, 1e-3);
        assert_eq!(stats.degenerate_dropped, 0, "corners are 0.5 mm apart");
        let tiny = [[
            Point3::new(0., 0., 0.),
            Point3::new(1e-5, 0., 0.),
            Point3::new(0.5, 0.5, 0.),
        ]];
        let (m2, stats) = TriMesh::weld(&tiny, 1e-3);
        assert_eq!(stats.degenerate_dropped, 1);
        assert!(m2.triangles.is_empty());
        assert_eq!(mesh.triangles.len(), 1);
    }

    #[test]
    fn flipped_triangle_and_missing_face_are_detected() {
        let (mut mesh, _) = TriMesh::weld(&cube_soup(1.0), 0.0);
        mesh.triangles[0].swap(1, 2);
        let topo = mesh.topology();
        assert!(!topo.is_watertight());
        assert!(topo.misoriented_edges > 0);
        mesh.triangles.remove(0);
        let topo = mesh.topology();
        assert_eq!(topo.boundary_edges, 3);
    }
}
