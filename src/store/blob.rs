//! Chunk reads straight out of a SQLite file with SQLite's incremental blob I/O.
//!
//! Why not through sqlx: a 4 MiB chunk read by a `SELECT data …` is copied three times
//! after SQLite has it: SQLite assembles the blob from its overflow pages into a value,
//! sqlx duplicates that value into its row (`sqlite3_value_dup`), and the `Any` driver
//! copies it once more into its own row. `perf` of the server during downloads put those
//! two sqlx copies at 22 % of its CPU (2026-12-24). A blob handle reads the same bytes into
//! one buffer of ours, and with SQLite's direct overflow reads (on by default) a page that
//! is not in the write-ahead log goes from the file into that buffer with one `pread`.
//!
//! Each read runs in one read transaction: the chunk's rowid is looked up and its blob read
//! from the same snapshot, so a chunk deleted (and its rowid reused by another data set's
//! chunk) between the two cannot be mistaken for the one asked for.
//!
//! The connections are SQLite's own, opened read-only on the store's file beside sqlx's
//! pool, at most as many as reads may run at once, and kept for reuse; each is used by one
//! thread at a time.

use crate::error::{Error, Result};
use libsqlite3_sys as ffi;
use std::ffi::{CStr, CString, c_int};
use std::ptr::{NonNull, null_mut};
use std::sync::{Arc, Mutex};

/// How long a read waits on a lock (only WAL recovery takes one readers wait for).
const BUSY_TIMEOUT_MS: c_int = 60_000;

const SELECT_ROWID: &CStr =
    c"SELECT rowid FROM dataset_chunks WHERE dataset_id = ?1 AND chunk = ?2";

/// What SQLite refused: the step that failed and SQLite's message.
type SqliteError = String;

/// Opens read-only blob readers on one SQLite file.
pub(crate) struct BlobReaders {
    path: CString,
    idle: Mutex<Vec<Reader>>,
    /// Bounds the reads running at once, and so the readers open.
    permits: tokio::sync::Semaphore,
    parallel: usize,
}

impl std::fmt::Debug for BlobReaders {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BlobReaders")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl BlobReaders {
    /// Readers on the database file at `path`; opens one now, so a file SQLite cannot open
    /// this way (or that lacks the `dataset_chunks` table) is reported here, not per read.
    pub(crate) fn open(
        path: &std::path::Path,
        parallel: usize,
    ) -> std::result::Result<BlobReaders, SqliteError> {
        use std::os::unix::ffi::OsStrExt;
        let path = CString::new(path.as_os_str().as_bytes())
            .map_err(|_| "the database path holds a NUL byte".to_string())?;
        let first = Reader::open(&path)?;
        Ok(BlobReaders {
            path,
            idle: Mutex::new(vec![first]),
            permits: tokio::sync::Semaphore::new(parallel.max(1)),
            parallel: parallel.max(1),
        })
    }

    /// The bytes of chunk `chunk` of data set `dataset_id`, `None` if there is no such
    /// chunk (its data set was deleted, or never had it). Waits for a free read, then reads
    /// on the blocking pool.
    pub(crate) async fn read(
        self: &Arc<Self>,
        dataset_id: &str,
        chunk: i64,
    ) -> Result<Option<Vec<u8>>> {
        let _permit = self
            .permits
            .acquire()
            .await
            .map_err(|_| Error::Internal("read chunk: the readers are closed".into()))?;
        let readers = self.clone();
        let key = dataset_id.to_owned();
        tokio::task::spawn_blocking(move || readers.read_blocking(&key, chunk))
            .await
            .map_err(|e| Error::Internal(format!("read chunk: the reader stopped: {e}")))?
            .map_err(|e| Error::Internal(format!("read chunk: {e}")))
    }

    fn read_blocking(
        &self,
        dataset_id: &str,
        chunk: i64,
    ) -> std::result::Result<Option<Vec<u8>>, SqliteError> {
        let reader = self.idle.lock().map(|mut idle| idle.pop()).unwrap_or(None);
        let mut reader = match reader {
            Some(r) => r,
            None => Reader::open(&self.path)?,
        };
        let out = reader.read(dataset_id, chunk);
        // A reader that hit an SQLite error is closed rather than reused.
        if out.is_ok()
            && let Ok(mut idle) = self.idle.lock()
            && idle.len() < self.parallel
        {
            idle.push(reader);
        }
        out
    }

