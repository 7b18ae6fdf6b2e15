//! Nominal parts for the synthetic test cases: closed, outward-oriented meshes
//! in the nominal frame Fn (mm), resting on z = 0 (the base face sits on the
//! fixture plate), roughly centred on x = y = 0.

use std::f64::consts::{PI, TAU};

use super::builders::{self, Soup};
use super::SynthError;
use crate::math::{Point3, Vector3};
use crate::mesh::TriMesh;

/// Segments of the polygonal holes in the bracket.
pub const HOLE_SEGMENTS: usize = 32;
/// Segments of the revolved part.
pub const REVOLVE_SEGMENTS: usize = 64;

/// The parts the generator knows, with their dimensions fixed here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PartKind {
    /// 40 mm die with 2 mm chamfered top edges ([`die`]).
    Die,
    /// L angle bracket with one hole in each flange ([`bracket_with_holes`]).
    Bracket,
    /// Wedge tapering to a 2 mm thin edge ([`thin_walled_wedge`]).
    Wedge,
    /// Hub and shaft ([`revolved_part`]).
    Revolved,
}

/// Where on a part to put damage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SiteHint {
    /// The main upward face.
    TopFace,
    /// A vertical face.
    SideFace,
    /// An edge of the top (for the wedge: its thin edge).
    TopEdge,
    /// A vertical edge or a shoulder.
    SideEdge,
}

/// A point on the nominal surface (Fn, mm) with the outward direction there;
/// on an edge the normal bisects the two faces and `edge_direction` runs
/// along the edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Site {
    pub anchor: Point3,
    pub normal: Vector3,
    pub edge_direction: Option<Vector3>,
}

impl Site {
    fn face(anchor: Point3, normal: Vector3) -> Site {
        Site {
            anchor,
            normal: normal.normalize(),
            edge_direction: None,
        }
    }

    fn edge(anchor: Point3, normal: Vector3, direction: Vector3) -> Site {
        Site {
            anchor,
            normal: normal.normalize(),
            edge_direction: Some(direction.normalize()),
        }
    }
}

// Dimensions, mm. The sites below depend on them.
const DIE_EDGE: f64 = 40.0;
const BRACKET_LENGTH: f64 = 60.0; // x
const BRACKET_WIDTH: f64 = 40.0; // y
const BRACKET_THICKNESS: f64 = 6.0;
const BRACKET_HEIGHT: f64 = 50.0;
const BRACKET_HOLE_RADIUS: f64 = 5.0;
const BRACKET_BASE_HOLE_X: f64 = 8.0;
const BRACKET_UPRIGHT_HOLE_Z: f64 = 30.0;
const WEDGE_LENGTH: f64 = 50.0; // x
const WEDGE_WIDTH: f64 = 40.0; // y
const WEDGE_HEIGHT: f64 = 40.0; // at the thick end, x = -25
const WEDGE_THIN_EDGE: f64 = 2.0; // at x = +25
const HUB_RADIUS: f64 = 30.0;
const HUB_HEIGHT: f64 = 15.0;
const SHAFT_RADIUS: f64 = 12.0;
const SHAFT_TOP: f64 = 50.0;

impl PartKind {
    pub const ALL: [PartKind; 4] = [
        PartKind::Die,
        PartKind::Bracket,
        PartKind::Wedge,
        PartKind::Revolved,
    ];

