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

/// `--smoothing`: how joint positions become velocities and accelerations. `none` is the
/// interpolating (not-a-knot) spline through every row; otherwise a cubic smoothing spline
/// per column with λ from `gcv`, `noise=SIGMA` (the root mean square residual, in the column's
/// units) or `lambda=L`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothingArg(pub Option<crate::linalg::Smoothing>);

impl SmoothingArg {
    /// The default: GCV.
    pub const GCV: SmoothingArg = SmoothingArg(Some(crate::linalg::Smoothing::Gcv));

    /// Parses `gcv`, `none`, `noise=SIGMA` or `lambda=L` (SIGMA, L finite and > 0).
    pub fn parse(s: &str) -> Result<SmoothingArg, String> {
        use crate::linalg::Smoothing;
        let number = |v: &str, what: &str| -> Result<f64, String> {
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
                _ => Err(format!("{what} must be a finite number > 0, got {v:?}")),
            }
        };
        match s.split_once('=') {
            None if s == "gcv" => Ok(SmoothingArg::GCV),
            None if s == "none" => Ok(SmoothingArg(None)),
            Some(("noise", v)) => Ok(SmoothingArg(Some(Smoothing::NoiseStd(number(v, "noise")?)))),
            Some(("lambda", v)) => Ok(SmoothingArg(Some(Smoothing::Lambda(number(v, "lambda")?)))),
            _ => Err(format!(
                "expected gcv, none, noise=SIGMA or lambda=L, got {s:?}"
            )),
        }
    }
}

impl std::fmt::Display for SmoothingArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            None => f.write_str("none"),
            Some(s) => s.fmt(f),
        }
    }
}

#[cfg(test)]
mod smoothing_arg_tests {
    use super::SmoothingArg;
    use crate::linalg::Smoothing;

    #[test]
    fn smoothing_arguments_parse_and_print_back() {
        for (text, want) in [
            ("gcv", Some(Smoothing::Gcv)),
            ("none", None),
            ("noise=1e-4", Some(Smoothing::NoiseStd(1e-4))),
            ("lambda=2.5", Some(Smoothing::Lambda(2.5))),
        ] {
            let got = SmoothingArg::parse(text).unwrap();
            assert_eq!(got, SmoothingArg(want));
            assert_eq!(SmoothingArg::parse(&got.to_string()).unwrap(), got);
        }
        for bad in [
            "",
            "GCV",
            "noise",
            "noise=0",
            "lambda=-1",
            "lambda=nan",
            "sigma=1",
        ] {
            assert!(SmoothingArg::parse(bad).is_err(), "{bad}");
        }
    }
}