    /// Closes the idle readers (a reader in use goes back to the list when its read ends,
    /// and closes with the last handle).
    pub(crate) fn close_idle(&self) {
        if let Ok(mut idle) = self.idle.lock() {
            idle.clear();
        }
    }
}

/// One read-only SQLite connection and its prepared rowid lookup.
struct Reader {
    db: NonNull<ffi::sqlite3>,
    select: NonNull<ffi::sqlite3_stmt>,
}

// SAFETY: the connection is opened with SQLITE_OPEN_NOMUTEX (multi-thread mode), which
// allows using it from any thread as long as no two threads use it at once; a `Reader` is
// owned by one caller at a time (`&mut self` for every use), and SQLite is built
// thread-safe (libsqlite3-sys's bundled build sets SQLITE_THREADSAFE=1).
unsafe impl Send for Reader {}

impl Reader {
    fn open(path: &CStr) -> std::result::Result<Reader, SqliteError> {
        let mut db = null_mut();
        let flags =
            ffi::SQLITE_OPEN_READONLY | ffi::SQLITE_OPEN_NOMUTEX | ffi::SQLITE_OPEN_EXRESCODE;
        // SAFETY: `path` is NUL-terminated and `db` a valid out-pointer; on failure SQLite
        // may still hand back a handle, which is closed below.
        let rc = unsafe { ffi::sqlite3_open_v2(path.as_ptr(), &mut db, flags, std::ptr::null()) };
        let Some(db) = NonNull::new(db) else {
            return Err(format!(
                "open the database for blob reads: SQLite code {rc}"
            ));
        };
        if rc != ffi::SQLITE_OK {
            let message = error_message(db, "open the database for blob reads");
            // SAFETY: `db` came from sqlite3_open_v2 and nothing else holds it.
            unsafe { ffi::sqlite3_close(db.as_ptr()) };
            return Err(message);
        }
        // SAFETY: `db` is an open connection.
        unsafe { ffi::sqlite3_busy_timeout(db.as_ptr(), BUSY_TIMEOUT_MS) };
        let mut select = null_mut();
        // SAFETY: `db` is open, the SQL is NUL-terminated (-1: read to the NUL), and
        // `select` a valid out-pointer.
        let rc = unsafe {
            ffi::sqlite3_prepare_v2(
                db.as_ptr(),
                SELECT_ROWID.as_ptr(),
                -1,
                &mut select,
                null_mut(),
            )
        };
        match NonNull::new(select) {
            Some(select) if rc == ffi::SQLITE_OK => Ok(Reader { db, select }),
            _ => {
                let message = error_message(db, "prepare the chunk lookup");
                // SAFETY: as above; no statement was made.
                unsafe { ffi::sqlite3_close(db.as_ptr()) };
                Err(message)
            }
        }
    }

    /// Reads one chunk inside its own read transaction.
    fn read(
        &mut self,
        dataset_id: &str,
        chunk: i64,
    ) -> std::result::Result<Option<Vec<u8>>, SqliteError> {
        self.exec(c"BEGIN", "begin the read")?;
        let out = self.read_in_transaction(dataset_id, chunk);
        // A read transaction has nothing to keep: COMMIT ends it either way. If even that
        // fails the connection is in an unknown state, and the error makes the caller drop it.
        let end = self.exec(c"COMMIT", "end the read");
        match (out, end) {
            (Ok(bytes), Ok(())) => Ok(bytes),
            (Err(e), _) | (Ok(_), Err(e)) => Err(e),
        }
    }

