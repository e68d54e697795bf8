//! The one spelling of each enum that crosses the wire, the CLI or the database: a lower-case
//! name (`direct`, `rough-bounded`, `skewness`, `sogp`), parsed back with [`FromStr`].
//!
//! Stored parameters and JSON use these names, never `Debug` output, so renaming a Rust
//! variant cannot change stored data. The protobuf conversions live in
//! `service::convert`; the CLI's `clap` value parsers in `cli::values`.

use crate::align::{Method, SearchKind, SignCriterion, SignPolicy};
use crate::gp::ModelKind;
use std::fmt;
use std::str::FromStr;

/// A name that is not one of an enum's names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownName {
    /// What was being named (`method`, `sign policy`, `model kind`).
    pub what: &'static str,
    /// The name given.
    pub given: String,
    /// The names accepted.
    pub expected: Vec<&'static str>,
}

impl fmt::Display for UnknownName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "unknown {} '{}'; choose {}",
            self.what,
            self.given,
            self.expected.join(", ")
        )
    }
}

impl std::error::Error for UnknownName {}

/// An enum with a fixed, lower-case name per variant.
pub trait Named: Sized + Copy + 'static {
    /// What the enum names, for messages.
    const WHAT: &'static str;
    /// Every variant, in the order they are documented.
    const ALL: &'static [Self];
    /// The variant's name.
    fn name(self) -> &'static str;

    /// The variant called `s`.
    fn parse_name(s: &str) -> Result<Self, UnknownName> {
        Self::ALL
            .iter()
            .copied()
            .find(|v| v.name() == s)
            .ok_or_else(|| UnknownName {
                what: Self::WHAT,
                given: s.to_string(),
                expected: Self::ALL.iter().map(|v| v.name()).collect(),
            })
    }
}

impl Named for Method {
    const WHAT: &'static str = "method";
    const ALL: &'static [Self] = &[
        Method::Direct,
        Method::Rough,
        Method::Bounded,
        Method::Sparse,
        Method::RoughBounded,
        Method::Lpa,
    ];
    fn name(self) -> &'static str {
        Method::name(self)
    }
}

impl Named for SignPolicy {
    const WHAT: &'static str = "sign policy";
    const ALL: &'static [Self] = &[
        SignPolicy::Skewness,
        SignPolicy::Pairs,
        SignPolicy::Positive,
        SignPolicy::Search,
    ];
    fn name(self) -> &'static str {
        SignPolicy::name(self)
    }
}

impl Named for SignCriterion {
    const WHAT: &'static str = "sign criterion";
    const ALL: &'static [Self] = &[
        SignCriterion::EnergyDistance,
        SignCriterion::ModelConsistency,
    ];
    fn name(self) -> &'static str {
        match self {
            SignCriterion::EnergyDistance => "energy-distance",
            SignCriterion::ModelConsistency => "model-consistency",
        }
    }
}

impl Named for SearchKind {
    const WHAT: &'static str = "search kind";
    const ALL: &'static [Self] = &[SearchKind::Exhaustive, SearchKind::Greedy];
    fn name(self) -> &'static str {
        match self {
            SearchKind::Exhaustive => "exhaustive",
            SearchKind::Greedy => "greedy",
        }
    }
}

impl Named for ModelKind {
    const WHAT: &'static str = "model kind";
    const ALL: &'static [Self] = &[ModelKind::Sogp, ModelKind::Exact, ModelKind::Sgpr];
    fn name(self) -> &'static str {
        match self {
            ModelKind::Exact => "exact",
            ModelKind::Sogp => "sogp",
            ModelKind::Sgpr => "sgpr",
        }
    }
}

macro_rules! from_str_by_name {
    ($($t:ty),*) => {$(
        impl FromStr for $t {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, UnknownName> {
                <$t as Named>::parse_name(s)
            }
        }
    )*};
}
from_str_by_name!(Method, SignPolicy, SignCriterion, SearchKind, ModelKind);

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trips<T: Named + PartialEq + fmt::Debug + FromStr<Err = UnknownName>>() {
        for &v in T::ALL {
            assert_eq!(v.name().parse::<T>(), Ok(v));
        }
        let err = "nonsense".parse::<T>().unwrap_err();
        assert!(err.to_string().contains(T::ALL[0].name()), "{err}");
    }

    #[test]
    fn every_name_parses_back_to_its_variant_and_unknown_names_list_the_choices() {
        round_trips::<Method>();
        round_trips::<SignPolicy>();
        round_trips::<SignCriterion>();
        round_trips::<SearchKind>();
        round_trips::<ModelKind>();
        assert_eq!("rough-bounded".parse::<Method>(), Ok(Method::RoughBounded));
    }
}
