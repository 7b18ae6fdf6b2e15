//! Ground truth for the scan-to-damage pipeline tests: nominal parts
//! ([`parts`]), damage of the four kinds as removal solids ([`damage`]), and a
//! structured-light scanner simulator over the rotary table ([`scan`]).
//!
//! Pure and deterministic: the same inputs and seed give the same bytes.

mod builders;
pub mod damage;
pub mod family;
pub mod parts;
pub mod scan;

#[cfg(test)]
mod tests;

pub use damage::{
    place_damage, place_damage_at, Damage, DamageKind, DamagedPart, Hit, RemovalSolid,
};
pub use parts::{
    bracket_with_holes, die, revolved_part, thin_walled_wedge, PartKind, Site, SiteHint,
};
pub use scan::{
    default_scan_plan, default_scene, simulate_view, simulate_views, PointTruth, ScanScene,
    ScannerModel, SimView,
};

/// What went wrong building a synthetic case; each message says what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    #[error("{name} = {value} is out of range: expected {expected}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "the nominal mesh is not a closed, outward-oriented solid ({reason}); \
         use a mesh from synth::parts or repair it first"
    )]
    NotASolid { reason: String },
    #[error(
        "a missing-volume grid of {cells} cells is too fine for the damage's extent; \
         use a cell of at least {suggest_mm:.3} mm"
    )]
    GridTooFine { cells: u64, suggest_mm: f64 },
}

/// Which damage a case carries, as the CLI names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DamageCase {
    None,
    One(DamageKind),
    /// A cavity on the top face and a fracture on a side edge.
    TwoSites,
}

impl DamageCase {
    pub fn name(self) -> &'static str {
        match self {
            DamageCase::None => "none",
            DamageCase::One(kind) => kind.name(),
            DamageCase::TwoSites => "two-sites",
        }
    }
}

/// The site and size each kind gets in a standard case.
pub fn standard_site(kind: DamageKind) -> (SiteHint, f64) {
    match kind {
        DamageKind::Cavity => (SiteHint::TopFace, 4.0),
        DamageKind::Abrasion => (SiteHint::SideFace, 8.0),
        DamageKind::Attrition => (SiteHint::TopEdge, 2.0),
        DamageKind::Fracture => (SiteHint::SideEdge, 3.0),
    }
}

/// A standard case: `part` with `case`'s damage at its standard sites.
pub fn standard_case(part: PartKind, case: DamageCase) -> Result<DamagedPart, SynthError> {
    let nominal = part.nominal();
    let kinds: &[DamageKind] = match case {
        DamageCase::None => &[],
        DamageCase::One(ref kind) => std::slice::from_ref(kind),
        DamageCase::TwoSites => &[DamageKind::Cavity, DamageKind::Fracture],
    };
    let damages = kinds
        .iter()
        .map(|&kind| {
            let (hint, size) = standard_site(kind);
            place_damage_at(&nominal, kind, &part.site(hint), size)
        })
        .collect::<Result<Vec<_>, _>>()?;
    DamagedPart::new(nominal, damages)
}
