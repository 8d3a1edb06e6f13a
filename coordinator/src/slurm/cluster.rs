//! Talking to Slurm: `sbatch`, `squeue`, `scontrol`, `sacct` and `scancel`, run as
//! programs with argument vectors (never through a shell), and the batch scripts.
//!
//! Nothing from a grid file reaches a shell: sbatch options travel as separate arguments,
//! and the one shell script we write holds only paths and numbers, each single-quoted by
//! [`sh_quote`].

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("cannot run `{program}` ({source}): is Slurm installed and on PATH?")]
    Spawn {
        program: String,
        #[source]
        source: std::io::Error,
    },
    #[error("`{command}` failed ({status}): {stderr}")]
    Failed {
        command: String,
        status: String,
        stderr: String,
    },
    #[error("`{command}` printed something unexpected: {output:?}")]
    Unexpected { command: String, output: String },
}

/// Runs a Slurm client program; its stdout on success.
fn run(program: &str, args: &[String]) -> Result<String, SlurmError> {
    let out = Command::new(program)
        .args(args)
        .output()
        .map_err(|source| SlurmError::Spawn {
            program: program.to_string(),
            source,
        })?;
    if !out.status.success() {
        return Err(SlurmError::Failed {
            command: format!("{program} {}", args.join(" ")),
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Quotes a string for a POSIX shell: single quotes, each `'` written as `'\''`.
pub fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The cluster's `MaxArraySize`: an array's task ids must be below it.
pub fn max_array_size() -> Result<usize, SlurmError> {
    let text = run("scontrol", &["show".into(), "config".into()])?;
    parse_max_array_size(&text).ok_or_else(|| SlurmError::Unexpected {
        command: "scontrol show config".into(),
        output: "no MaxArraySize line".into(),
    })
}

pub fn parse_max_array_size(config: &str) -> Option<usize> {
    config.lines().find_map(|l| {
        let (k, v) = l.split_once('=')?;
        (k.trim() == "MaxArraySize")
            .then(|| v.trim().parse().ok())
            .flatten()
    })
}

/// What `sbatch` gets besides the array and the script.
#[derive(Clone, Debug, Default)]
pub struct SbatchOptions {
    pub partition: Option<String>,
    pub account: Option<String>,
    pub time: Option<String>,
    pub mem: Option<String>,
    pub gres: Option<String>,
    /// GPUs per array task (`--ntasks=1 --gpus-per-task=N`).
    pub gpus_per_task: Option<usize>,
    pub cpus_per_task: usize,
    pub max_concurrent: Option<usize>,
    /// Further `sbatch` options, one argument each (`--qos=long`, `--constraint=a100`).
    pub extra: Vec<String>,
}

impl SbatchOptions {
    /// Refuses values that no Slurm option takes (control characters, empty strings): they
    /// can only be mistakes, and would be confusing in sbatch's own error.
    /// The options that take a value, by their sbatch (and our) name.
    fn named(&self) -> [(&'static str, &Option<String>); 5] {
        [
            ("partition", &self.partition),
            ("account", &self.account),
            ("time", &self.time),
            ("mem", &self.mem),
            ("gres", &self.gres),
        ]
    }

    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in self.named() {
            let flag = format!("--{name}");
            if let Some(v) = v {
                if v.is_empty() || v.chars().any(|c| c.is_control() || c.is_whitespace()) {
                    return Err(format!(
                        "{flag} {v:?}: must be a non-empty value without spaces or control characters"
                    ));
                }
            }
        }
        for e in &self.extra {
            if !e.starts_with("--") || e.chars().any(char::is_control) {
                return Err(format!(
                    "--sbatch-arg {e:?}: give one long sbatch option per flag, like --sbatch-arg=--qos=long"
                ));
            }
        }
        if self.max_concurrent == Some(0) {
            return Err("--max-concurrent 0: must be at least 1".into());
        }
        if self.gpus_per_task == Some(0) {
            return Err(
                "--gpus-per-task 0: must be at least 1 (leave it out for CPU tasks)".into(),
            );
        }
        Ok(())
    }

    /// Whether the array tasks get GPUs (`--gpus-per-task`, or a `gpu` in `--gres`).
    pub fn has_gpus(&self) -> bool {
        self.gpus_per_task.is_some()
            || self
                .gres
                .as_deref()
                .is_some_and(|g| g.split(',').any(|r| r == "gpu" || r.starts_with("gpu:")))
    }
}

/// `%` starts a pattern in sbatch's file names; `%%` is a literal one.
fn sbatch_path(p: &Path) -> String {
    p.display().to_string().replace('%', "%%")
}

/// Submits `script` as an array of `tasks` tasks; returns the array's job id.
pub fn submit_array(
    script: &Path,
    tasks: usize,
    job_name: &str,
    log_dir: &Path,
    workdir: &Path,
    o: &SbatchOptions,
) -> Result<String, SlurmError> {
    let args = sbatch_args(script, tasks, job_name, log_dir, workdir, o);
    let out = run("sbatch", &args)?;
    // `--parsable` prints `jobid` or `jobid;cluster`.
    let id = out.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return Err(SlurmError::Unexpected {
            command: "sbatch --parsable".into(),
            output: out,
        });
    }
    Ok(id)
}

/// The arguments of [`submit_array`]'s `sbatch`.
fn sbatch_args(
    script: &Path,
    tasks: usize,
    job_name: &str,
    log_dir: &Path,
    workdir: &Path,
    o: &SbatchOptions,
) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "--parsable".into(),
        format!("--job-name={job_name}"),
        match o.max_concurrent {
            Some(m) => format!("--array=0-{}%{m}", tasks - 1),
            None => format!("--array=0-{}", tasks - 1),
        },
        format!("--output={}/%A_%a.out", sbatch_path(log_dir)),
        "--open-mode=append".into(),
        format!("--chdir={}", workdir.display()),
        format!("--cpus-per-task={}", o.cpus_per_task.max(1)),
    ];
    if let Some(g) = o.gpus_per_task {
        // --gpus-per-task counts per task: each array task is one.
        args.push("--ntasks=1".into());
        args.push(format!("--gpus-per-task={g}"));
    }
    for (k, v) in o.named() {
        if let Some(v) = v {
            args.push(format!("--{k}={v}"));
        }
    }
    args.extend(o.extra.iter().cloned());
    args.push(script.display().to_string());
    args
}

/// The batch script's form of [`crate::backend::MIMALLOC_PURGE`] (a value the user set is kept).
const MIMALLOC: &str = "export MIMALLOC_PURGE_DELAY=\"${MIMALLOC_PURGE_DELAY:--1}\"";

/// The batch script of one array: the worker runs shard `first_shard + $SLURM_ARRAY_TASK_ID`.
pub fn batch_script(
    header: &str,
    worker: &Path,
    plan: &Path,
    first_shard: usize,
    threads: usize,
) -> String {
    let header: String = header
        .lines()
        .map(|l| format!("# {l}\n"))
        .collect::<Vec<_>>()
        .concat();
    format!(
        "#!/bin/sh\n{header}# Generated by `coordinator sweep --backend slurm`; every value is quoted.\nexport RAYON_NUM_THREADS={threads}\n{MIMALLOC}\nexec {} run-shard --plan {} --shard-offset {first_shard}\n",
        sh_quote(&worker.display().to_string()),
        sh_quote(&plan.display().to_string()),
    )
}

/// A task that Slurm still holds (pending, running, completing…).
#[derive(Clone, Debug, PartialEq)]
pub struct LiveTask {
    pub array: String,
    pub task: usize,
    pub state: String,
    pub reason: String,
}

/// The tasks of these arrays that Slurm has not finished with. Arrays Slurm no longer
/// knows have none.
pub fn live_tasks(arrays: &[String]) -> Result<Vec<LiveTask>, SlurmError> {
    if arrays.is_empty() {
        return Ok(Vec::new());
    }
    let args: Vec<String> = vec![
        "--noheader".into(),
        "--array".into(),
        format!("--jobs={}", arrays.join(",")),
        "--format=%F|%K|%T|%r".into(),
    ];
    match run("squeue", &args) {
        Ok(text) => Ok(parse_squeue(&text)),
        // Every id unknown (purged after MinJobAge): nothing is live.
        Err(SlurmError::Failed { stderr, .. }) if stderr.contains("Invalid job id") => {
            Ok(Vec::new())
        }
        Err(e) => Err(e),
    }
}

pub fn parse_squeue(text: &str) -> Vec<LiveTask> {
    text.lines()
        .filter_map(|l| {
            let mut f = l.trim().split('|');
            let array = f.next()?.to_string();
            let tasks = f.next()?;
            let state = f.next()?.to_string();
            let reason = f.next().unwrap_or("").to_string();
            Some(
                expand_ids(tasks)
                    .into_iter()
                    .map(move |task| LiveTask {
                        array: array.clone(),
                        task,
                        state: state.clone(),
                        reason: reason.clone(),
                    })
                    .collect::<Vec<_>>(),
            )
        })
        .flatten()
        .collect()
}

/// `3`, `0-4`, `[0-4%2]`, `1,3,5-6` → the task ids.
fn expand_ids(s: &str) -> Vec<usize> {
    let s = s.trim().trim_start_matches('[').trim_end_matches(']');
    let s = s.split('%').next().unwrap_or("");
    let mut out = Vec::new();
    for part in s.split(',') {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    out.extend(a..=b);
                }
            }
            None => {
                if let Ok(a) = part.parse() {
                    out.push(a);
                }
            }
        }
    }
    out
}

