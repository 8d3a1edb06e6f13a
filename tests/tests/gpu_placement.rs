//! `sweep --gpus` end to end, on a machine without a GPU: real coordinator and worker
//! processes over iceoryx2, a real SQLite file. The placement rule itself is unit-tested in
//! the dispatcher (`dispatch::core::tests::placement_*`); here the CPU-only worker build is
//! what each GPU worker runs, so its CUDA jobs end in `error` — after the coordinator has
//! started them on GPU workers, with their GPU recorded and `CUDA_VISIBLE_DEVICES` set.

use groundlab_tests::sweep::{grid, ok, Env};
use serde_json::Value;

fn cuda_grid(name: &str, seeds: u32) -> String {
    grid(name, &["lstm_flat"], seeds, 20).replace("[fixed]\n", "[fixed]\ndevice = \"cuda\"\n")
}

#[test]
fn dry_run_shows_where_cpu_and_cuda_jobs_go() {
    let env = Env::new("gpu-dry-run");
    let g = env.write("g.toml", &cuda_grid("gpudry", 3));
    let out = env
        .cmd(&[
            "sweep",
            g.to_str().unwrap(),
            "--dry-run",
            "--workers",
            "1",
            "--gpus",
            "0,1",
            "--jobs-per-gpu",
            "2",
        ])
        .output()
        .unwrap();
    let text = ok(&out);
    assert!(text.contains("placement: no CPU jobs"), "{text}");
    assert!(
        text.contains("3 CUDA jobs on 4 GPU workers (GPU 0: workers 1, 2; GPU 1: workers 3, 4); each worker sees only its GPU, as cuda:0"),
        "{text}"
    );
    // Without --gpus the CUDA jobs would go to the CPU workers, and it says so.
    let out = env
        .cmd(&["sweep", g.to_str().unwrap(), "--dry-run", "--workers", "2"])
        .output()
        .unwrap();
    let text = ok(&out);
    assert!(
        text.contains("3 of them ask for CUDA: without --gpus"),
        "{text}"
    );
    // On Slurm: the tasks' GPUs, or the refusal to come.
    let out = env
        .cmd(&[
            "sweep",
            g.to_str().unwrap(),
            "--dry-run",
            "--backend",
            "slurm",
            "--gpus-per-task",
            "1",
            "--per-task",
            "2",
        ])
        .output()
        .unwrap();
    let text = ok(&out);
    assert!(
        text.contains("3 trials in 2 array tasks of up to 2 trials run in turn; each task asks for 1 CPUs, 1 GPU"),
        "{text}"
    );
}

#[test]
fn gpu_workers_get_the_cuda_jobs_with_their_gpu_and_a_bad_gpu_flag_is_refused() {
    let env = Env::new("gpu-sweep");
    let g = env.write("g.toml", &cuda_grid("gpurun", 2));
    let mut args = env.sweep_args(&g, 1);
    args.extend(["--gpus".into(), "3,5".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = env.cmd(&args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    // The CPU-only worker cannot run CUDA: every job ends in `error` (exit 3) ...
    assert_eq!(out.status.code(), Some(3), "{err}");
    let jobs = env.export("jobs");
    assert_eq!(jobs.len(), 2);
    for j in &jobs {
        assert_eq!(j["status"], "error", "{j}");
        // ... on a GPU worker: the store has its GPU, and the worker saw only that GPU.
        let gpu = j["gpu"]
            .as_i64()
            .unwrap_or_else(|| panic!("no GPU recorded: {j}"));
        assert!(gpu == 3 || gpu == 5, "{j}");
        let reason = j["reason"].as_str().unwrap();
        assert!(
            reason.contains("--features cuda")
                && reason.contains(&format!("CUDA_VISIBLE_DEVICES={gpu}")),
            "{reason}"
        );
    }
    // The same job on any GPU is the same job: a grid naming cuda:1 adds nothing new.
    let g1 = env.write(
        "g1.toml",
        &cuda_grid("gpurun", 2).replace("device = \"cuda\"", "device = \"cuda:1\""),
    );
    let dry = ok(&env
        .cmd(&["sweep", g1.to_str().unwrap(), "--dry-run"])
        .output()
        .unwrap());
    let ids = |v: &[Value]| -> Vec<String> {
        v.iter()
            .map(|j| j["job_id"].as_str().unwrap().to_string())
            .collect()
    };
    for id in ids(&jobs) {
        assert!(dry.contains(&id), "{id} not in\n{dry}");
    }
    for (flags, says) in [
        (&["--gpus", "1,1"][..], "GPU 1 is listed twice"),
        (
            &["--gpus", "0", "--jobs-per-gpu", "0"][..],
            "--jobs-per-gpu 0",
        ),
        (
            &["--gpus", "0", "--backend", "slurm"][..],
            "--gpus-per-task",
        ),
        (&["--gpus", "x"][..], "invalid value 'x'"),
    ] {
        let mut a = vec!["sweep", g.to_str().unwrap()];
        a.extend(flags);
        let out = env.cmd(&a).output().unwrap();
        let e = String::from_utf8_lossy(&out.stderr);
        assert_ne!(out.status.code(), Some(0), "{flags:?}");
        assert!(e.contains(says), "{flags:?}: {e}");
    }
    // A Slurm sweep of CUDA trials on tasks without GPUs is refused before any submission,
    // and before the sweep is recorded. (A Slurm sweep needs `sbatch` to start at all.)
    let has_sbatch = std::process::Command::new("sbatch")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_sbatch {
        eprintln!("SKIPPED the Slurm refusal: no sbatch on PATH (start one with scripts/local-slurm.sh start; .ci/run does)");
        return;
    }
    let gs = env.write("gs.toml", &cuda_grid("gpuslurm", 2));
    let out = env
        .cmd(&["sweep", gs.to_str().unwrap(), "--backend", "slurm"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(
        e.contains("2 of 2 trials ask for CUDA but the array tasks get no GPU"),
        "{e}"
    );
    let sweeps = env.export("sweeps");
    assert!(
        sweeps.iter().all(|s| s["sweep"] != "gpuslurm"),
        "a refused sweep is not recorded: {sweeps:?}"
    );
}