    /// The name used on the command line and in truth files.
    pub fn name(self) -> &'static str {
        match self {
            PartKind::Die => "die",
            PartKind::Bracket => "bracket",
            PartKind::Wedge => "wedge",
            PartKind::Revolved => "revolved",
        }
    }

    pub fn from_name(name: &str) -> Option<PartKind> {
        PartKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The nominal mesh.
    pub fn nominal(self) -> TriMesh {
        match self {
            PartKind::Die => die_mesh(DIE_EDGE),
            PartKind::Bracket => bracket_with_holes(),
            PartKind::Wedge => thin_walled_wedge(),
            PartKind::Revolved => revolved_part(),
        }
    }

    /// The exact volume of the smooth part (round holes and a round hub), mm³.
    /// The meshes are polygonal, so they hold a little more (holes) or less
    /// (revolution): well under 0.5 %.
    pub fn analytic_volume_mm3(self) -> f64 {
        match self {
            PartKind::Die => die_volume_mm3(DIE_EDGE),
            PartKind::Bracket => {
                let profile = BRACKET_LENGTH * BRACKET_THICKNESS
                    + BRACKET_THICKNESS * (BRACKET_HEIGHT - BRACKET_THICKNESS);
                let hole = PI * BRACKET_HOLE_RADIUS.powi(2) * BRACKET_THICKNESS;
                profile * BRACKET_WIDTH - 2.0 * hole
            }
            PartKind::Wedge => (WEDGE_HEIGHT + WEDGE_THIN_EDGE) / 2.0 * WEDGE_LENGTH * WEDGE_WIDTH,
            PartKind::Revolved => {
                PI * (HUB_RADIUS.powi(2) * HUB_HEIGHT
                    + SHAFT_RADIUS.powi(2) * (SHAFT_TOP - HUB_HEIGHT))
            }
        }
    }

    /// A sensible damage site on this part (a point on the mesh surface).
    pub fn site(self, hint: SiteHint) -> Site {
        let s2 = std::f64::consts::FRAC_1_SQRT_2;
        match (self, hint) {
            (PartKind::Die, hint) => die_site(DIE_EDGE, hint),
            (PartKind::Bracket, SiteHint::TopFace) => {
                Site::face(Point3::new(20.0, 8.0, BRACKET_THICKNESS), Vector3::z())
            }
            (PartKind::Bracket, SiteHint::SideFace) => Site::face(
                Point3::new(-BRACKET_LENGTH / 2.0, 10.0, 18.0),
                -Vector3::x(),
            ),
            (PartKind::Bracket, SiteHint::TopEdge) => {
                let x = -BRACKET_LENGTH / 2.0 + BRACKET_THICKNESS;
                Site::edge(
                    Point3::new(x, 6.0, BRACKET_HEIGHT),
                    Vector3::new(s2, 0.0, s2),
                    Vector3::y(),
                )
            }
            (PartKind::Bracket, SiteHint::SideEdge) => Site::edge(
                Point3::new(-BRACKET_LENGTH / 2.0, -BRACKET_WIDTH / 2.0, 35.0),
                Vector3::new(-s2, -s2, 0.0),
                Vector3::z(),
            ),
            (PartKind::Wedge, SiteHint::TopFace) => {
                let n = wedge_slope_normal();
                // Midway up the slope, off-centre in y.
                let x = 0.0;
                let z = wedge_slope_z(x);
                Site::face(Point3::new(x, 6.0, z), n)
            }
            (PartKind::Wedge, SiteHint::SideFace) => {
                Site::face(Point3::new(-WEDGE_LENGTH / 2.0, 4.0, 18.0), -Vector3::x())
            }
            (PartKind::Wedge, SiteHint::TopEdge) => Site::edge(
                Point3::new(WEDGE_LENGTH / 2.0, 5.0, WEDGE_THIN_EDGE),
                Vector3::x() + wedge_slope_normal(),
                Vector3::y(),
            ),
            (PartKind::Wedge, SiteHint::SideEdge) => Site::edge(
                Point3::new(-WEDGE_LENGTH / 2.0, -WEDGE_WIDTH / 2.0, 20.0),
                Vector3::new(-s2, -s2, 0.0),
                Vector3::z(),
            ),
            (PartKind::Revolved, SiteHint::TopFace) => {
                Site::face(Point3::new(4.0, 3.0, SHAFT_TOP), Vector3::z())
            }
            (PartKind::Revolved, SiteHint::SideFace) => {
                // Mid-facet of the polygonal hub, where the mesh is exactly.
                let theta = -PI / 2.0 + PI / REVOLVE_SEGMENTS as f64;
                let r = HUB_RADIUS * (PI / REVOLVE_SEGMENTS as f64).cos();
                let radial = Vector3::new(theta.cos(), theta.sin(), 0.0);
                Site::face(Point3::from(radial * r) + Vector3::z() * 7.5, radial)
            }
            (PartKind::Revolved, SiteHint::TopEdge) => {
                // On a mesh vertex of the shaft's top rim (-y side).
                let theta = -PI / 2.0;
                let radial = Vector3::new(theta.cos(), theta.sin(), 0.0);
                Site::edge(
                    Point3::from(radial * SHAFT_RADIUS) + Vector3::z() * SHAFT_TOP,
                    radial + Vector3::z(),
                    Vector3::z().cross(&radial),
                )
            }
            (PartKind::Revolved, SiteHint::SideEdge) => {
                // The hub's shoulder rim, on a vertex.
                let theta = -PI / 2.0 + TAU * 4.0 / REVOLVE_SEGMENTS as f64;
                let radial = Vector3::new(theta.cos(), theta.sin(), 0.0);
                Site::edge(
                    Point3::from(radial * HUB_RADIUS) + Vector3::z() * HUB_HEIGHT,
                    radial + Vector3::z(),
                    Vector3::z().cross(&radial),
                )
            }
        }
    }
}