/// How an array's finished tasks ended: task id → `STATE (exit a:b)`. From `sacct` where
/// accounting exists, else from the controller's records (`scontrol show job`, kept for
/// MinJobAge). Tasks neither knows are missing from the map.
pub fn final_states(array: &str) -> BTreeMap<usize, String> {
    let sacct = run(
        "sacct",
        &[
            "--noheader".into(),
            "--parsable2".into(),
            "--allocations".into(),
            format!("--jobs={array}"),
            "--format=JobID,State,ExitCode".into(),
        ],
    );
    if let Ok(text) = sacct {
        let m = parse_sacct(&text);
        if !m.is_empty() {
            return m;
        }
    }
    match run(
        "scontrol",
        &[
            "--oneliner".into(),
            "show".into(),
            "job".into(),
            array.into(),
        ],
    ) {
        Ok(text) => parse_scontrol_jobs(&text),
        Err(_) => BTreeMap::new(),
    }
}

pub fn parse_sacct(text: &str) -> BTreeMap<usize, String> {
    text.lines()
        .filter_map(|l| {
            let mut f = l.split('|');
            let id = f.next()?;
            let state = f.next()?;
            let exit = f.next().unwrap_or("");
            let (_, task) = id.split_once('_')?;
            Some((task.parse().ok()?, format!("{state} (exit {exit})")))
        })
        .collect()
}

