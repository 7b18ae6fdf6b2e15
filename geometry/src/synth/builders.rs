//! Small mesh builders for the synthetic parts: planar faces with holes (ear
//! clipping with hole bridges), extrusions, lofts of stacked loops and
//! revolutions. They emit a triangle soup; [`weld`] turns it into an indexed
//! mesh. Shared corners are the same `Point3` values wherever they appear, so
//! welding joins them and the result is watertight.

use crate::math::{Point3, Vector3};
use crate::mesh::TriMesh;

type P2 = nalgebra::Point2<f64>;

/// Triangles in the making, each counter-clockwise seen from outside.
#[derive(Debug, Default)]
pub(crate) struct Soup(pub Vec<[Point3; 3]>);

impl Soup {
    pub(crate) fn tri(&mut self, a: Point3, b: Point3, c: Point3) {
        self.0.push([a, b, c]);
    }

    /// A planar quad `a b c d`, counter-clockwise from outside.
    pub(crate) fn quad(&mut self, a: Point3, b: Point3, c: Point3, d: Point3) {
        self.tri(a, b, c);
        self.tri(a, c, d);
    }

    /// A planar face whose outward normal is `normal`: `outer` is its boundary
    /// and `holes` are loops inside it. Loop orientation is fixed here, so
    /// callers may give them either way round.
    pub(crate) fn face(&mut self, normal: &Vector3, outer: &[Point3], holes: &[Vec<Point3>]) {
        let (eu, ev) = plane_basis(normal);
        let flat = |p: &Point3| P2::new(p.coords.dot(&eu), p.coords.dot(&ev));
        let mut points: Vec<Point3> = outer.to_vec();
        let outer2: Vec<P2> = outer.iter().map(flat).collect();
        let holes2: Vec<Vec<P2>> = holes.iter().map(|h| h.iter().map(flat).collect()).collect();
        for h in holes {
            points.extend_from_slice(h);
        }
        for [a, b, c] in triangulate(&outer2, &holes2) {
            self.tri(points[a], points[b], points[c]);
        }
    }

    /// Extrudes the region bounded by `outer` (minus `holes`) by `offset`:
    /// a base face, a cap face and the walls.
    pub(crate) fn extrude(&mut self, outer: &[Point3], holes: &[Vec<Point3>], offset: &Vector3) {
        let up = offset.normalize();
        // Walls are built from loops that run counter-clockwise about `up`
        // (outer) and clockwise (holes), so every wall faces away from material.
        let outer = oriented(outer, &up, true);
        let holes: Vec<Vec<Point3>> = holes.iter().map(|h| oriented(h, &up, false)).collect();
        let lift = |l: &[Point3]| l.iter().map(|p| p + offset).collect::<Vec<_>>();
        let outer_top = lift(&outer);
        let holes_top: Vec<Vec<Point3>> = holes.iter().map(|h| lift(h)).collect();
        self.face(&-up, &outer, &holes);
        self.face(&up, &outer_top, &holes_top);
        for (bottom, top) in
            std::iter::once((&outer, &outer_top)).chain(holes.iter().zip(&holes_top))
        {
            self.walls(bottom, top);
        }
    }

    /// Quads between two loops of equal length, `bottom[i]` joined to `top[i]`;
    /// outward when the loops run counter-clockwise about bottom→top.
    pub(crate) fn walls(&mut self, bottom: &[Point3], top: &[Point3]) {
        let n = bottom.len().min(top.len());
        for i in 0..n {
            let j = (i + 1) % n;
            self.quad(bottom[i], bottom[j], top[j], top[i]);
        }
    }
}

/// Welds the soup (bit-identical corners, plus a nanometre for safety).
pub(crate) fn weld(soup: Soup) -> TriMesh {
    TriMesh::weld(&soup.0, 1e-9).0
}

/// A loft through stacked loops (each counter-clockwise about +z, equal
/// length), closed by planar caps at the first and last loop.
pub(crate) fn loft(loops: &[Vec<Point3>]) -> TriMesh {
    let mut soup = Soup::default();
    if let (Some(first), Some(last)) = (loops.first(), loops.last()) {
        soup.face(&-Vector3::z(), first, &[]);
        soup.face(&Vector3::z(), last, &[]);
    }
    for pair in loops.windows(2) {
        soup.walls(&pair[0], &pair[1]);
    }
    weld(soup)
}

