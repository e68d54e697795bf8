//! Typed, self-describing ids: a kind prefix (`ds_`) and 26 lowercase hex digits, the first
//! 12 of which are the creation time in milliseconds so ids sort roughly by age.

use crate::error::{Error, Result};
use std::fmt;
use std::time::{SystemTime, UNIX_EPOCH};

const HEX_DIGITS: usize = 26;

fn fresh(prefix: &str) -> String {
    let millis = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0);
    let random: u64 = rand::random::<u64>() & 0x00ff_ffff_ffff_ffff;
    format!("{prefix}{:012x}{random:014x}", millis & 0xffff_ffff_ffff)
}

fn parse(prefix: &str, kind: &'static str, field: &str, raw: &str) -> Result<String> {
    let Some(rest) = raw.strip_prefix(prefix) else {
        if raw.is_empty() {
            return Err(Error::invalid(field, format!("missing {kind} id")));
        }
        return Err(Error::invalid(
            field,
            format!("'{raw}' is not a {kind} id (expected {prefix}…)"),
        ));
    };
    if rest.len() != HEX_DIGITS || !rest.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) {
        return Err(Error::invalid(
            field,
            format!(
                "'{raw}' is not a well-formed {kind} id ({prefix} and {HEX_DIGITS} hex digits)"
            ),
        ));
    }
    Ok(raw.to_owned())
}

/// Declares a typed id with its prefix and the kind named in errors.
macro_rules! typed_id {
    ($(#[$doc:meta])* $name:ident, $prefix:literal, $kind:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        pub struct $name(String);

        impl $name {
            pub const PREFIX: &'static str = $prefix;

            pub fn generate() -> Self {
                $name(fresh(Self::PREFIX))
            }

            /// Parses a client-supplied id; `field` names the request field for the error.
            pub fn parse(raw: &str, field: &str) -> Result<Self> {
                parse(Self::PREFIX, $kind, field, raw).map($name)
            }

            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

typed_id!(
    /// The id of a stored data set, `ds_…`.
    DatasetId, "ds_", "data set"
);
typed_id!(
    /// The id of a fitted alignment, `al_…`.
    AlignmentId, "al_", "alignment"
);
typed_id!(
    /// The id of a trained forward-kinematics model, `gp_…`.
    ModelId, "gp_", "model"
);
typed_id!(
    /// The id of a batch job, `job_…`.
    JobId, "job_", "job"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_ids_parse_back_and_are_distinct() {
        let a = DatasetId::generate();
        let b = DatasetId::generate();
        assert_ne!(a, b);
        assert_eq!(DatasetId::parse(a.as_str(), "id").unwrap(), a);
    }

    #[test]
    fn ids_of_another_kind_are_rejected_with_the_field_name() {
        let err = DatasetId::parse("al_0123", "source_id").unwrap_err();
        assert!(err.to_string().starts_with("source_id: "), "{err}");
        assert!(DatasetId::parse("ds_xyz", "id").is_err());
        assert!(DatasetId::parse("", "id").is_err());
    }

    #[test]
    fn alignment_ids_round_trip_and_reject_data_set_ids() {
        let a = AlignmentId::generate();
        assert!(a.as_str().starts_with("al_"));
        assert_eq!(AlignmentId::parse(a.as_str(), "id").unwrap(), a);
        assert!(AlignmentId::parse(DatasetId::generate().as_str(), "id").is_err());
        let m = ModelId::generate();
        assert!(m.as_str().starts_with("gp_"));
        assert_eq!(ModelId::parse(m.as_str(), "id").unwrap(), m);
        assert!(ModelId::parse(a.as_str(), "model_id").is_err());
    }
}