/// A block/die `edge_mm` on a side with its four top edges chamfered at 5 %
/// of the edge, centred on x = y = 0, base on z = 0.
pub fn die(edge_mm: f64) -> Result<TriMesh, SynthError> {
    if !(edge_mm.is_finite() && (1.0..=1000.0).contains(&edge_mm)) {
        return Err(SynthError::InvalidParameter {
            name: "die edge_mm",
            value: edge_mm,
            expected: "a length between 1 and 1000 mm",
        });
    }
    Ok(die_mesh(edge_mm))
}

fn die_chamfer(edge: f64) -> f64 {
    edge * 0.05
}

fn die_volume_mm3(edge: f64) -> f64 {
    let c = die_chamfer(edge);
    let top = edge - 2.0 * c;
    // A prism to the chamfer, then a frustum of square sections.
    edge * edge * (edge - c) + c / 3.0 * (edge * edge + top * top + edge * top)
}

fn die_mesh(edge: f64) -> TriMesh {
    let h = edge / 2.0;
    let c = die_chamfer(edge);
    let square = |half: f64, z: f64| {
        vec![
            Point3::new(-half, -half, z),
            Point3::new(half, -half, z),
            Point3::new(half, half, z),
            Point3::new(-half, half, z),
        ]
    };
    builders::loft(&[square(h, 0.0), square(h, edge - c), square(h - c, edge)])
}

fn die_site(edge: f64, hint: SiteHint) -> Site {
    let h = edge / 2.0;
    let c = die_chamfer(edge);
    let s2 = std::f64::consts::FRAC_1_SQRT_2;
    match hint {
        SiteHint::TopFace => Site::face(Point3::new(0.12 * edge, -0.1 * edge, edge), Vector3::z()),
        SiteHint::SideFace => Site::face(Point3::new(0.08 * edge, -h, 0.45 * edge), -Vector3::y()),
        // The middle of the chamfer on the -y side.
        SiteHint::TopEdge => Site::edge(
            Point3::new(-0.1 * edge, -h + c / 2.0, edge - c / 2.0),
            Vector3::new(0.0, -s2, s2),
            Vector3::x(),
        ),
        SiteHint::SideEdge => Site::edge(
            Point3::new(h, -h, 0.45 * edge),
            Vector3::new(s2, -s2, 0.0),
            Vector3::z(),
        ),
    }
}

