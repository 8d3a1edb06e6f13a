//! The Slurm backend's logic (`submit`, `sync_once`, `run`) driven by a recording
//! [`Cluster`] double on a real SQLite file, with result files written as array tasks
//! write them. The real cluster's end-to-end tests are in `tests/tests/slurm.rs`.

use super::cluster::{Cluster, LiveTask, SbatchOptions, SlurmError};
use super::*;
use crate::grid::{Grid, Placement};
use groundlab_shared::run::{RunResult, RunStatus};
use groundlab_tests::Scratch;
use std::cell::RefCell;

/// Records every call; answers from what the test set.
#[derive(Default)]
struct Recorder {
    /// (job name, tasks) per `submit_array`, in order.
    submitted: RefCell<Vec<(String, usize)>>,
    /// What `live_tasks` answers.
    live: RefCell<Vec<LiveTask>>,
    /// What `final_states` answers, per array.
    states: RefCell<BTreeMap<String, BTreeMap<usize, String>>>,
    cancelled: RefCell<Vec<String>>,
    max_array: usize,
}

impl Cluster for Recorder {
    fn submit_array(
        &self,
        _script: &Path,
        tasks: usize,
        job_name: &str,
        _log_dir: &Path,
        _workdir: &Path,
        _o: &SbatchOptions,
    ) -> Result<String, SlurmError> {
        let mut s = self.submitted.borrow_mut();
        s.push((job_name.to_string(), tasks));
        Ok((1000 + s.len()).to_string())
    }
    fn live_tasks(&self, _arrays: &[String]) -> Result<Vec<LiveTask>, SlurmError> {
        Ok(self.live.borrow().clone())
    }
    fn final_states(&self, array: &str) -> BTreeMap<usize, String> {
        self.states.borrow().get(array).cloned().unwrap_or_default()
    }
    fn cancel_by_name(&self, job_name: &str) -> Result<(), SlurmError> {
        self.cancelled.borrow_mut().push(job_name.to_string());
        Ok(())
    }
    fn max_array_size(&self) -> Result<usize, SlurmError> {
        Ok(self.max_array)
    }
}

struct Quiet;
impl Monitor for Quiet {}

/// A store holding a registered grid of `seeds` LSTM jobs, and its scratch directory.
async fn sweep_of(name: &str, seeds: usize) -> (Store, Grid, Scratch) {
    let dir = Scratch::new("groundlab-slurm-unit", name);
    let place = Placement {
        runs_dir: dir.join("runs"),
        data_cache: dir.join("data"),
    };
    let text = format!(
        "name = \"{name}\"\n[grid]\narchs = [\"lstm_flat\"]\nlrs = [1e-3]\nseeds = {seeds}\nconditions = [{{ hidden = 8, layers = 1 }}]\n[fixed]\nsteps = 2\n"
    );
    let grid = Grid::parse(name, &text, &dir.join("grid.toml"), &place).unwrap();
    let store = Store::open_writer(&dir.join("g.db")).await.unwrap();
    store.register(&grid).await.unwrap();
    (store, grid, dir)
}

fn spec<'a>(
    grid: &'a Grid,
    runs: &'a Path,
    sbatch: &'a SbatchOptions,
    max_array: usize,
) -> SubmitSpec<'a> {
    SubmitSpec {
        sweep: &grid.name,
        runs_dir: runs,
        worker_bin: Path::new("/bin/worker"),
        threads: 1,
        per_task: 1,
        max_array,
        sbatch,
    }
}

fn sbatch() -> SbatchOptions {
    SbatchOptions {
        partition: None,
        account: None,
        time: None,
        mem: None,
        gres: None,
        cpus_per_task: 1,
        max_concurrent: None,
        extra: Vec::new(),
    }
}

