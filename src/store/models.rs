//! Trained models: the encoded `ModelInfo` (for Get and List) beside the encoded
//! `FittedModel` (the numerical state, for Predict, Learn and Export).

use super::{Store, db_error};
use crate::error::{Error, Result};
use crate::ids::ModelId;
use crate::tenant::Tenant;
use sqlx::Row;

/// One stored model; `info` is the encoded `mantra.v1.ModelInfo`, `model` the encoded
/// `mantra.v1.FittedModel`.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelRecord {
    pub id: ModelId,
    /// `exact` or `sogp`.
    pub kind: String,
    /// The name given at training (`ModelInfo.name`, possibly empty); not unique.
    pub name: String,
    pub version: u64,
    pub info: Vec<u8>,
    pub model: Vec<u8>,
    pub created_at: String,
    pub updated_at: String,
}

/// One line of a tenant's model index ([`Store::model_index`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelIndexEntry {
    pub id: ModelId,
    pub name: String,
    pub kind: String,
    pub version: u64,
}

impl Store {
    /// Stores a newly trained model of `tenant`.
    pub async fn insert_model(&self, tenant: &Tenant, record: &ModelRecord) -> Result<()> {
        sqlx::query(
            "INSERT INTO models (id, tenant, kind, name, version, info, model, created_at, \
             updated_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
        )
        .bind(record.id.as_str())
        .bind(tenant.as_str())
        .bind(&record.kind)
        .bind(&record.name)
        .bind(record.version as i64)
        .bind(&record.info)
        .bind(&record.model)
        .bind(&record.created_at)
        .bind(&record.updated_at)
        .execute(&self.pool)
        .await
        .map_err(db_error("store model"))?;
        Ok(())
    }

    /// A model of `tenant` with its state (another tenant's is not found).
    pub async fn model(&self, tenant: &Tenant, id: &ModelId) -> Result<ModelRecord> {
        let row = sqlx::query(
            "SELECT id, kind, COALESCE(name, '') AS name, version, info, model, created_at, \
             updated_at FROM models WHERE id = $1 AND tenant = $2",
        )
        .bind(id.as_str())
        .bind(tenant.as_str())
        .fetch_optional(&self.pool)
        .await
        .map_err(db_error("get model"))?
        .ok_or_else(|| Error::not_found("model", id.as_str()))?;
        Ok(ModelRecord {
            id: id.clone(),
            kind: row.try_get("kind").map_err(db_error("kind"))?,
            name: row.try_get("name").map_err(db_error("name"))?,
            version: row
                .try_get::<i64, _>("version")
                .map_err(db_error("version"))? as u64,
            info: row.try_get("info").map_err(db_error("info"))?,
            model: row.try_get("model").map_err(db_error("model"))?,
            created_at: row.try_get("created_at").map_err(db_error("created_at"))?,
            updated_at: row.try_get("updated_at").map_err(db_error("updated_at"))?,
        })
    }

    /// The stored version of a model (what the Predict cache is checked against).
    pub async fn model_version(&self, tenant: &Tenant, id: &ModelId) -> Result<u64> {
        let version: i64 =
            sqlx::query_scalar("SELECT version FROM models WHERE id = $1 AND tenant = $2")
                .bind(id.as_str())
                .bind(tenant.as_str())
                .fetch_optional(&self.pool)
                .await
                .map_err(db_error("get model version"))?
                .ok_or_else(|| Error::not_found("model", id.as_str()))?;
        Ok(version as u64)
    }

