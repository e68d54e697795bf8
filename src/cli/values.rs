//! `clap` value parsers for the wire enums, from their one set of names ([`crate::names`]),
//! so `--method`, `--sign-policy` and `--kind` list their choices in `--help` and reject
//! anything else before a request is sent.

use crate::align::{Method, SignPolicy};
use crate::gp::ModelKind;
use crate::names::Named;
use clap::ValueEnum;
use clap::builder::PossibleValue;

macro_rules! value_enum_by_name {
    ($($t:ty),*) => {$(
        impl ValueEnum for $t {
            fn value_variants<'a>() -> &'a [Self] {
                <$t as Named>::ALL
            }
            fn to_possible_value(&self) -> Option<PossibleValue> {
                Some(PossibleValue::new(Named::name(*self)))
            }
        }
    )*};
}
value_enum_by_name!(Method, SignPolicy, ModelKind);
