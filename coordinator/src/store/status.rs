//! A job's status, as the `jobs.status` column stores it.

/// Where a job stands. Stored as its lower-case name (`jobs.status`, TEXT).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, sqlx::Type)]
#[sqlx(type_name = "TEXT", rename_all = "lowercase")]
pub enum JobStatus {
    /// Waiting for a worker (new, re-queued after a crash, or interrupted).
    Pending,
    /// An attempt is under way on a worker or a Slurm task.
    Running,
    /// Ended with a result: the run completed its steps.
    Completed,
    /// Ended with a result: the run failed (a non-finite loss, say); failure is data.
    Failed,
    /// Ended with a result: the model predicts no positive (or only positives).
    Collapsed,
    /// Ended without a result: the run reported an error, or crashed its workers up to the
    /// crash limit. A later sweep of the same grid retries it.
    Error,
    /// Stopped at a rung by a pruned sweep (`jobs.rung`, `jobs.rung_metric`): no result,
    /// its checkpoint kept; a later promotion, or a run of the grid without `[prune]`,
    /// resumes it.
    Pruned,
}

impl JobStatus {
    pub const ALL: [JobStatus; 7] = [
        JobStatus::Pending,
        JobStatus::Running,
        JobStatus::Completed,
        JobStatus::Failed,
        JobStatus::Collapsed,
        JobStatus::Error,
        JobStatus::Pruned,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Pending => "pending",
            JobStatus::Running => "running",
            JobStatus::Completed => "completed",
            JobStatus::Failed => "failed",
            JobStatus::Collapsed => "collapsed",
            JobStatus::Error => "error",
            JobStatus::Pruned => "pruned",
        }
    }

    /// Whether the job has its result (completed, failed or collapsed).
    pub fn has_result(self) -> bool {
        matches!(
            self,
            JobStatus::Completed | JobStatus::Failed | JobStatus::Collapsed
        )
    }
}

impl std::fmt::Display for JobStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<JobStatus, String> {
        JobStatus::ALL
            .into_iter()
            .find(|j| j.as_str() == s)
            .ok_or_else(|| {
                format!(
                    "unknown job status `{s}` (expected one of {})",
                    JobStatus::ALL.map(|j| j.as_str()).join(", ")
                )
            })
    }
}

impl From<groundlab_shared::run::RunStatus> for JobStatus {
    fn from(s: groundlab_shared::run::RunStatus) -> JobStatus {
        use groundlab_shared::run::RunStatus;
        match s {
            RunStatus::Completed => JobStatus::Completed,
            RunStatus::Failed => JobStatus::Failed,
            RunStatus::Collapsed => JobStatus::Collapsed,
        }
    }
}

/// The job's status after an attempt that ended without a result, and the reason stored
/// with it: a crash re-queues the job until it has crashed `crash_limit` times; a reported
/// error ends it. `crashes` counts the crashes before this attempt. The store applies the
/// same rule to the counts it holds, so the dispatcher's view and the database agree.
pub fn after_lost_attempt(
    crashes: u32,
    crashed: bool,
    crash_limit: u32,
    reason: &str,
) -> (JobStatus, u32, String) {
    let crashes = crashes + crashed as u32;
    if crashed && crashes < crash_limit {
        (JobStatus::Pending, crashes, reason.to_string())
    } else if crashed {
        (
            JobStatus::Error,
            crashes,
            format!("worker died {crashes} times running this job (limit {crash_limit}); last: {reason}"),
        )
    } else {
        (JobStatus::Error, crashes, reason.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for s in JobStatus::ALL {
            assert_eq!(s.to_string().parse::<JobStatus>(), Ok(s));
        }
        assert!("done".parse::<JobStatus>().unwrap_err().contains("pending"));
    }
}
