//! Fitted alignments: the encoded `FittedAlignment` blob plus the columns needed to list
//! them and to tie each to the exact data (id and SHA-256) it was fitted on.

use super::{Store, db_error};
use crate::error::{Error, Result};
use crate::ids::AlignmentId;
use crate::tenant::Tenant;
use sqlx::Row;
use sqlx::any::AnyRow;

/// One stored alignment; `model` is the encoded `mantra.v1.FittedAlignment`.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentRecord {
    pub id: AlignmentId,
    pub source_id: String,
    pub source_sha256: String,
    pub target_id: String,
    pub target_sha256: String,
    /// `direct`, `rough`, `bounded`, `sparse`, `rough-bounded` or `lpa`.
    pub method: String,
    pub latent_dim: u32,
    pub train_mse: Option<f64>,
    /// The fit request's hyperparameters, as JSON.
    pub params_json: String,
    pub model: Vec<u8>,
    pub created_at: String,
}

fn record_from_row(row: &AnyRow) -> Result<AlignmentRecord> {
    let id: String = row.try_get("id").map_err(db_error("id"))?;
    Ok(AlignmentRecord {
        id: AlignmentId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?,
        source_id: row.try_get("source_id").map_err(db_error("source_id"))?,
        source_sha256: row
            .try_get("source_sha256")
            .map_err(db_error("source_sha256"))?,
        target_id: row.try_get("target_id").map_err(db_error("target_id"))?,
        target_sha256: row
            .try_get("target_sha256")
            .map_err(db_error("target_sha256"))?,
        method: row.try_get("method").map_err(db_error("method"))?,
        latent_dim: row
            .try_get::<i64, _>("latent_dim")
            .map_err(db_error("latent_dim"))? as u32,
        train_mse: row.try_get("train_mse").map_err(db_error("train_mse"))?,
        params_json: row
            .try_get("params_json")
            .map_err(db_error("params_json"))?,
        model: row.try_get("model").map_err(db_error("model"))?,
        created_at: row.try_get("created_at").map_err(db_error("created_at"))?,
    })
}

/// A query over alignments, as a `&'static str` (sqlx accepts only static SQL).
macro_rules! select_alignments {
    ($tail:literal) => {
        concat!(
            "SELECT seq, id, source_id, source_sha256, target_id, target_sha256, method, ",
            "latent_dim, train_mse, params_json, model, created_at FROM alignments ",
            $tail
        )
    };
}

impl Store {
    /// Stores a fitted alignment of `tenant`.
    pub async fn insert_alignment(&self, tenant: &Tenant, record: &AlignmentRecord) -> Result<()> {
        sqlx::query(
            "INSERT INTO alignments (id, tenant, source_id, source_sha256, target_id, target_sha256, method, \
             latent_dim, train_mse, params_json, model, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
        )
        .bind(record.id.as_str())
        .bind(tenant.as_str())
        .bind(&record.source_id)
        .bind(&record.source_sha256)
        .bind(&record.target_id)
        .bind(&record.target_sha256)
        .bind(&record.method)
        .bind(i64::from(record.latent_dim))
        .bind(record.train_mse)
        .bind(&record.params_json)
        .bind(&record.model)
        .bind(&record.created_at)
        .execute(&self.pool)
        .await
        .map_err(db_error("store alignment"))?;
        Ok(())
    }

    /// One alignment of `tenant` (another tenant's is not found).
    pub async fn alignment(&self, tenant: &Tenant, id: &AlignmentId) -> Result<AlignmentRecord> {
        let row = sqlx::query(select_alignments!("WHERE id = $1 AND tenant = $2"))
            .bind(id.as_str())
            .bind(tenant.as_str())
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("get alignment"))?
            .ok_or_else(|| Error::not_found("alignment", id.as_str()))?;
        record_from_row(&row)
    }

    /// A page of alignments, oldest first, after position `after` (0 = start); returns the
    /// position of the last one if more may follow.
    pub async fn list_alignments(
        &self,
        tenant: &Tenant,
        after: i64,
        limit: u32,
    ) -> Result<(Vec<AlignmentRecord>, Option<i64>)> {
        let rows = sqlx::query(select_alignments!(
            "WHERE tenant = $1 AND seq > $2 ORDER BY seq LIMIT $3"
        ))
        .bind(tenant.as_str())
        .bind(after)
        .bind(i64::from(limit) + 1)
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("list alignments"))?;
        let more = rows.len() > limit as usize;
        let mut records = Vec::new();
        let mut last = after;
        for row in rows.iter().take(limit as usize) {
            last = row.try_get("seq").map_err(db_error("seq"))?;
            records.push(record_from_row(row)?);
        }
        Ok((records, more.then_some(last)))
    }

    /// Every alignment of `tenant`, oldest first, by id and method (without the model).
    pub async fn alignment_index(&self, tenant: &Tenant) -> Result<Vec<(AlignmentId, String)>> {
        let rows = sqlx::query("SELECT id, method FROM alignments WHERE tenant = $1 ORDER BY seq")
            .bind(tenant.as_str())
            .fetch_all(&self.pool)
            .await
            .map_err(db_error("list alignments"))?;
        rows.iter()
            .map(|row| {
                let id: String = row.try_get("id").map_err(db_error("id"))?;
                Ok((
                    AlignmentId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?,
                    row.try_get("method").map_err(db_error("method"))?,
                ))
            })
            .collect()
    }

    pub async fn delete_alignment(&self, tenant: &Tenant, id: &AlignmentId) -> Result<()> {
        let done = sqlx::query("DELETE FROM alignments WHERE id = $1 AND tenant = $2")
            .bind(id.as_str())
            .bind(tenant.as_str())
            .execute(&self.pool)
            .await
            .map_err(db_error("delete alignment"))?;
        if done.rows_affected() == 0 {
            return Err(Error::not_found("alignment", id.as_str()));
        }
        Ok(())
    }
}
