//! For tests: a new, empty PostgreSQL database per test on the server that
//! `MANTRA_TEST_PG` names (`.ci/run` sets it; see docs/development.md, PostgreSQL tests).

use sqlx::{Connection, Executor, PgConnection};

/// The variable that names the test server.
pub const TEST_PG_VAR: &str = "MANTRA_TEST_PG";

/// The URL of a new database on the `MANTRA_TEST_PG` server, named after that URL's
/// database with a random suffix (so a CI run can drop its own). `None` when the variable
/// is not set, with one line on stderr (once per process) saying the PostgreSQL tests did
/// not run and why.
/// Panics if it is set and the server cannot be reached: a CI run must not skip silently.
pub async fn fresh_database(test: &str) -> Option<String> {
    let Ok(base) = std::env::var(TEST_PG_VAR) else {
        // Once per test binary, and past libtest's capture of passing tests' output (which
        // hooks only the print macros), so the skip is seen in a plain `cargo test`.
        static SAID: std::sync::Once = std::sync::Once::new();
        SAID.call_once(|| {
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "PostgreSQL tests did not run (first: {test}): {TEST_PG_VAR} is not set; set it \
                 to a postgres:// URL whose role may create databases \
                 (docs/development.md: PostgreSQL tests)"
            );
        });
        return None;
    };
    let (prefix, base_db, query) = split_url(&base)
        .unwrap_or_else(|| panic!("{TEST_PG_VAR} is not a postgres://…/database URL"));
    let name = format!("{base_db}_t_{:016x}", rand::random::<u64>());
    let mut conn = PgConnection::connect(&base)
        .await
        .unwrap_or_else(|e| panic!("{TEST_PG_VAR} is set but the server is unreachable: {e}"));
    conn.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE \"{name}\"")))
        .await
        .unwrap_or_else(|e| panic!("cannot create the test database {name}: {e}"));
    let _ = conn.close().await;
    Some(format!("{prefix}/{name}{query}"))
}

/// `postgres://user:pw@host:port/db?x=y` as (`postgres://user:pw@host:port`, `db`, `?x=y`).
fn split_url(url: &str) -> Option<(&str, &str, &str)> {
    let after_scheme = url.find("://")? + 3;
    let path_at = after_scheme + url[after_scheme..].find('/')?;
    let query_at = url[path_at..].find('?').map_or(url.len(), |q| path_at + q);
    let db = &url[path_at + 1..query_at];
    (!db.is_empty()).then_some((&url[..path_at], db, &url[query_at..]))
}

#[cfg(test)]
mod tests {
    #[test]
    fn test_database_urls_keep_everything_but_the_name() {
        assert_eq!(
            super::split_url("postgres://u:p@127.0.0.1:5432/ci_run?sslmode=disable"),
            Some((
                "postgres://u:p@127.0.0.1:5432",
                "ci_run",
                "?sslmode=disable"
            ))
        );
        assert_eq!(
            super::split_url("postgresql://h/db"),
            Some(("postgresql://h", "db", ""))
        );
        assert_eq!(super::split_url("postgres://h"), None);
        assert_eq!(super::split_url("postgres://h/"), None);
    }
}