    fn read_in_transaction(
        &mut self,
        dataset_id: &str,
        chunk: i64,
    ) -> std::result::Result<Option<Vec<u8>>, SqliteError> {
        let Some(rowid) = self.rowid(dataset_id, chunk)? else {
            return Ok(None);
        };
        let mut blob = null_mut();
        // SAFETY: `db` is open; the names are NUL-terminated; flags 0 opens it read-only.
        let rc = unsafe {
            ffi::sqlite3_blob_open(
                self.db.as_ptr(),
                c"main".as_ptr(),
                c"dataset_chunks".as_ptr(),
                c"data".as_ptr(),
                rowid,
                0,
                &mut blob,
            )
        };
        let Some(blob) = NonNull::new(blob).filter(|_| rc == ffi::SQLITE_OK) else {
            return Err(error_message(self.db, "open the chunk's blob"));
        };
        // SAFETY: `blob` is an open blob handle.
        let len = unsafe { ffi::sqlite3_blob_bytes(blob.as_ptr()) };
        let mut bytes = Vec::<u8>::with_capacity(len.max(0) as usize);
        // SAFETY: the buffer has room for `len` bytes; on SQLITE_OK SQLite wrote all of them,
        // and only then is the length set.
        let rc = unsafe {
            let rc = ffi::sqlite3_blob_read(blob.as_ptr(), bytes.as_mut_ptr().cast(), len, 0);
            if rc == ffi::SQLITE_OK {
                bytes.set_len(len.max(0) as usize);
            }
            rc
        };
        let read = if rc == ffi::SQLITE_OK {
            Ok(Some(bytes))
        } else {
            Err(error_message(self.db, "read the chunk's blob"))
        };
        // SAFETY: `blob` is open and closed once; a read-only handle's close cannot fail
        // in a way that loses anything.
        unsafe { ffi::sqlite3_blob_close(blob.as_ptr()) };
        read
    }

    /// The rowid of the chunk (`None`: no such chunk), looked up with the prepared statement.
    fn rowid(
        &mut self,
        dataset_id: &str,
        chunk: i64,
    ) -> std::result::Result<Option<i64>, SqliteError> {
        let stmt = self.select.as_ptr();
        let id_len =
            c_int::try_from(dataset_id.len()).map_err(|_| "data set id too long".to_string())?;
        // SAFETY: `stmt` is a prepared statement of this connection; SQLITE_TRANSIENT makes
        // SQLite copy the text before the call returns.
        let found = unsafe {
            ffi::sqlite3_reset(stmt);
            ffi::sqlite3_clear_bindings(stmt);
            let bound = ffi::sqlite3_bind_text(
                stmt,
                1,
                dataset_id.as_ptr().cast(),
                id_len,
                ffi::SQLITE_TRANSIENT(),
            ) == ffi::SQLITE_OK
                && ffi::sqlite3_bind_int64(stmt, 2, chunk) == ffi::SQLITE_OK;
            if !bound {
                Err(error_message(self.db, "bind the chunk lookup"))
            } else {
                match ffi::sqlite3_step(stmt) {
                    ffi::SQLITE_ROW => Ok(Some(ffi::sqlite3_column_int64(stmt, 0))),
                    ffi::SQLITE_DONE => Ok(None),
                    _ => Err(error_message(self.db, "look up the chunk")),
                }
            }
        };
        // SAFETY: as above; resetting releases the statement's hold on the snapshot's pages.
        unsafe { ffi::sqlite3_reset(stmt) };
        found
    }

    fn exec(&mut self, sql: &CStr, what: &str) -> std::result::Result<(), SqliteError> {
        // SAFETY: `db` is open and `sql` NUL-terminated; no callback, no error out-pointer.
        let rc = unsafe {
            ffi::sqlite3_exec(self.db.as_ptr(), sql.as_ptr(), None, null_mut(), null_mut())
        };
        if rc == ffi::SQLITE_OK {
            Ok(())
        } else {
            Err(error_message(self.db, what))
        }
    }
}

impl Drop for Reader {
    fn drop(&mut self) {
        // SAFETY: both were made by this reader and are released once, the statement first.
        unsafe {
            ffi::sqlite3_finalize(self.select.as_ptr());
            ffi::sqlite3_close(self.db.as_ptr());
        }
    }
}

/// SQLite's message for the last error on `db`, prefixed with what was being done.
fn error_message(db: NonNull<ffi::sqlite3>, what: &str) -> SqliteError {
    // SAFETY: `db` is an open connection; the message is NUL-terminated and copied at once.
    let (code, message) = unsafe {
        let code = ffi::sqlite3_extended_errcode(db.as_ptr());
        let message = ffi::sqlite3_errmsg(db.as_ptr());
        let text = if message.is_null() {
            String::new()
        } else {
            CStr::from_ptr(message).to_string_lossy().into_owned()
        };
        (code, text)
    };
    format!("{what}: {message} (SQLite code {code})")
}