pub fn parse_scontrol_jobs(text: &str) -> BTreeMap<usize, String> {
    text.lines()
        .filter_map(|l| {
            // The first occurrence of each key: these come before free-text fields such
            // as Command= and WorkDir=, which may hold spaces.
            let get = |key: &str| {
                l.split_whitespace()
                    .find_map(|t| t.strip_prefix(key).map(str::to_string))
            };
            let task: usize = get("ArrayTaskId=")?.parse().ok()?;
            let state = get("JobState=")?;
            let exit = get("ExitCode=").unwrap_or_default();
            Some((task, format!("{state} (exit {exit})")))
        })
        .collect()
}

/// Cancels every job with this name (a submission the coordinator did not finish
/// recording).
pub fn cancel_by_name(job_name: &str) -> Result<(), SlurmError> {
    run("scancel", &[format!("--name={job_name}")]).map(|_| ())
}

/// What the backend asks of a Slurm cluster. [`Slurm`] runs the real client programs; the
/// backend's unit tests drive `sync` with a recording double.
pub trait Cluster {
    /// Submits `script` as an array of `tasks` tasks; returns the array's job id.
    fn submit_array(
        &self,
        script: &Path,
        tasks: usize,
        job_name: &str,
        log_dir: &Path,
        workdir: &Path,
        o: &SbatchOptions,
    ) -> Result<String, SlurmError>;
    /// The tasks of these arrays that Slurm has not finished with.
    fn live_tasks(&self, arrays: &[String]) -> Result<Vec<LiveTask>, SlurmError>;
    /// How an array's finished tasks ended (task → `STATE (exit a:b)`), as far as known.
    fn final_states(&self, array: &str) -> BTreeMap<usize, String>;
    /// Cancels every job with this name.
    fn cancel_by_name(&self, job_name: &str) -> Result<(), SlurmError>;
    /// The cluster's `MaxArraySize`.
    fn max_array_size(&self) -> Result<usize, SlurmError>;
}

/// The cluster this machine's Slurm client programs reach: sbatch, squeue, sacct or
/// scontrol, scancel.
pub struct Slurm;

impl Cluster for Slurm {
    fn submit_array(
        &self,
        script: &Path,
        tasks: usize,
        job_name: &str,
        log_dir: &Path,
        workdir: &Path,
        o: &SbatchOptions,
    ) -> Result<String, SlurmError> {
        submit_array(script, tasks, job_name, log_dir, workdir, o)
    }
    fn live_tasks(&self, arrays: &[String]) -> Result<Vec<LiveTask>, SlurmError> {
        live_tasks(arrays)
    }
    fn final_states(&self, array: &str) -> BTreeMap<usize, String> {
        final_states(array)
    }
    fn cancel_by_name(&self, job_name: &str) -> Result<(), SlurmError> {
        cancel_by_name(job_name)
    }
    fn max_array_size(&self) -> Result<usize, SlurmError> {
        max_array_size()
    }
}

