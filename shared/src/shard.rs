//! What crosses the shared filesystem between the coordinator and Slurm array tasks: the
//! plan of a submission (which trials each array task runs), the result file each trial
//! leaves behind, and the progress file each running task keeps up to date.
//!
//! Workers on a cluster never open the SQLite file: they read the plan, write one result
//! file per trial (atomically: a temporary file renamed into place), and the coordinator
//! ingests the files. A file's name holds the job id and the attempt number, so a task that
//! Slurm runs twice writes the same file twice and the coordinator stores it once.

use crate::protocol::JobOrder;
use crate::run::{RunResult, RungReport};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One submission's plan: `shards[i]` is what array task `i` (counted over all of the
/// submission's arrays) runs, in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub protocol: u32,
    pub code_version: String,
    pub sweep: String,
    pub submission: i64,
    /// Where result and progress files go.
    pub results_dir: PathBuf,
    pub shards: Vec<Vec<JobOrder>>,
}

/// How one trial ended, as its result file tells.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Finished(Box<RunResult>),
    /// The trial stopped at its rung (a pruned sweep), checkpointed there.
    Rung(RungReport),
    /// The run could not be carried out (bad spec, unreadable checkpoint, …).
    Error {
        reason: String,
    },
}

/// The content of one result file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialReport {
    pub job_id: String,
    pub attempt: u32,
    pub code_version: String,
    /// `host`, `SLURM_ARRAY_JOB_ID_SLURM_ARRAY_TASK_ID`, … (for the log, not the numbers).
    pub ran_on: String,
    /// The checkpoint step the trial resumed from. The result file says it as well as the
    /// progress file: a short trial can start and end between two polls of the coordinator,
    /// whose progress file is then never read.
    #[serde(default)]
    pub resumed_from: Option<usize>,
    pub outcome: Outcome,
}

/// Where a running task says what it is doing (rewritten about once a second).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskProgress {
    pub shard: usize,
    pub job_id: String,
    pub attempt: u32,
    pub step: usize,
    pub total: usize,
    pub loss: f64,
    pub resumed_from: Option<usize>,
}

/// The result file of a job's attempt.
pub fn result_path(results_dir: &Path, job_id: &str, attempt: u32) -> PathBuf {
    results_dir.join(format!("{job_id}.a{attempt}.json"))
}

/// Parses a result file's name back into (job id, attempt); `None` for other files
/// (temporary files start with a dot).
pub fn parse_result_name(name: &str) -> Option<(&str, u32)> {
    if name.starts_with('.') {
        return None;
    }
    let stem = name.strip_suffix(".json")?;
    let (job, attempt) = stem.rsplit_once(".a")?;
    if job.is_empty() || !job.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    Some((job, attempt.parse().ok()?))
}

/// The progress file of an array task.
pub fn progress_path(results_dir: &Path, shard: usize) -> PathBuf {
    results_dir.join("progress").join(format!("{shard}.json"))
}

pub use crate::atomic::{write_atomic, write_atomic_unsynced};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn result_names_round_trip_and_other_files_are_not_results() {
        let p = result_path(Path::new("/r"), "0123abcdef", 3);
        let name = p.file_name().unwrap().to_str().unwrap();
        assert_eq!(parse_result_name(name), Some(("0123abcdef", 3)));
        assert_eq!(parse_result_name(".0123abcdef.a3.json.tmp-7"), None);
        assert_eq!(parse_result_name("progress"), None);
        assert_eq!(parse_result_name("notes.json"), None);
        assert_eq!(parse_result_name("zz.a1.json"), None);
        assert_eq!(parse_result_name("ab.ax.json"), None);
    }

    #[test]
    fn a_result_file_of_a_worker_that_did_not_say_where_it_resumed_still_reads() {
        let old = r#"{"job_id":"ab","attempt":1,"code_version":"0.1.0","ran_on":"h",
            "outcome":{"error":{"reason":"bad spec"}}}"#;
        let r: TrialReport = serde_json::from_str(old).unwrap();
        assert_eq!(r.resumed_from, None);
        let new = TrialReport {
            resumed_from: Some(40),
            ..r
        };
        let back: TrialReport =
            serde_json::from_str(&serde_json::to_string(&new).unwrap()).unwrap();
        assert_eq!(back, new);
    }
}