/// An L angle bracket: a 60 × 40 × 6 mm base flange along +x and a 50 mm
/// upright flange at x = -30, each with a 10 mm through hole (32-gon).
pub fn bracket_with_holes() -> TriMesh {
    let (x0, x1) = (-BRACKET_LENGTH / 2.0, BRACKET_LENGTH / 2.0);
    let xi = x0 + BRACKET_THICKNESS; // inner face of the upright
    let (y0, y1) = (-BRACKET_WIDTH / 2.0, BRACKET_WIDTH / 2.0);
    let (t, top) = (BRACKET_THICKNESS, BRACKET_HEIGHT);
    let p = Point3::new;
    let ring = |centre: Point3, u: Vector3, v: Vector3| -> Vec<Point3> {
        (0..HOLE_SEGMENTS)
            .map(|i| {
                let a = TAU * i as f64 / HOLE_SEGMENTS as f64;
                centre + u * (BRACKET_HOLE_RADIUS * a.cos()) + v * (BRACKET_HOLE_RADIUS * a.sin())
            })
            .collect()
    };
    // Hole 1 runs along z through the base; hole 2 along x through the upright.
    let h1_bottom = ring(p(BRACKET_BASE_HOLE_X, 0.0, 0.0), Vector3::x(), Vector3::y());
    let h1_top = ring(p(BRACKET_BASE_HOLE_X, 0.0, t), Vector3::x(), Vector3::y());
    let h2_outer = ring(
        p(x0, 0.0, BRACKET_UPRIGHT_HOLE_Z),
        Vector3::y(),
        Vector3::z(),
    );
    let h2_inner = ring(
        p(xi, 0.0, BRACKET_UPRIGHT_HOLE_Z),
        Vector3::y(),
        Vector3::z(),
    );

    let mut soup = Soup::default();
    let rect = |a: Point3, b: Point3, c: Point3, d: Point3| vec![a, b, c, d];
    // Base flange: bottom, top, end.
    soup.face(
        &-Vector3::z(),
        &rect(
            p(x0, y0, 0.0),
            p(x1, y0, 0.0),
            p(x1, y1, 0.0),
            p(x0, y1, 0.0),
        ),
        std::slice::from_ref(&h1_bottom),
    );
    soup.face(
        &Vector3::z(),
        &rect(p(xi, y0, t), p(x1, y0, t), p(x1, y1, t), p(xi, y1, t)),
        std::slice::from_ref(&h1_top),
    );
    soup.face(
        &Vector3::x(),
        &rect(p(x1, y0, 0.0), p(x1, y1, 0.0), p(x1, y1, t), p(x1, y0, t)),
        &[],
    );
    // Upright: outer, inner, top.
    soup.face(
        &-Vector3::x(),
        &rect(
            p(x0, y0, 0.0),
            p(x0, y1, 0.0),
            p(x0, y1, top),
            p(x0, y0, top),
        ),
        std::slice::from_ref(&h2_outer),
    );
    soup.face(
        &Vector3::x(),
        &rect(p(xi, y0, t), p(xi, y1, t), p(xi, y1, top), p(xi, y0, top)),
        std::slice::from_ref(&h2_inner),
    );
    soup.face(
        &Vector3::z(),
        &rect(
            p(x0, y0, top),
            p(xi, y0, top),
            p(xi, y1, top),
            p(x0, y1, top),
        ),
        &[],
    );
    // The two L-shaped sides.
    for (y, n) in [(y0, -Vector3::y()), (y1, Vector3::y())] {
        let l = vec![
            p(x0, y, 0.0),
            p(x1, y, 0.0),
            p(x1, y, t),
            p(xi, y, t),
            p(xi, y, top),
            p(x0, y, top),
        ];
        soup.face(&n, &l, &[]);
    }
    // Hole walls face the hole axis. The rings run counter-clockwise about
    // +z and +x, so the walls go from the ring with the larger coordinate.
    soup.walls(&h1_top, &h1_bottom);
    soup.walls(&h2_inner, &h2_outer);
    builders::weld(soup)
}