/// Writes the result file that the array task running `job`'s `attempt` leaves.
fn write_result(sub: &Submission, job: &str, attempt: u32) {
    let r = RunResult {
        status: RunStatus::Completed,
        reason: None,
        steps_done: 2,
        parameters: 1,
        evals: Vec::new(),
        curve: Vec::new(),
        train_seconds: 0.0,
        eval_seconds: 0.0,
    };
    let report = TrialReport {
        job_id: job.into(),
        attempt,
        code_version: CODE_VERSION.into(),
        ran_on: "test".into(),
        resumed_from: None,
        outcome: Outcome::Finished(Box::new(r)),
    };
    let path = shard::result_path(&sub.results_dir(), job, attempt);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, serde_json::to_vec(&report).unwrap()).unwrap();
}

/// Which trial each shard of a submission's plan runs: (job, attempt) per shard.
fn plan_of(sub: &Submission) -> Vec<(String, u32)> {
    let plan: Plan =
        serde_json::from_slice(&std::fs::read(sub.dir.join("plan.json")).unwrap()).unwrap();
    plan.shards
        .iter()
        .map(|s| (s[0].job_id.clone(), s[0].attempt))
        .collect()
}

#[tokio::test]
async fn arrays_are_split_under_the_clusters_max_array_size() {
    let (store, grid, dir) = sweep_of("split", 5).await;
    let rec = Recorder {
        max_array: 2,
        ..Default::default()
    };
    let limit = array_limit(&rec, Some(4)).unwrap();
    assert_eq!(limit, 2, "the cluster's limit is the lower");
    let o = sbatch();
    let queue = store.queue(&grid.name).await.unwrap();
    let sub = submit(
        &store,
        &rec,
        &spec(&grid, &dir.join("runs"), &o, limit),
        &queue,
    )
    .await
    .unwrap();
    let tasks: Vec<usize> = rec.submitted.borrow().iter().map(|s| s.1).collect();
    assert_eq!(tasks, [2, 2, 1]);
    assert_eq!(
        sub.arrays,
        [
            ("1001".to_string(), 0, 2),
            ("1002".to_string(), 2, 2),
            ("1003".to_string(), 4, 1)
        ]
    );
    assert_eq!(sub.array_of(3), Some(("1002", 1)));
    assert_eq!(sub.state, "active");
    // The store has the same arrays: a restarted coordinator follows them.
    let again = store.submissions(Some(&grid.name), true).await.unwrap();
    assert_eq!(again[0].arrays, sub.arrays);
    assert_eq!(plan_of(&sub).len(), 5);
}

#[tokio::test]
async fn a_lost_task_costs_its_trial_one_crash_and_the_trial_is_submitted_again() {
    let (store, grid, dir) = sweep_of("lost", 2).await;
    let rec = Recorder {
        max_array: 100,
        ..Default::default()
    };
    let o = sbatch();
    let runs = dir.join("runs");
    let queue = store.queue(&grid.name).await.unwrap();
    let (a, b) = (queue[0].id.clone(), queue[1].id.clone());
    let sub = submit(&store, &rec, &spec(&grid, &runs, &o, 100), &queue)
        .await
        .unwrap();
    assert_eq!(plan_of(&sub), [(a.clone(), 1), (b.clone(), 1)]);
    // Both tasks ran; task 0 left its result, task 1 was killed by the node's OOM killer.
    write_result(&sub, &a, 1);
    rec.states.borrow_mut().insert(
        "1001".into(),
        [(1, "OUT_OF_MEMORY (exit 0:125)".to_string())].into(),
    );
    let mut subs = vec![sub];
    let s = sync_once(
        &store,
        &rec,
        &mut subs,
        3,
        &mut Quiet,
        &mut Follow::default(),
    )
    .await
    .unwrap();
    assert_eq!(
        (s.ingested, s.lost, s.errors, s.ended_submissions),
        (1, 1, 0, 1)
    );
    assert!(
        subs.is_empty(),
        "the ended submission is no longer followed"
    );
    assert_eq!(
        store.job_status(&a).await.unwrap(),
        Some(JobStatus::Completed)
    );
    assert_eq!(
        store.job_status(&b).await.unwrap(),
        Some(JobStatus::Pending)
    );
    let status = crate::query::status(&store, Some(&grid.name))
        .await
        .unwrap();
    assert!(status.contains("1 completed, 1 pending"), "{status}");
    // The next round submits b alone, as attempt 2 (it resumes from its checkpoint).
    let queue = store.queue(&grid.name).await.unwrap();
    assert_eq!((queue.len(), queue[0].crashes), (1, 1));
    let sub2 = submit(&store, &rec, &spec(&grid, &runs, &o, 100), &queue)
        .await
        .unwrap();
    assert_eq!(plan_of(&sub2), [(b.clone(), 2)]);
    assert_eq!(rec.submitted.borrow().len(), 2);
}