/// Revolves a profile of `(radius, z)` points about the z axis in `segments`
/// steps. The profile runs from the axis to the axis (first and last radius 0).
pub(crate) fn revolve(profile: &[(f64, f64)], segments: usize) -> TriMesh {
    let segments = segments.max(3);
    let rings: Vec<Vec<Point3>> = profile
        .iter()
        .map(|&(r, z)| {
            if r == 0.0 {
                vec![Point3::new(0.0, 0.0, z); segments]
            } else {
                (0..segments)
                    .map(|i| {
                        let theta = std::f64::consts::TAU * i as f64 / segments as f64;
                        Point3::new(r * theta.cos(), r * theta.sin(), z)
                    })
                    .collect()
            }
        })
        .collect();
    let mut soup = Soup::default();
    for pair in rings.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        for i in 0..segments {
            let j = (i + 1) % segments;
            // One convention for every band; welding turns the quads that
            // touch the axis into triangles. Orientation is fixed below.
            let (a0, a1, b1, b0) = (a[i], a[j], b[j], b[i]);
            if a0 != a1 {
                soup.tri(a0, a1, b1);
            }
            if b1 != b0 {
                soup.tri(a0, b1, b0);
            }
        }
    }
    let mut mesh = weld(soup);
    if mesh.signed_volume() < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
    }
    mesh
}

/// A loop reordered to run counter-clockwise (`ccw`) or clockwise about `up`.
fn oriented(points: &[Point3], up: &Vector3, ccw: bool) -> Vec<Point3> {
    let mut v = points.to_vec();
    if (newell_normal(points).dot(up) > 0.0) != ccw {
        v.reverse();
    }
    v
}

/// Area-weighted normal of a planar loop (its length is twice the area).
fn newell_normal(points: &[Point3]) -> Vector3 {
    let n = points.len();
    (0..n).fold(Vector3::zeros(), |acc, i| {
        acc + points[i].coords.cross(&points[(i + 1) % n].coords)
    })
}

/// An orthonormal (eu, ev) with eu × ev along `normal`.
fn plane_basis(normal: &Vector3) -> (Vector3, Vector3) {
    let n = normal.normalize();
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let eu = helper.cross(&n).normalize();
    let ev = n.cross(&eu);
    (eu, ev)
}

fn cross2(o: &P2, a: &P2, b: &P2) -> f64 {
    (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
}

fn signed_area2(l: &[P2]) -> f64 {
    let n = l.len();
    (0..n)
        .map(|i| l[i].x * l[(i + 1) % n].y - l[(i + 1) % n].x * l[i].y)
        .sum::<f64>()
        / 2.0
}

/// Triangulates a polygon with holes. Returns index triples, counter-
/// clockwise in the plane, into `outer ++ holes[0] ++ holes[1] ++ …`.
fn triangulate(outer: &[P2], holes: &[Vec<P2>]) -> Vec<[usize; 3]> {
    let mut pts: Vec<P2> = outer.to_vec();
    let mut poly: Vec<usize> = (0..outer.len()).collect();
    if signed_area2(outer) < 0.0 {
        poly.reverse();
    }
    let mut hole_loops: Vec<Vec<usize>> = Vec::new();
    for h in holes {
        let start = pts.len();
        pts.extend_from_slice(h);
        let mut idx: Vec<usize> = (start..start + h.len()).collect();
        if signed_area2(h) > 0.0 {
            idx.reverse();
        }
        hole_loops.push(idx);
    }
    // Bridge holes in from the right (as earcut does), rightmost first.
    let max_x = |l: &Vec<usize>| l.iter().map(|&i| pts[i].x).fold(f64::MIN, f64::max);
    hole_loops.sort_by(|a, b| max_x(b).total_cmp(&max_x(a)));
    for k in 0..hole_loops.len() {
        let hole = &hole_loops[k];
        let Some(m) = (0..hole.len()).max_by(|&a, &b| pts[hole[a]].x.total_cmp(&pts[hole[b]].x))
        else {
            continue;
        };
        let hm = pts[hole[m]];
        let mut edges: Vec<(usize, usize)> = Vec::new();
        let loop_edges = |l: &[usize], out: &mut Vec<(usize, usize)>| {
            for i in 0..l.len() {
                out.push((l[i], l[(i + 1) % l.len()]));
            }
        };
        loop_edges(&poly, &mut edges);
        for other in &hole_loops[k..] {
            loop_edges(other, &mut edges);
        }
        let mut best: Option<(usize, f64)> = None;
        for (pos, &j) in poly.iter().enumerate() {
            // A vertex already used by a bridge appears twice; skip it.
            if poly.iter().filter(|&&q| pts[q] == pts[j]).count() > 1 {
                continue;
            }
            let pj = pts[j];
            let blocked = edges.iter().any(|&(a, b)| {
                if a == j || b == j || a == hole[m] || b == hole[m] {
                    return false;
                }
                segments_touch(&hm, &pj, &pts[a], &pts[b])
            });
            let d = (pj - hm).norm_squared();
            if !blocked && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((pos, d));
            }
        }
        let Some((pos, _)) = best else { continue };
        let mut merged = Vec::with_capacity(poly.len() + hole.len() + 2);
        merged.extend_from_slice(&poly[..=pos]);
        merged.extend_from_slice(&hole[m..]);
        merged.extend_from_slice(&hole[..=m]);
        merged.extend_from_slice(&poly[pos..]);
        poly = merged;
    }
    ear_clip(&pts, poly)
}

