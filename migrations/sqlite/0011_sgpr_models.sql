-- The sgpr model kind (the variational sparse GP). SQLite cannot alter a CHECK constraint,
-- so the table is rebuilt with the wider one; rows, ids, tenants, names and `seq` (the
-- page-token order) are kept as they are.
CREATE TABLE models_new (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT    NOT NULL UNIQUE,
    kind        TEXT    NOT NULL CHECK (kind IN ('exact', 'sogp', 'sgpr')),
    version     INTEGER NOT NULL,
    info        BLOB    NOT NULL,
    model       BLOB    NOT NULL,
    created_at  TEXT    NOT NULL,
    updated_at  TEXT    NOT NULL,
    tenant      TEXT    NOT NULL DEFAULT 'default',
    name        TEXT
);
INSERT INTO models_new
    SELECT seq, id, kind, version, info, model, created_at, updated_at, tenant, name
    FROM models;
DROP TABLE models;
ALTER TABLE models_new RENAME TO models;
CREATE INDEX models_by_tenant ON models (tenant, seq);
CREATE INDEX models_by_tenant_name ON models (tenant, name);
