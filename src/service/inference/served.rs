//! What a model is in the Open Inference Protocol: how a model name resolves to a trained GP
//! or a fitted alignment of the caller's tenant, which version is served, and the tensors
//! each kind takes and gives.
//!
//! | kind | name | version | input | outputs |
//! |---|---|---|---|---|
//! | trained GP | its id (`gp_…`), or its name when no other model of the tenant has it | the stored version (a `Learn` stream advances it) | `q` FP64 [N, D] | `mean` [N, P], `variance` [N, P], `jacobian` [N, P, D] |
//! | alignment | its id (`al_…`) | always `1` (an alignment never changes) | `source` FP64 [N, Ds] | `target` [N, Dt] |
//!
//! With the request parameter `inverse: true` an alignment takes `target` and gives `source`
//! (the map fitted the other way). A GP takes `include_noise: true` for the variance of y
//! rather than of f.

use crate::error::Error;
use crate::ids::{AlignmentId, ModelId};
use crate::proto::inference::InferParameter;
use crate::proto::inference::model_metadata_response::TensorMetadata;
use crate::service::model::{MAX_NAME_BYTES, backfill_model_names_of};
use crate::store::Store;
use crate::tenant::Tenant;
use std::collections::HashMap;

use super::tensor::{FP64, string_parameter};

/// The input and outputs of a trained GP.
pub const GP_INPUT: &str = "q";
pub const GP_OUTPUTS: [&str; 3] = ["mean", "variance", "jacobian"];
/// The input and output of an alignment (forward; swapped with `inverse`).
pub const ALIGNMENT_SOURCE: &str = "source";
pub const ALIGNMENT_TARGET: &str = "target";
/// An alignment's one version.
pub const ALIGNMENT_VERSION: u64 = 1;

/// A resolved model name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Served {
    /// A GP, with its stored version when the name lookup read it (then no second query is
    /// needed to check the tenant and the decoded-model cache).
    Gp(ModelId, Option<u64>),
    Alignment(AlignmentId),
}

/// The model `name` names for `tenant`: a well-formed model or alignment id, else the one
/// model of that name. A name two models share is refused with their ids; a name nothing
/// has is NOT_FOUND (as is another tenant's model: tenants never see each other's names).
/// Whether an id exists is checked by its first use.
pub async fn resolve(
    store: &Store,
    tenant: &Tenant,
    name: &str,
    field: &str,
) -> Result<Served, Error> {
    if name.is_empty() {
        return Err(Error::invalid(
            field,
            "missing model name (a model's id or unique name, or an alignment's id)",
        ));
    }
    if name.len() > MAX_NAME_BYTES {
        return Err(Error::invalid(
            field,
            format!(
                "{} bytes is longer than any model name or id (at most {MAX_NAME_BYTES})",
                name.len()
            ),
        ));
    }
    if let Ok(id) = ModelId::parse(name, field) {
        return Ok(Served::Gp(id, None));
    }
    if let Ok(id) = AlignmentId::parse(name, field) {
        return Ok(Served::Alignment(id));
    }
    let mut found = store.models_named(tenant, name, 5).await?;
    // A replica still on a binary from before the name column stores models without a name
    // there; fill in this tenant's before saying the name is unknown.
    if found.is_empty() && backfill_model_names_of(store, tenant).await? > 0 {
        found = store.models_named(tenant, name, 5).await?;
    }
    match found.as_slice() {
        [] => Err(Error::not_found("model", name)),
        [(id, version)] => Ok(Served::Gp(id.clone(), Some(*version))),
        many => {
            let listed: Vec<&str> = many.iter().map(|(id, _)| id.as_str()).collect();
            Err(Error::invalid(
                field,
                format!(
                    "'{name}' names {}{} models ({}); call one by its id",
                    many.len(),
                    if many.len() == 5 { " or more" } else { "" },
                    listed.join(", ")
                ),
            ))
        }
    }
}

/// Refuses a requested version that is not `current`: only the current version of a model is
/// kept. Empty asks for the current one.
pub fn check_version(requested: &str, current: u64, name: &str, field: &str) -> Result<(), Error> {
    if requested.is_empty() {
        return Ok(());
    }
    let asked: u64 = requested.trim().parse().map_err(|_| {
        Error::invalid(
            field,
            format!(
                "'{requested}' is not a version: versions are whole numbers (model {name} is at \
                 {current}); leave it empty for the current one"
            ),
        )
    })?;
    if asked != current {
        // Reads "model arm version 3 (the current version is 5, the only one served) not found".
        return Err(Error::not_found(
            "model",
            format!(
                "{name} version {asked} (the current version is {current}, the only one served)"
            ),
        ));
    }
    Ok(())
}

/// Tensor metadata: FP64 of `shape` (-1 for the rows), with its column names.
pub fn tensor(name: &str, shape: &[i64], columns: &[String]) -> TensorMetadata {
    let mut parameters = HashMap::new();
    if !columns.is_empty() {
        parameters.insert("columns".to_owned(), string_parameter(columns.join(",")));
    }
    TensorMetadata {
        name: name.to_owned(),
        datatype: FP64.to_owned(),
        shape: shape.to_vec(),
        parameters,
    }
}

/// String parameters from pairs.
pub fn parameters(pairs: &[(&str, String)]) -> HashMap<String, InferParameter> {
    pairs
        .iter()
        .map(|(k, v)| ((*k).to_owned(), string_parameter(v.clone())))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_current_version_is_served_and_a_bad_version_says_what_versions_are() {
        check_version("", 7, "arm", "model_version").unwrap();
        check_version("7", 7, "arm", "model_version").unwrap();
        match check_version("6", 7, "arm", "model_version").unwrap_err() {
            e @ Error::NotFound { .. } => assert_eq!(
                e.to_string(),
                "model arm version 6 (the current version is 7, the only one served) not found"
            ),
            other => panic!("{other:?}"),
        }
        match check_version("v7", 7, "arm", "model_version").unwrap_err() {
            Error::InvalidArgument { field, reason } => {
                assert_eq!(field, "model_version");
                assert!(reason.contains("whole numbers"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }
}
