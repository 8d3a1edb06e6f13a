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
        gpus_per_task: None,
        cpus_per_task: 1,
        max_concurrent: None,
        extra: Vec::new(),
    }
}

/// One look at the submissions with a crash limit of 3, as a sync makes it.
async fn look(
    store: &Store,
    rec: &Recorder,
    subs: &mut Vec<Submission>,
    follow: &mut Follow,
) -> Synced {
    sync_once(store, rec, subs, 3, &mut Quiet, follow)
        .await
        .unwrap()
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
        compute: String::new(),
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

/// A sweep of `seeds` jobs submitted once to a recorder with `max_array` (one trial per
/// task).
struct Submitted {
    store: Store,
    grid: Grid,
    dir: Scratch,
    rec: Recorder,
    /// The jobs in queue order.
    jobs: Vec<String>,
    sub: Submission,
}

async fn submitted(name: &str, seeds: usize, max_array: usize) -> Submitted {
    let (store, grid, dir) = sweep_of(name, seeds).await;
    let rec = Recorder {
        max_array,
        ..Default::default()
    };
    let sub = submit_queue(&store, &grid, &dir, &rec).await;
    let jobs = store
        .held(sub.id)
        .await
        .unwrap()
        .into_iter()
        .map(|h| h.job.id)
        .collect();
    Submitted {
        store,
        grid,
        dir,
        rec,
        jobs,
        sub,
    }
}

/// Submits what the sweep's queue holds, as the backend's next round does.
async fn submit_queue(store: &Store, grid: &Grid, dir: &Scratch, rec: &Recorder) -> Submission {
    let limit = array_limit(rec, None).unwrap();
    let queue = store.queue(&grid.name, true).await.unwrap();
    let o = sbatch();
    submit(
        store,
        rec,
        &spec(grid, &dir.join("runs"), &o, limit),
        &queue,
        None,
    )
    .await
    .unwrap()
}

#[tokio::test]
async fn arrays_are_split_under_the_clusters_max_array_size() {
    let t = submitted("split", 5, 2).await;
    assert_eq!(
        array_limit(&t.rec, Some(4)).unwrap(),
        2,
        "the cluster's limit is the lower"
    );
    let tasks: Vec<usize> = t.rec.submitted.borrow().iter().map(|s| s.1).collect();
    assert_eq!(tasks, [2, 2, 1]);
    assert_eq!(
        t.sub.arrays,
        [
            ("1001".to_string(), 0, 2),
            ("1002".to_string(), 2, 2),
            ("1003".to_string(), 4, 1)
        ]
    );
    assert_eq!(t.sub.array_of(3), Some(("1002", 1)));
    assert_eq!(t.sub.state, "active");
    // The store has the same arrays: a restarted coordinator follows them.
    let again = t.store.submissions(Some(&t.grid.name), true).await.unwrap();
    assert_eq!(again[0].arrays, t.sub.arrays);
    assert_eq!(plan_of(&t.sub).len(), 5);
}

#[tokio::test]
async fn a_lost_task_costs_its_trial_one_crash_and_the_trial_is_submitted_again() {
    let t = submitted("lost", 2, 100).await;
    let (a, b) = (t.jobs[0].clone(), t.jobs[1].clone());
    assert_eq!(plan_of(&t.sub), [(a.clone(), 1), (b.clone(), 1)]);
    // Both tasks ran; task 0 left its result, task 1 was killed by the node's OOM killer.
    write_result(&t.sub, &a, 1);
    t.rec.states.borrow_mut().insert(
        "1001".into(),
        [(1, "OUT_OF_MEMORY (exit 0:125)".to_string())].into(),
    );
    let mut subs = vec![t.sub.clone()];
    let s = look(&t.store, &t.rec, &mut subs, &mut Follow::default()).await;
    assert_eq!(
        (s.ingested, s.lost, s.errors, s.ended_submissions),
        (1, 1, 0, 1)
    );
    assert!(
        subs.is_empty(),
        "the ended submission is no longer followed"
    );
    assert_eq!(
        t.store.job_status(&a).await.unwrap(),
        Some(JobStatus::Completed)
    );
    assert_eq!(
        t.store.job_status(&b).await.unwrap(),
        Some(JobStatus::Pending)
    );
    let status = crate::query::status(&t.store, Some(&t.grid.name))
        .await
        .unwrap();
    assert!(status.contains("1 completed, 1 pending"), "{status}");
    let queue = t.store.queue(&t.grid.name, true).await.unwrap();
    assert_eq!((queue.len(), queue[0].crashes), (1, 1));
    // The next round submits b alone, as attempt 2 (it resumes from its checkpoint).
    let sub2 = submit_queue(&t.store, &t.grid, &t.dir, &t.rec).await;
    assert_eq!(plan_of(&sub2), [(b.clone(), 2)]);
    assert_eq!(t.rec.submitted.borrow().len(), 2);
}

#[tokio::test]
async fn a_trial_that_slurm_ran_twice_is_ingested_once() {
    let t = submitted("twice", 1, 100).await;
    let a = t.jobs[0].clone();
    // The task wrote its result, then Slurm requeued it (node failure): it is live again.
    write_result(&t.sub, &a, 1);
    t.rec.live.borrow_mut().push(LiveTask {
        array: "1001".into(),
        task: 0,
        state: "RUNNING".into(),
        reason: "None".into(),
    });
    let mut subs = vec![t.sub.clone()];
    let mut follow = Follow::default();
    let s = look(&t.store, &t.rec, &mut subs, &mut follow).await;
    assert_eq!((s.ingested, s.ended_submissions), (1, 0));
    // Its second run writes the same file again and ends.
    write_result(&t.sub, &a, 1);
    t.rec.live.borrow_mut().clear();
    let s = look(&t.store, &t.rec, &mut subs, &mut follow).await;
    assert_eq!((s.ingested, s.lost, s.ended_submissions), (0, 0, 1));
    let jobs = crate::query::export(
        &t.store,
        Some(&t.grid.name),
        crate::query::ExportWhat::Jobs,
        crate::query::ExportFormat::Csv,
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
    let t = submitted("prep", 2, 100).await;
    // As if the coordinator had died between recording and the end of submitting.
    t.store
        .set_submission_state(t.sub.id, "preparing")
        .await
        .unwrap();
    let mut subs = t.store.submissions(Some(&t.grid.name), true).await.unwrap();
    let s = look(&t.store, &t.rec, &mut subs, &mut Follow::default()).await;
    assert_eq!(
        *t.rec.cancelled.borrow(),
        std::slice::from_ref(&t.sub.job_name)
    );
    assert_eq!((s.lost, s.ended_submissions), (0, 1));
    let queue = t.store.queue(&t.grid.name, true).await.unwrap();
    assert_eq!(queue.len(), 2, "both trials back in the queue");
    assert!(queue.iter().all(|j| j.crashes == 0), "uncharged");
}

#[tokio::test]
async fn cuda_trials_on_tasks_with_gpus_run_on_the_tasks_own_gpu() {
    let name = "gpus";
    let dir = Scratch::new("groundlab-slurm-unit", name);
    let place = Placement {
        runs_dir: dir.join("runs"),
        data_cache: dir.join("data"),
    };
    let text = format!(
        "name = \"{name}\"\n[grid]\narchs = [\"lstm_flat\"]\nlrs = [1e-3]\nseeds = 2\nconditions = [{{ hidden = 8, layers = 1 }}]\n[fixed]\nsteps = 2\ndevice = \"cuda:3\"\n"
    );
    let grid = Grid::parse(name, &text, &dir.join("grid.toml"), &place).unwrap();
    let store = Store::open_writer(&dir.join("g.db")).await.unwrap();
    store.register(&grid).await.unwrap();
    let rec = Recorder {
        max_array: 10,
        ..Default::default()
    };
    // No GPU asked for: refused before anything is submitted, with the fix.
    let e = check_devices(&sbatch(), (2, 2)).unwrap_err().to_string();
    assert!(
        e.contains("2 of 2 trials ask for CUDA") && e.contains("--gpus-per-task 1"),
        "{e}"
    );
    let o = SbatchOptions {
        gpus_per_task: Some(1),
        ..sbatch()
    };
    check_devices(&o, (2, 2)).unwrap();
    let queue = store.queue(name, true).await.unwrap();
    let sub = submit(
        &store,
        &rec,
        &spec(&grid, &dir.join("runs"), &o, 10),
        &queue,
        None,
    )
    .await
    .unwrap();
    let plan: Plan =
        serde_json::from_slice(&std::fs::read(sub.dir.join("plan.json")).unwrap()).unwrap();
    let devices: Vec<&str> = plan
        .shards
        .iter()
        .map(|s| s[0].spec.device.as_str())
        .collect();
    assert_eq!(
        devices,
        ["cuda:0", "cuda:0"],
        "each task's one GPU, whatever the grid named"
    );
    // The job keeps its identity: the GPU index is placement.
    assert_eq!(plan.shards[0][0].job_id, queue[0].id);
    let d = describe_placement(
        &SlurmOptions {
            backend: Backend::Slurm,
            sbatch: o.clone(),
            per_task: 2,
            max_array_size: None,
            no_wait: false,
            poll: Duration::from_secs(1),
        },
        (5, 5),
    );
    assert_eq!(
        d[0],
        "placement (Slurm): 5 trials in 3 array tasks of up to 2 trials run in turn; each task asks for 1 CPUs, 1 GPU"
    );
    assert!(
        d[1].contains("5 CUDA trials run on their task's GPU, as cuda:0"),
        "{d:?}"
    );
}
