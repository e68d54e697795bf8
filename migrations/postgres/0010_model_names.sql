-- A model's name beside its encoded info, so the Open Inference Protocol can call a model by
-- its name and list a tenant's models without decoding every info. NULL until the server
-- fills it from the info (models stored before this column existed; `backfill_model_names`).
ALTER TABLE models ADD COLUMN name TEXT;
CREATE INDEX models_by_tenant_name ON models (tenant, name);
