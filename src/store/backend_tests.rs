//! The store's contract on every backend (SQLite always, PostgreSQL with `MANTRA_TEST_PG`):
//! atomic publishing of uploads, the model compare-and-set, Learn leases and replica
//! sweeps. The job tests are in `jobs.rs`, run the same way.

use super::testing::stores;
use super::{ModelRecord, Store};
use crate::dataset::{ColumnSpec, DatasetHeader};
use crate::error::Error;
use crate::ids::ModelId;
use crate::tenant::Tenant;

fn header() -> DatasetHeader {
    DatasetHeader {
        name: "d".into(),
        robot: "wam".into(),
        sample_rate_hz: 500.0,
        columns: ["q1", "q2", "x"].map(ColumnSpec::from_name).to_vec(),
    }
}

/// Rows of 3 f64 columns with distinct, exactly representable values.
fn rows_bytes(start: u64, rows: u64) -> Vec<u8> {
    (start * 3..(start + rows) * 3)
        .flat_map(|v| (v as f64 * 0.5 - 7.25).to_le_bytes())
        .collect()
}

#[tokio::test]
async fn an_upload_is_invisible_until_published_and_then_whole() {
    let t = Tenant::open();
    for backend in stores().await {
        let store = &backend.store;
        let up = store.begin_upload(&t, header()).await.unwrap();
        store
            .append_chunk(&up.id, 0, 0, 2, &rows_bytes(0, 2))
            .await
            .unwrap();
        store
            .append_chunk(&up.id, 1, 2, 3, &rows_bytes(2, 3))
            .await
            .unwrap();
        assert!(matches!(
            store.dataset(&t, &up.id).await.unwrap_err(),
            Error::NotFound { .. }
        ));
        assert!(store.list_datasets(&t, 0, 10).await.unwrap().0.is_empty());
        // A wrong row count publishes nothing.
        assert!(store.publish_upload(&up, 6, "x").await.is_err());
        assert!(store.dataset(&t, &up.id).await.is_err());
        let record = store.publish_upload(&up, 5, "abc").await.unwrap();
        assert_eq!((record.rows, record.sha256.as_str()), (5, "abc"));
        let got = store.dataset(&t, &up.id).await.unwrap();
        assert_eq!(got, record);
        let chunks = store.dataset_chunks(&up.id).await.unwrap();
        assert_eq!(
            chunks
                .iter()
                .map(|c| (c.row_start, c.rows))
                .collect::<Vec<_>>(),
            vec![(0, 2), (2, 3)]
        );
        let mut bytes = Vec::new();
        for c in &chunks {
            bytes.extend(store.chunk_bytes(&up.id, c.chunk).await.unwrap());
        }
        assert_eq!(
            bytes,
            rows_bytes(0, 5),
            "bit-exact on {:?}",
            store.backend()
        );
        // Another tenant sees nothing of it.
        let other = Tenant::parse("team-b", "tenant").unwrap();
        assert!(store.dataset(&other, &up.id).await.is_err());
        assert!(store.delete_dataset(&other, &up.id).await.is_err());
        store.delete_dataset(&t, &up.id).await.unwrap();
        assert_eq!(store.count_all_chunks().await.unwrap(), 0);
    }
}

#[tokio::test]
async fn uploads_of_a_replica_that_stopped_beating_are_swept_and_no_others() {
    let t = Tenant::open();
    for backend in stores().await {
        let alive = &backend.store;
        // A second server on the same database, with a replica name of its own.
        let gone = Store::open(&backend.url).await.unwrap();
        alive.register_replica(10_000, "t").await.unwrap();
        gone.register_replica(1_000, "t").await.unwrap();
        let kept = alive.begin_upload(&t, header()).await.unwrap();
        let lost = gone.begin_upload(&t, header()).await.unwrap();
        gone.append_chunk(&lost.id, 0, 0, 1, &rows_bytes(0, 1))
            .await
            .unwrap();
        // Alive means a heartbeat at 5 000 or later.
        assert_eq!(
            alive.live_replicas(5_000).await.unwrap(),
            vec![alive.replica_id().to_string()]
        );
        assert_eq!(
            alive.remove_orphaned_uploads(10_000, 5_000).await.unwrap(),
            1
        );
        assert_eq!(alive.count_all_chunks().await.unwrap(), 0);
        assert!(alive.publish_upload(&lost, 1, "").await.is_err());
        alive.publish_upload(&kept, 0, "").await.unwrap();
        // Nothing more to sweep.
        assert_eq!(
            alive.remove_orphaned_uploads(10_000, 5_000).await.unwrap(),
            0
        );
        alive.unregister_replica().await.unwrap();
        let left = alive.live_replicas(0).await.unwrap();
        assert!(!left.contains(&alive.replica_id().to_string()), "{left:?}");
        assert!(left.contains(&gone.replica_id().to_string()), "{left:?}");
    }
}