#[tokio::test]
async fn a_trial_that_slurm_ran_twice_is_ingested_once() {
    let (store, grid, dir) = sweep_of("twice", 1).await;
    let rec = Recorder {
        max_array: 100,
        ..Default::default()
    };
    let o = sbatch();
    let queue = store.queue(&grid.name).await.unwrap();
    let a = queue[0].id.clone();
    let sub = submit(
        &store,
        &rec,
        &spec(&grid, &dir.join("runs"), &o, 100),
        &queue,
    )
    .await
    .unwrap();
    // The task wrote its result, then Slurm requeued it (node failure): it is live again.
    write_result(&sub, &a, 1);
    rec.live.borrow_mut().push(LiveTask {
        array: "1001".into(),
        task: 0,
        state: "RUNNING".into(),
        reason: "None".into(),
    });
    let mut subs = vec![sub.clone()];
    let mut follow = Follow::default();
    let s = sync_once(&store, &rec, &mut subs, 3, &mut Quiet, &mut follow)
        .await
        .unwrap();
    assert_eq!((s.ingested, s.ended_submissions), (1, 0));
    // Its second run writes the same file again and ends.
    write_result(&sub, &a, 1);
    rec.live.borrow_mut().clear();
    let s = sync_once(&store, &rec, &mut subs, 3, &mut Quiet, &mut follow)
        .await
        .unwrap();
    assert_eq!((s.ingested, s.lost, s.ended_submissions), (0, 0, 1));
    let jobs = crate::query::export(
        &store,
        Some(&grid.name),
        crate::query::ExportWhat::Jobs,
        crate::query::Format::Csv,
    )
    .await
    .unwrap();
    assert_eq!(jobs.lines().count(), 2, "one job: {jobs}");
    assert!(
        jobs.contains(",completed,1,0,"),
        "one attempt, no crash: {jobs}"
    );
}

#[tokio::test]
async fn a_submission_left_preparing_is_cancelled_by_name_and_its_trials_released() {
    let (store, grid, dir) = sweep_of("prep", 2).await;
    let rec = Recorder {
        max_array: 100,
        ..Default::default()
    };
    let o = sbatch();
    let queue = store.queue(&grid.name).await.unwrap();
    let sub = submit(
        &store,
        &rec,
        &spec(&grid, &dir.join("runs"), &o, 100),
        &queue,
    )
    .await
    .unwrap();
    // As if the coordinator had died between recording and the end of submitting.
    store
        .set_submission_state(sub.id, "preparing")
        .await
        .unwrap();
    let mut subs = store.submissions(Some(&grid.name), true).await.unwrap();
    let s = sync_once(
        &store,
        &rec,
        &mut subs,
        3,
        &mut Quiet,
        &mut Follow::default(),
    )
    .await
    .unwrap();
    assert_eq!(*rec.cancelled.borrow(), std::slice::from_ref(&sub.job_name));
    assert_eq!((s.lost, s.ended_submissions), (0, 1));
    let queue = store.queue(&grid.name).await.unwrap();
    assert_eq!(queue.len(), 2, "both trials back in the queue");
    assert!(queue.iter().all(|j| j.crashes == 0), "uncharged");
}
