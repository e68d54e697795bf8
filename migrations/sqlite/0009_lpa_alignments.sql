-- The lpa alignment method (local Procrustes analysis). SQLite cannot alter a CHECK
-- constraint, so the table is rebuilt with the wider one; rows, ids, tenants and `seq` (the
-- page-token order) are kept as they are.
CREATE TABLE alignments_new (
    seq            INTEGER PRIMARY KEY AUTOINCREMENT,
    id             TEXT    NOT NULL UNIQUE,
    source_id      TEXT    NOT NULL,
    source_sha256  TEXT    NOT NULL,
    target_id      TEXT    NOT NULL,
    target_sha256  TEXT    NOT NULL,
    method         TEXT    NOT NULL
                   CHECK (method IN ('direct', 'rough', 'bounded', 'sparse', 'rough-bounded',
                                     'lpa')),
    latent_dim     INTEGER NOT NULL,
    train_mse      REAL,
    params_json    TEXT    NOT NULL,
    model          BLOB    NOT NULL,
    created_at     TEXT    NOT NULL,
    tenant         TEXT    NOT NULL DEFAULT 'default'
);
INSERT INTO alignments_new
    SELECT seq, id, source_id, source_sha256, target_id, target_sha256, method, latent_dim,
           train_mse, params_json, model, created_at, tenant
    FROM alignments;
DROP TABLE alignments;
ALTER TABLE alignments_new RENAME TO alignments;
CREATE INDEX alignments_by_tenant ON alignments (tenant, seq);