/// A wedge 50 mm long (x), 40 mm wide (y), 40 mm high at x = -25, sloping
/// down to a 2 mm thin edge at x = +25.
pub fn thin_walled_wedge() -> TriMesh {
    let (x0, x1) = (-WEDGE_LENGTH / 2.0, WEDGE_LENGTH / 2.0);
    let y0 = -WEDGE_WIDTH / 2.0;
    let profile = [
        Point3::new(x0, y0, 0.0),
        Point3::new(x1, y0, 0.0),
        Point3::new(x1, y0, WEDGE_THIN_EDGE),
        Point3::new(x0, y0, WEDGE_HEIGHT),
    ];
    let mut soup = Soup::default();
    soup.extrude(&profile, &[], &Vector3::new(0.0, WEDGE_WIDTH, 0.0));
    builders::weld(soup)
}

fn wedge_slope_normal() -> Vector3 {
    Vector3::new(WEDGE_HEIGHT - WEDGE_THIN_EDGE, 0.0, WEDGE_LENGTH).normalize()
}

fn wedge_slope_z(x: f64) -> f64 {
    let s = (x + WEDGE_LENGTH / 2.0) / WEDGE_LENGTH;
    WEDGE_HEIGHT + s * (WEDGE_THIN_EDGE - WEDGE_HEIGHT)
}

/// A stepped revolved part: a hub 60 mm across and 15 mm high under a shaft
/// 24 mm across up to z = 50 (64 segments).
pub fn revolved_part() -> TriMesh {
    builders::revolve(
        &[
            (0.0, 0.0),
            (HUB_RADIUS, 0.0),
            (HUB_RADIUS, HUB_HEIGHT),
            (SHAFT_RADIUS, HUB_HEIGHT),
            (SHAFT_RADIUS, SHAFT_TOP),
            (0.0, SHAFT_TOP),
        ],
        REVOLVE_SEGMENTS,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_is_a_closed_solid_of_the_analytic_volume() {
        for kind in PartKind::ALL {
            let mesh = kind.nominal();
            let topo = mesh.topology();
            assert!(topo.is_watertight(), "{}: {topo:?}", kind.name());
            let v = mesh.signed_volume();
            let expected = kind.analytic_volume_mm3();
            assert!(v > 0.0, "{}: volume {v}", kind.name());
            let rel = (v - expected).abs() / expected;
            assert!(
                rel < 0.005,
                "{}: {v} mm³ vs {expected} ({rel:e})",
                kind.name()
            );
            let bbox = mesh.bounding_box().expect("non-empty mesh");
            assert_eq!(bbox.min.z, 0.0, "{} rests on z = 0", kind.name());
            let centre = (bbox.min.coords + bbox.max.coords) / 2.0;
            assert!(
                centre.x.abs() < 10.0 && centre.y.abs() < 10.0,
                "{}",
                kind.name()
            );
            let extent = bbox.extent().max();
            assert!((30.0..=80.0).contains(&extent), "{}: {extent}", kind.name());
        }
    }

    #[test]
    fn die_volume_is_exact_and_bad_edges_are_refused() {
        let mesh = die(40.0).expect("valid edge");
        assert!((mesh.signed_volume() - die_volume_mm3(40.0)).abs() < 1e-6);
        assert!(die(f64::NAN).is_err());
        assert!(die(-3.0).is_err());
    }

    #[test]
    fn polygonal_parts_match_their_polygon_volumes() {
        // The revolution is exactly a stack of 64-gon prisms.
        let k = REVOLVE_SEGMENTS as f64 / 2.0 * (TAU / REVOLVE_SEGMENTS as f64).sin();
        let v = k * (HUB_RADIUS.powi(2) * HUB_HEIGHT + SHAFT_RADIUS.powi(2) * 35.0);
        assert!((revolved_part().signed_volume() - v).abs() < 1e-6 * v);
        let k = HOLE_SEGMENTS as f64 / 2.0 * (TAU / HOLE_SEGMENTS as f64).sin();
        let v = 624.0 * 40.0 - 2.0 * k * 25.0 * 6.0;
        assert!((bracket_with_holes().signed_volume() - v).abs() < 1e-6 * v);
        assert!((thin_walled_wedge().signed_volume() - 42_000.0).abs() < 1e-6);
    }
}