    /// The ids and stored versions of `tenant`'s models called `name`, oldest first, at most
    /// `limit` of them.
    pub async fn models_named(
        &self,
        tenant: &Tenant,
        name: &str,
        limit: u32,
    ) -> Result<Vec<(ModelId, u64)>> {
        let rows = sqlx::query(
            "SELECT id, version FROM models WHERE tenant = $1 AND name = $2 ORDER BY seq \
             LIMIT $3",
        )
        .bind(tenant.as_str())
        .bind(name)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("find models by name"))?;
        rows.iter()
            .map(|row| {
                let id: String = row.try_get("id").map_err(db_error("id"))?;
                let version: i64 = row.try_get("version").map_err(db_error("version"))?;
                let id = ModelId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?;
                Ok((id, version as u64))
            })
            .collect()
    }

    /// Every model of `tenant`, oldest first, by id, name, kind and version (no state).
    pub async fn model_index(&self, tenant: &Tenant) -> Result<Vec<ModelIndexEntry>> {
        let rows = sqlx::query(
            "SELECT id, COALESCE(name, '') AS name, kind, version FROM models \
             WHERE tenant = $1 ORDER BY seq",
        )
        .bind(tenant.as_str())
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("list models"))?;
        rows.iter()
            .map(|row| {
                let id: String = row.try_get("id").map_err(db_error("id"))?;
                Ok(ModelIndexEntry {
                    id: ModelId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?,
                    name: row.try_get("name").map_err(db_error("name"))?,
                    kind: row.try_get("kind").map_err(db_error("kind"))?,
                    version: row
                        .try_get::<i64, _>("version")
                        .map_err(db_error("version"))? as u64,
                })
            })
            .collect()
    }

    /// Up to `limit` models (of `tenant`, or of every tenant) whose name column is not filled
    /// yet (stored before it existed, or by a replica on an older binary), with their
    /// encoded info.
    pub async fn models_without_name(
        &self,
        tenant: Option<&Tenant>,
        limit: u32,
    ) -> Result<Vec<(ModelId, Vec<u8>)>> {
        let rows = match tenant {
            Some(t) => {
                sqlx::query(
                    "SELECT id, info FROM models WHERE tenant = $1 AND name IS NULL LIMIT $2",
                )
                .bind(t.as_str())
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await
            }
            None => {
                sqlx::query("SELECT id, info FROM models WHERE name IS NULL LIMIT $1")
                    .bind(i64::from(limit))
                    .fetch_all(&self.pool)
                    .await
            }
        }
        .map_err(db_error("find unnamed models"))?;
        rows.iter()
            .map(|row| {
                let id: String = row.try_get("id").map_err(db_error("id"))?;
                let id = ModelId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?;
                Ok((id, row.try_get("info").map_err(db_error("info"))?))
            })
            .collect()
    }

    /// Fills a model's name column (the name is fixed at training, so this never races).
    pub async fn set_model_name(&self, id: &ModelId, name: &str) -> Result<()> {
        sqlx::query("UPDATE models SET name = $1 WHERE id = $2")
            .bind(name)
            .bind(id.as_str())
            .execute(&self.pool)
            .await
            .map_err(db_error("set model name"))?;
        Ok(())
    }

    /// Just the encoded `ModelInfo` of a model.
    pub async fn model_info(&self, tenant: &Tenant, id: &ModelId) -> Result<Vec<u8>> {
        sqlx::query_scalar("SELECT info FROM models WHERE id = $1 AND tenant = $2")
            .bind(id.as_str())
            .bind(tenant.as_str())
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("get model"))?
            .ok_or_else(|| Error::not_found("model", id.as_str()))
    }

    /// A page of encoded `ModelInfo`s, oldest first, after position `after` (0 = start);
    /// returns the position of the last one if more may follow.
    pub async fn list_model_infos(
        &self,
        tenant: &Tenant,
        after: i64,
        limit: u32,
    ) -> Result<(Vec<Vec<u8>>, Option<i64>)> {
        let rows = sqlx::query(
            "SELECT seq, info FROM models WHERE tenant = $1 AND seq > $2 ORDER BY seq LIMIT $3",
        )
        .bind(tenant.as_str())
        .bind(after)
        .bind(i64::from(limit) + 1)
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("list models"))?;
        let more = rows.len() > limit as usize;
        let mut infos = Vec::new();
        let mut last = after;
        for row in rows.iter().take(limit as usize) {
            last = row.try_get("seq").map_err(db_error("seq"))?;
            infos.push(row.try_get("info").map_err(db_error("info"))?);
        }
        Ok((infos, more.then_some(last)))
    }

    /// Replaces a model's state at version `expected` with `version` (one statement, so
    /// readers see the old or the new state, never a mix). The write is a compare-and-set on
    /// the version: if the stored model is no longer at `expected` (another writer got there
    /// first), nothing is written and the write is ABORTED with both versions named. With
    /// `lease_owner`, the same statement also requires that owner's Learn lease of the model
    /// to be unexpired, so a stream whose lease passed to another one cannot write over it.
    /// NOT_FOUND if the model was deleted meanwhile.
    #[allow(clippy::too_many_arguments)]
    pub async fn update_model(
        &self,
        tenant: &Tenant,
        id: &ModelId,
        expected: u64,
        version: u64,
        info: &[u8],
        model: &[u8],
        updated_at: &str,
        lease_owner: Option<&str>,
    ) -> Result<()> {
        let now_ms = self.now_ms();
        let done = sqlx::query(
            "UPDATE models SET version = $1, info = $2, model = $3, updated_at = $4 \
             WHERE id = $5 AND tenant = $6 AND version = $7 \
             AND ($8 IS NULL OR EXISTS (SELECT 1 FROM learn_leases \
                  WHERE model_id = $9 AND owner = $10 AND expires_ms >= $11))",
        )
        .bind(version as i64)
        .bind(info)
        .bind(model)
        .bind(updated_at)
        .bind(id.as_str())
        .bind(tenant.as_str())
        .bind(expected as i64)
        .bind(lease_owner)
        .bind(id.as_str())
        .bind(lease_owner)
        .bind(now_ms)
        .execute(&self.pool)
        .await
        .map_err(db_error("update model"))?;
        if done.rows_affected() == 1 {
            return Ok(());
        }
        let stored = self.model_version(tenant, id).await?;
        if stored == expected {
            return Err(Error::Aborted(format!(
                "model {id}: this Learn stream's lease expired and may be another stream's now, \
                 so version {version} was not stored"
            )));
        }
        Err(Error::Aborted(format!(
            "model {id} is stored at version {stored}, not {expected} as this writer \
             expected: another writer changed it, so version {version} was not stored"
        )))
    }

    pub async fn delete_model(&self, tenant: &Tenant, id: &ModelId) -> Result<()> {
        let done = sqlx::query("DELETE FROM models WHERE id = $1 AND tenant = $2")
            .bind(id.as_str())
            .bind(tenant.as_str())
            .execute(&self.pool)
            .await
            .map_err(db_error("delete model"))?;
        if done.rows_affected() == 0 {
            return Err(Error::not_found("model", id.as_str()));
        }
        Ok(())
    }
}
