//! The one way a handler runs core matrix work: on [`crate::linalg::pool::global`], so the
//! number of threads that multiply matrices (each reserving faer's 2·L3 packing buffer, 960 MiB
//! of address space on the build machine) is bounded whatever the load (`linalg::pool` docs).
//!
//! The calling task waits on tokio's blocking pool, which does no matrix work itself; a job that
//! panics is contained by the pool and reported as INTERNAL (a bug, never client input).

use crate::error::Error;

/// Runs `job` on the compute pool and waits for it off the runtime. `what` names the job in
/// the INTERNAL error of a panic or a lost task.
pub(crate) async fn run<R, F>(what: &'static str, job: F) -> Result<R, Error>
where
    R: Send + 'static,
    F: FnOnce() -> R + Send + 'static,
{
    tokio::task::spawn_blocking(move || crate::linalg::pool::global().run(job))
        .await
        .map_err(|e| Error::Internal(format!("the {what} task failed: {e}")))?
        .map_err(|panic| Error::Internal(format!("the {what} task panicked: {panic}")))
}

/// [`run`] for a job that returns a domain result.
pub(crate) async fn try_run<R, F>(what: &'static str, job: F) -> Result<R, Error>
where
    R: Send + 'static,
    F: FnOnce() -> Result<R, Error> + Send + 'static,
{
    run(what, job).await?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_panicking_job_is_an_internal_error_naming_the_job() {
        let r: Result<(), Error> = run("probe", || panic!("boom")).await;
        match r {
            Err(Error::Internal(m)) => assert!(m.contains("probe") && m.contains("boom"), "{m}"),
            other => panic!("expected INTERNAL, got {other:?}"),
        }
    }

    #[tokio::test]
    async fn a_job_runs_on_a_compute_thread() {
        let name = run("probe", || std::thread::current().name().map(String::from))
            .await
            .unwrap();
        let pool = crate::linalg::pool::global();
        if pool.threads() > 0 {
            assert!(name.unwrap_or_default().starts_with("mantra-compute-"));
        }
    }
}
