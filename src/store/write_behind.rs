//! Early write-back of appended chunks to the disk (a SQLite file only).
//!
//! Under WAL with `synchronous = NORMAL` a chunk insert puts its pages into the kernel's page
//! cache and returns. Linux starts writing dirty pages to the disk only once they pass
//! `dirty_background_ratio` of memory (10 %, 2.4 GB on the 24 GiB VM) or are older than
//! `dirty_expire_centisecs` (30 s by default, 600 s on that VM), so without help an
//! upload's disk writes all wait for the syncs of its checkpoints and of its publish, and run
//! after its CPU work instead of beside it. Here, after every [`WRITE_BEHIND_BYTES`] appended,
//! a thread of the store syncs the log and the database file, so the disk takes the upload's
//! bytes while the upload goes on. Three alternating rounds of four back-to-back 256 MB
//! uploads from Python (2026-12-24) averaged 185–240 MB/s per round with a sync every 2 MiB,
//! 173–215 MB/s every 8 MiB and 135–182 MB/s without.
//!
//! Durability does not depend on it: publishing an upload still syncs with
//! `synchronous = FULL` ([`super::Store::publish_upload`]). A sync that fails (the log may
//! not exist between checkpoints) is ignored.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;

/// Bytes appended between two background syncs (about every chunk of an upload).
pub(crate) const WRITE_BEHIND_BYTES: u64 = 2 << 20;

/// The background syncer of one SQLite database file; its thread ends when this is dropped.
#[derive(Debug)]
pub(crate) struct WriteBehind {
    /// Bytes appended since the last sync was asked for.
    pending: AtomicU64,
    /// Asks the thread for one sync of both files (at most one request waits).
    wake: mpsc::SyncSender<()>,
    /// Syncs completed (both files), for tests.
    #[cfg(test)]
    done: std::sync::Arc<AtomicU64>,
}

impl WriteBehind {
    /// Starts the syncer of the database file at `db` (its log is `<db>-wal`).
    pub(crate) fn start(db: &Path) -> std::io::Result<Self> {
        let files = [wal_path(db), db.to_path_buf()];
        let (wake, requests) = mpsc::sync_channel::<()>(1);
        #[cfg(test)]
        let done = std::sync::Arc::new(AtomicU64::new(0));
        #[cfg(test)]
        let counted = done.clone();
        std::thread::Builder::new()
            .name("mantra-write-behind".into())
            .spawn(move || {
                while requests.recv().is_ok() {
                    for path in &files {
                        if let Ok(file) = std::fs::File::open(path) {
                            let _ = file.sync_data();
                        }
                    }
                    #[cfg(test)]
                    counted.fetch_add(1, Ordering::SeqCst);
                }
            })?;
        Ok(Self {
            pending: AtomicU64::new(0),
            wake,
            #[cfg(test)]
            done,
        })
    }

    /// Counts `bytes` appended; asks for a sync once [`WRITE_BEHIND_BYTES`] have gathered
    /// (never waits: a sync already asked for covers these bytes too).
    pub(crate) fn wrote(&self, bytes: usize) {
        let total = self.pending.fetch_add(bytes as u64, Ordering::Relaxed) + bytes as u64;
        if total >= WRITE_BEHIND_BYTES {
            self.pending.store(0, Ordering::Relaxed);
            let _ = self.wake.try_send(());
        }
    }

    /// Syncs completed so far.
    #[cfg(test)]
    pub(crate) fn syncs(&self) -> u64 {
        self.done.load(Ordering::SeqCst)
    }
}

/// SQLite's write-ahead log of the database file `db`.
fn wal_path(db: &Path) -> PathBuf {
    let mut name = db.as_os_str().to_owned();
    name.push("-wal");
    PathBuf::from(name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    fn wait_for(syncer: &WriteBehind, syncs: u64) -> bool {
        let deadline = Instant::now() + Duration::from_secs(30);
        while syncer.syncs() < syncs {
            if Instant::now() > deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        true
    }

    /// A sync is asked for once the threshold is reached, not before, and it counts again
    /// from zero; missing files (no log yet) are no error.
    #[test]
    fn syncs_follow_the_bytes_appended() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("w.db");
        std::fs::write(&db, b"x").unwrap();
        let syncer = WriteBehind::start(&db).unwrap();
        syncer.wrote((WRITE_BEHIND_BYTES - 1) as usize);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(syncer.syncs(), 0, "below the threshold");
        syncer.wrote(1);
        assert!(wait_for(&syncer, 1), "no sync after the threshold");
        syncer.wrote((WRITE_BEHIND_BYTES / 2) as usize);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(syncer.syncs(), 1, "the count starts again after a sync");
        syncer.wrote((WRITE_BEHIND_BYTES / 2) as usize);
        assert!(wait_for(&syncer, 2));
        assert_eq!(wal_path(&db), dir.path().join("w.db-wal"));
    }
}