fn model(id: &ModelId, version: u64) -> ModelRecord {
    ModelRecord {
        id: id.clone(),
        kind: "sogp".into(),
        name: "arm".into(),
        version,
        info: vec![1, 2],
        model: vec![3, 4, 5],
        created_at: "c".into(),
        updated_at: "u".into(),
    }
}

#[tokio::test]
async fn a_stale_model_write_is_refused_and_says_so() {
    let t = Tenant::open();
    for backend in stores().await {
        let store = &backend.store;
        let id = ModelId::generate();
        store.insert_model(&t, &model(&id, 0)).await.unwrap();
        store
            .update_model(&t, &id, 0, 5, &[9], &[9, 9], "u1", None)
            .await
            .unwrap();
        // A writer that still believes version 0 is refused, and nothing changes.
        let err = store
            .update_model(&t, &id, 0, 3, &[7], &[7], "u2", None)
            .await
            .unwrap_err();
        match &err {
            Error::Aborted(m) => assert!(m.contains("version 5") && m.contains("not 0"), "{m}"),
            other => panic!("{other:?}"),
        }
        let stored = store.model(&t, &id).await.unwrap();
        assert_eq!((stored.version, stored.model), (5, vec![9, 9]));
        // Another tenant's, or a deleted model, is not found.
        let other = Tenant::parse("team-b", "tenant").unwrap();
        assert!(matches!(
            store
                .update_model(&other, &id, 5, 6, &[1], &[1], "u", None)
                .await
                .unwrap_err(),
            Error::NotFound { .. }
        ));
        // A Learn stream writes only while its lease holds.
        let now = store.now_ms();
        assert!(
            store
                .acquire_learn_lease(id.as_str(), "stream-a", now, 60_000)
                .await
                .unwrap()
        );
        store
            .update_model(&t, &id, 5, 6, &[6], &[6], "u3", Some("stream-a"))
            .await
            .unwrap();
        let err = store
            .update_model(&t, &id, 6, 7, &[7], &[7], "u4", Some("stream-b"))
            .await
            .unwrap_err();
        match &err {
            Error::Aborted(m) => assert!(m.contains("lease"), "{m}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(store.model_version(&t, &id).await.unwrap(), 6);
        store.delete_model(&t, &id).await.unwrap();
        assert!(matches!(
            store
                .update_model(&t, &id, 6, 7, &[1], &[1], "u", None)
                .await
                .unwrap_err(),
            Error::NotFound { .. }
        ));
    }
}

#[tokio::test]
async fn models_are_found_by_name_within_their_tenant_and_unnamed_ones_are_backfilled() {
    let (a, b) = (
        Tenant::parse("team-a", "t").unwrap(),
        Tenant::parse("team-b", "t").unwrap(),
    );
    for backend in stores().await {
        let store = &backend.store;
        let (first, second, other) = (
            ModelId::generate(),
            ModelId::generate(),
            ModelId::generate(),
        );
        store.insert_model(&a, &model(&first, 0)).await.unwrap();
        store.insert_model(&a, &model(&second, 3)).await.unwrap();
        let mut elsewhere = model(&other, 0);
        elsewhere.name = "solo".into();
        store.insert_model(&b, &elsewhere).await.unwrap();
        assert_eq!(
            store.models_named(&a, "arm", 5).await.unwrap(),
            vec![(first.clone(), 0), (second.clone(), 3)]
        );
        assert_eq!(
            store.models_named(&a, "arm", 1).await.unwrap(),
            vec![(first.clone(), 0)]
        );
        assert!(store.models_named(&a, "solo", 5).await.unwrap().is_empty());
        assert_eq!(
            store.models_named(&b, "solo", 5).await.unwrap(),
            vec![(other.clone(), 0)]
        );
        let index = store.model_index(&a).await.unwrap();
        assert_eq!(
            index
                .iter()
                .map(|e| (&e.id, e.name.as_str(), e.version))
                .collect::<Vec<_>>(),
            vec![(&first, "arm", 0), (&second, "arm", 3)]
        );
        assert_eq!(store.model(&a, &second).await.unwrap().name, "arm");
        // A model stored before the name column existed has NULL there until backfilled.
        sqlx::query("UPDATE models SET name = NULL WHERE id = $1")
            .bind(first.as_str())
            .execute(&store.pool)
            .await
            .unwrap();
        let unnamed = store.models_without_name(None, 10).await.unwrap();
        assert_eq!(unnamed, vec![(first.clone(), vec![1, 2])]);
        assert_eq!(
            store.models_without_name(Some(&a), 10).await.unwrap(),
            unnamed
        );
        assert!(
            store
                .models_without_name(Some(&b), 10)
                .await
                .unwrap()
                .is_empty()
        );
        assert_eq!(
            store.models_named(&a, "arm", 5).await.unwrap(),
            vec![(second.clone(), 3)]
        );
        store.set_model_name(&first, "arm").await.unwrap();
        assert!(
            store
                .models_without_name(None, 10)
                .await
                .unwrap()
                .is_empty()
        );
        assert_eq!(store.models_named(&a, "arm", 5).await.unwrap().len(), 2);
    }
}

#[tokio::test]
async fn one_learn_lease_per_model_until_released_or_expired() {
    for backend in stores().await {
        let store = &backend.store;
        let m = "gp_0123";
        assert!(store.acquire_learn_lease(m, "a", 1_000, 100).await.unwrap());
        assert!(!store.acquire_learn_lease(m, "b", 1_050, 100).await.unwrap());
        assert!(store.learn_lease_held(m, 1_100).await.unwrap());
        // Renewed, it holds past its first expiry.
        assert!(store.renew_learn_lease(m, "a", 1_090, 100).await.unwrap());
        assert!(!store.acquire_learn_lease(m, "b", 1_150, 100).await.unwrap());
        // Expired, the next taker gets it, and the old owner can neither renew nor release it.
        assert!(!store.learn_lease_held(m, 1_191).await.unwrap());
        assert!(store.acquire_learn_lease(m, "b", 1_191, 100).await.unwrap());
        assert!(!store.renew_learn_lease(m, "a", 1_200, 100).await.unwrap());
        store.release_learn_lease(m, "a").await.unwrap();
        assert!(store.learn_lease_held(m, 1_200).await.unwrap());
        store.release_learn_lease(m, "b").await.unwrap();
        assert!(!store.learn_lease_held(m, 1_200).await.unwrap());
        assert!(store.acquire_learn_lease(m, "c", 1_201, 100).await.unwrap());
        // Another model is independent.
        assert!(
            store
                .acquire_learn_lease("gp_other", "a", 1_201, 100)
                .await
                .unwrap()
        );
    }
}

/// Many takers racing for one free lease: exactly one wins, on every backend.
#[tokio::test]
async fn racing_takers_get_one_lease() {
    for backend in stores().await {
        let mut tasks = Vec::new();
        for i in 0..16 {
            let store = backend.store.clone();
            tasks.push(tokio::spawn(async move {
                store
                    .acquire_learn_lease("gp_race", &format!("o{i}"), 5_000, 60_000)
                    .await
                    .unwrap()
            }));
        }
        let mut won = 0;
        for t in tasks {
            won += usize::from(t.await.unwrap());
        }
        assert_eq!(won, 1, "{:?}", backend.store.backend());
    }
}

#[tokio::test]
async fn start_up_recovery_takes_everything_on_sqlite_and_only_the_expired_on_postgres() {
    use super::{Backend, NewJob};
    let t = Tenant::open();
    let new_job = || NewJob {
        id: crate::ids::JobId::generate(),
        kind: "sweep".into(),
        spec: vec![],
        max_attempts: 3,
    };
    for backend in stores().await {
        let store = &backend.store;
        let now = store.now_ms();
        // One job claimed with a lease an hour long (its server is still running), one whose
        // lease ended ten seconds ago (its server died).
        let (live, dead) = (new_job(), new_job());
        store
            .insert_jobs(&t, std::slice::from_ref(&live), "t", u64::MAX)
            .await
            .unwrap();
        store
            .claim_job("live/0", now, 3_600_000, "t")
            .await
            .unwrap();
        store
            .insert_jobs(&t, std::slice::from_ref(&dead), "t", u64::MAX)
            .await
            .unwrap();
        store
            .claim_job("dead/0", now - 20_000, 10_000, "t")
            .await
            .unwrap();
        // One upload of a replica that beats, one of a replica whose heartbeat stopped.
        store.register_replica(now, "t").await.unwrap();
        let kept = store.begin_upload(&t, header()).await.unwrap();
        let silent = Store::open(&backend.url).await.unwrap();
        silent.register_replica(now - 60_000, "t").await.unwrap();
        let orphan = silent.begin_upload(&t, header()).await.unwrap();

        let restarted = Store::open(&backend.url).await.unwrap();
        let (uploads, jobs) = restarted.recover_at_start(now, "t", 30_000).await.unwrap();
        let state = |id: &crate::ids::JobId| {
            let (store, t, id) = (store.clone(), t.clone(), id.clone());
            async move { store.job(&t, &id).await.unwrap().state }
        };
        assert!(jobs.queued.contains(&dead.id.to_string()), "{jobs:?}");
        assert_eq!(state(&dead.id).await, super::JobState::Queued);
        assert!(
            silent.publish_upload(&orphan, 0, "").await.is_err(),
            "orphan swept"
        );
        match store.backend() {
            Backend::Sqlite => {
                // One server per file: everything of the earlier process is taken back.
                assert_eq!((uploads, jobs.queued.len()), (2, 2));
                assert_eq!(state(&live.id).await, super::JobState::Queued);
                assert!(store.publish_upload(&kept, 0, "").await.is_err());
            }
            Backend::Postgres => {
                // Shared: only what expired.
                assert_eq!((uploads, jobs.queued.len()), (1, 1));
                assert_eq!(state(&live.id).await, super::JobState::Running);
                store.publish_upload(&kept, 0, "").await.unwrap();
            }
        }
    }
}

#[tokio::test]
async fn a_sqlite_publish_syncs_its_commit_and_leaves_every_connection_at_normal() {
    let t = Tenant::open();
    let backend = super::testing::sqlite().await;
    let store = &backend.store;
    for rows in [6, 5] {
        let up = store.begin_upload(&t, header()).await.unwrap();
        store
            .append_chunk(&up.id, 0, 0, 5, &rows_bytes(0, 5))
            .await
            .unwrap();
        // A refused publish (wrong row count) and an accepted one alike.
        assert_eq!(
            store.publish_upload(&up, rows, "x").await.is_ok(),
            rows == 5
        );
    }
    assert_every_connection_syncs_normally(store).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sqlite_publish_cancelled_while_it_waits_for_the_write_lock_leaves_the_pool_usable() {
    use std::time::Duration;
    let t = Tenant::open();
    let backend = super::testing::sqlite().await;
    let store = &backend.store;
    let up = store.begin_upload(&t, header()).await.unwrap();
    store
        .append_chunk(&up.id, 0, 0, 5, &rows_bytes(0, 5))
        .await
        .unwrap();
    // Another connection holds the write lock, so the publish waits in BEGIN IMMEDIATE (after
    // it set synchronous = FULL) until it is cancelled.
    let mut blocker = store.pool.acquire().await.unwrap();
    sqlx::query("BEGIN IMMEDIATE")
        .execute(&mut *blocker)
        .await
        .unwrap();
    let cancelled = tokio::time::timeout(
        Duration::from_millis(300),
        store.publish_upload(&up, 5, "x"),
    )
    .await;
    assert!(
        cancelled.is_err(),
        "the publish finished under a held write lock"
    );
    sqlx::query("ROLLBACK")
        .execute(&mut *blocker)
        .await
        .unwrap();
    drop(blocker);
    // Every connection is back at NORMAL, the cancelled publish's too.
    assert_every_connection_syncs_normally(store).await;
    // Writes go on (no connection came back inside a transaction), and the upload, which
    // the cancelled publish left pending, publishes now.
    let published =
        tokio::time::timeout(Duration::from_secs(20), store.publish_upload(&up, 5, "abc"))
            .await
            .expect("a write after the cancelled publish waited for 20 s");
    assert_eq!(published.unwrap().sha256, "abc");
}

/// Holds every open connection of the pool at once and asks each for its `synchronous` level.
async fn assert_every_connection_syncs_normally(store: &Store) {
    let mut held = Vec::new();
    for _ in 0..store.pool.size() {
        held.push(store.pool.acquire().await.unwrap());
    }
    assert!(!held.is_empty());
    for conn in &mut held {
        let level: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(
            level, 1,
            "a pooled connection was left at synchronous = {level}"
        );
    }
}

/// Chunk reads from a SQLite file go through SQLite's blob I/O, and give the same bytes as
/// the query through sqlx: multi-page chunks, a one-row chunk, and sixteen reads at once
/// (more than may run at once). An in-memory database reads through sqlx.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_blob_reads_match_the_query_and_run_in_parallel() {
    let t = Tenant::open();
    let backend = super::testing::sqlite().await;
    let store = backend.store.clone();
    assert!(store.reads_chunks_as_blobs());
    let memory = Store::open("sqlite::memory:").await.unwrap();
    assert!(!memory.reads_chunks_as_blobs());

    let up = store.begin_upload(&t, header()).await.unwrap();
    // 60 000 rows of 24 bytes: 1.44 MB, over 21 of the 64 KiB pages; then one row.
    let sizes = [60_000u64, 1, 45_000, 60_000];
    let mut start = 0;
    for (chunk, rows) in sizes.iter().enumerate() {
        store
            .append_chunk(
                &up.id,
                chunk as i64,
                start,
                *rows,
                &rows_bytes(start, *rows),
            )
            .await
            .unwrap();
        start += rows;
    }
    store.publish_upload(&up, start, "").await.unwrap();
    let mut start = 0;
    for (chunk, rows) in sizes.iter().enumerate() {
        let blob = store.chunk_bytes(&up.id, chunk as i64).await.unwrap();
        let query = store
            .chunk_by_query(&up.id, chunk as i64)
            .await
            .unwrap()
            .expect("the chunk");
        assert_eq!(blob, rows_bytes(start, *rows), "chunk {chunk}");
        assert_eq!(blob, query, "chunk {chunk}");
        start += rows;
    }
    let reads = (0..16).map(|i| {
        let store = store.clone();
        let id = up.id.clone();
        tokio::spawn(async move { store.chunk_bytes(&id, i % 4).await.unwrap() })
    });
    let mut start_of = vec![0u64];
    for rows in sizes {
        start_of.push(start_of.last().unwrap() + rows);
    }
    for (i, read) in reads.enumerate() {
        let chunk = i % 4;
        assert_eq!(
            read.await.unwrap(),
            rows_bytes(start_of[chunk], sizes[chunk])
        );
    }
}

/// A chunk asked for after its data set was deleted is `Aborted`, also once another data
/// set's chunk has been stored where it was (SQLite may give the new row the deleted row's
/// rowid): the read looks the chunk up by data set and number, not by a remembered row.
/// A read is not held up by an upload writing at the same time.
#[tokio::test]
async fn a_blob_read_of_a_deleted_chunk_is_aborted_and_never_reads_its_successor() {
    let t = Tenant::open();
    let backend = super::testing::sqlite().await;
    let store = &backend.store;
    let first = store.begin_upload(&t, header()).await.unwrap();
    store
        .append_chunk(&first.id, 0, 0, 2, &rows_bytes(0, 2))
        .await
        .unwrap();
    store.publish_upload(&first, 2, "").await.unwrap();
    let rowid = |id: crate::ids::DatasetId| {
        let pool = store.pool.clone();
        async move {
            sqlx::query_scalar::<_, i64>("SELECT rowid FROM dataset_chunks WHERE dataset_id = $1")
                .bind(id.as_str().to_owned())
                .fetch_one(&pool)
                .await
                .unwrap()
        }
    };
    let first_row = rowid(first.id.clone()).await;
    store.delete_dataset(&t, &first.id).await.unwrap();
    let second = store.begin_upload(&t, header()).await.unwrap();
    store
        .append_chunk(&second.id, 0, 0, 2, &rows_bytes(100, 2))
        .await
        .unwrap();
    store.publish_upload(&second, 2, "").await.unwrap();
    assert_eq!(
        rowid(second.id.clone()).await,
        first_row,
        "the rowid was reused"
    );
    let err = store.chunk_bytes(&first.id, 0).await.unwrap_err();
    assert!(
        matches!(&err, Error::Aborted(m) if m.contains("deleted")),
        "{err:?}"
    );
    assert!(store.chunk_bytes(&second.id, 1).await.is_err());
    assert_eq!(
        store.chunk_bytes(&second.id, 0).await.unwrap(),
        rows_bytes(100, 2)
    );

    // An open write transaction (an upload's chunk not yet committed) does not block it.
    let pending = store.begin_upload(&t, header()).await.unwrap();
    let mut tx = store.begin_write().await.unwrap();
    sqlx::query(
        "INSERT INTO dataset_chunks (dataset_id, chunk, row_start, row_count, data) VALUES ($1, 0, 0, 1, $2)",
    )
    .bind(pending.id.as_str())
    .bind(rows_bytes(0, 1))
    .execute(&mut *tx)
    .await
    .unwrap();
    assert_eq!(
        store.chunk_bytes(&second.id, 0).await.unwrap(),
        rows_bytes(100, 2)
    );
    // Nor does it see the uncommitted chunk.
    assert!(store.chunk_bytes(&pending.id, 0).await.is_err());
    tx.rollback().await.unwrap();
}