/// Whether segments pq and ab intersect or touch.
fn segments_touch(p: &P2, q: &P2, a: &P2, b: &P2) -> bool {
    let d1 = cross2(a, b, p);
    let d2 = cross2(a, b, q);
    let d3 = cross2(p, q, a);
    let d4 = cross2(p, q, b);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    let on = |o: &P2, s: &P2, e: &P2, d: f64| {
        d == 0.0
            && o.x >= s.x.min(e.x)
            && o.x <= s.x.max(e.x)
            && o.y >= s.y.min(e.y)
            && o.y <= s.y.max(e.y)
    };
    on(p, a, b, d1) || on(q, a, b, d2) || on(a, p, q, d3) || on(b, p, q, d4)
}

fn ear_clip(pts: &[P2], mut poly: Vec<usize>) -> Vec<[usize; 3]> {
    let mut out = Vec::with_capacity(poly.len().saturating_sub(2));
    while poly.len() > 3 {
        let n = poly.len();
        let ear = (0..n).find(|&i| {
            let (a, b, c) = (poly[(i + n - 1) % n], poly[i], poly[(i + 1) % n]);
            let (pa, pb, pc) = (pts[a], pts[b], pts[c]);
            if cross2(&pa, &pb, &pc) <= 1e-12 {
                return false;
            }
            !poly.iter().any(|&k| {
                let pk = pts[k];
                if pk == pa || pk == pb || pk == pc {
                    return false;
                }
                cross2(&pa, &pb, &pk) >= 0.0
                    && cross2(&pb, &pc, &pk) >= 0.0
                    && cross2(&pc, &pa, &pk) >= 0.0
            })
        });
        let Some(i) = ear else {
            // Only degenerate (collinear) corners are left: nothing to fill.
            return out;
        };
        out.push([poly[(i + n - 1) % n], poly[i], poly[(i + 1) % n]]);
        poly.remove(i);
    }
    if poly.len() == 3 && cross2(&pts[poly[0]], &pts[poly[1]], &pts[poly[2]]) > 0.0 {
        out.push([poly[0], poly[1], poly[2]]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_with_a_hole_triangulates_to_its_area() {
        let outer = [
            P2::new(0.0, 0.0),
            P2::new(10.0, 0.0),
            P2::new(10.0, 10.0),
            P2::new(0.0, 10.0),
        ];
        let hole: Vec<P2> = (0..16)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / 16.0;
                P2::new(5.0 + 2.0 * t.cos(), 5.0 + 2.0 * t.sin())
            })
            .collect();
        let mut all = outer.to_vec();
        all.extend_from_slice(&hole);
        let tris = triangulate(&outer, std::slice::from_ref(&hole));
        let area: f64 = tris
            .iter()
            .map(|&[a, b, c]| cross2(&all[a], &all[b], &all[c]) / 2.0)
            .sum();
        let expected = 100.0 - signed_area2(&hole).abs();
        assert!((area - expected).abs() < 1e-9, "{area} vs {expected}");
        assert!(tris
            .iter()
            .all(|&[a, b, c]| cross2(&all[a], &all[b], &all[c]) > 0.0));
        // n + 2h - 2 + 2 triangles for one hole: 4 + 16 + 2 = 22 corners → 20.
        assert_eq!(tris.len(), 20);
    }
}