/// Whether Slurm's client programs are on PATH.
pub fn available() -> bool {
    Command::new("sbatch")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting_survives_hostile_paths_in_a_real_shell() {
        let hostile = "a b'c\"d$(touch /tmp/nope)`x`;e\\f%g\n";
        let script = format!("printf %s {}", sh_quote(hostile));
        let out = Command::new("sh").arg("-c").arg(&script).output().unwrap();
        assert_eq!(String::from_utf8(out.stdout).unwrap(), hostile);
    }

    #[test]
    fn batch_scripts_quote_every_path() {
        let s = batch_script(
            "sweep x\nsecond line",
            Path::new("/opt/gl/worker"),
            Path::new("/r/it's here/plan.json"),
            7,
            2,
        );
        assert!(
            s.starts_with("#!/bin/sh\n# sweep x\n# second line\n"),
            "{s}"
        );
        assert!(
            s.contains("exec '/opt/gl/worker' run-shard --plan '/r/it'\\''s here/plan.json' --shard-offset 7"),
            "{s}"
        );
    }

    #[test]
    fn parses_what_slurm_prints() {
        let cfg = "MaxArraySize            = 1001\nMaxJobCount = 10000\n";
        assert_eq!(parse_max_array_size(cfg), Some(1001));
        let q = parse_squeue("12|[3-5%2]|PENDING|JobArrayTaskLimit\n12|1|RUNNING|None\n");
        assert_eq!(q.len(), 4);
        assert_eq!((q[0].task, q[2].task, q[3].task), (3, 5, 1));
        assert_eq!(q[3].state, "RUNNING");
        let s = parse_scontrol_jobs(
            "JobId=13 ArrayJobId=12 ArrayTaskId=1 JobState=FAILED Reason=NonZeroExitCode ExitCode=0:9 Command=/a b/c JobState=X\n",
        );
        assert_eq!(s[&1], "FAILED (exit 0:9)");
        let a = parse_sacct("12_0|COMPLETED|0:0\n12_1|TIMEOUT|0:15\n12.batch|x|0:0\n");
        assert_eq!(a.len(), 2);
        assert_eq!(a[&1], "TIMEOUT (exit 0:15)");
        assert_eq!(expand_ids("1,3,5-6"), vec![1, 3, 5, 6]);
    }

    #[test]
    fn options_with_spaces_or_control_characters_are_refused() {
        let o = SbatchOptions {
            partition: Some("gpu; rm -rf /".into()),
            ..Default::default()
        };
        assert!(o.validate().unwrap_err().contains("--partition"));
        let o = SbatchOptions {
            extra: vec!["qos=long".into()],
            ..Default::default()
        };
        assert!(o.validate().unwrap_err().contains("--sbatch-arg"));
        let o = SbatchOptions {
            gres: Some("gpu:a100:1".into()),
            time: Some("2-00:00:00".into()),
            ..Default::default()
        };
        o.validate().unwrap();
        let o = SbatchOptions {
            gpus_per_task: Some(0),
            ..Default::default()
        };
        assert!(o.validate().unwrap_err().contains("--gpus-per-task 0"));
    }

    #[test]
    fn gpus_per_task_ask_for_one_task_with_its_gpus() {
        let o = SbatchOptions {
            gpus_per_task: Some(1),
            cpus_per_task: 4,
            ..Default::default()
        };
        let p = Path::new("/x");
        let args = sbatch_args(p, 3, "gl", p, p, &o);
        let at = |a: &str| args.iter().position(|x| x == a);
        assert!(
            at("--ntasks=1").is_some() && at("--gpus-per-task=1").is_some(),
            "{args:?}"
        );
        assert!(at("--cpus-per-task=4").is_some());
        assert_eq!(args.last().unwrap(), "/x", "the script comes last");
        let cpu = sbatch_args(p, 3, "gl", p, p, &SbatchOptions::default());
        assert!(!cpu.iter().any(|a| a.contains("gpus")), "{cpu:?}");
    }

    #[test]
    fn gpus_come_from_gpus_per_task_or_a_gpu_gres() {
        let with = |gres: Option<&str>, gpt: Option<usize>| SbatchOptions {
            gres: gres.map(Into::into),
            gpus_per_task: gpt,
            ..Default::default()
        };
        assert!(with(None, Some(1)).has_gpus());
        assert!(with(Some("gpu:1"), None).has_gpus());
        assert!(with(Some("gpu:a100:2"), None).has_gpus());
        assert!(with(Some("gpu"), None).has_gpus());
        assert!(with(Some("tmpdisk:100,gpu:1"), None).has_gpus());
        assert!(!with(Some("tmpdisk:100"), None).has_gpus());
        assert!(!with(Some("gpumem:1"), None).has_gpus());
        assert!(!with(None, None).has_gpus());
    }
}
