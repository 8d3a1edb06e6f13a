//! The CUDA build, compiled on a machine without a GPU (docs/gpu.md):
//!
//! * CUDA 12: the worker with `--features cuda` in release, as `scripts/gpu-check.sh build`
//!   makes it for a device check; its libraries are the CUDA 12 sonames and the real
//!   driver's (`libcuda.so.1`); stripped, it fits the 64 MiB a device check may carry; it
//!   runs here, its CPU path matching PyTorch on every parity fixture, and refuses its
//!   CUDA device cleanly (the link stub answers "no device"). Then `cargo check --tests`
//!   with the feature.
//! * CUDA 13: `cargo check` with the feature.
//!
//! The toolchains come from `scripts/cuda-toolchain.sh` (`.ci/run` installs both); without
//! one, its part is skipped, loudly.

use groundlab_tests::repo_root;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Where scripts/cuda-toolchain.sh puts CUDA `major` by default.
fn toolchain(major: u32) -> Option<PathBuf> {
    let base = std::env::var_os("GROUNDLAB_CUDA_TOOLCHAINS")
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("XDG_CACHE_HOME")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
                .map(|c| c.join("groundlab"))
        })?;
    let p = base.join(format!("cuda-{major}"));
    (p.join(".complete").exists() && p.join("env.sh").exists()).then_some(p)
}

/// The workspace's target directory (the one this test binary was built in).
fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/<profile>/deps/<test binary>
    exe.ancestors().nth(3).unwrap().to_path_buf()
}

/// `cargo ARGS` with the toolchain's environment (its env.sh), in its own target directory.
fn cargo(prefix: &Path, target: &Path, args: &str) -> Output {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let script = format!(
        "source '{}/env.sh' && exec '{cargo}' {args}",
        prefix.display()
    );
    Command::new("bash")
        .arg("-c")
        .arg(script)
        .current_dir(repo_root())
        .env("CARGO_TARGET_DIR", target)
        .env("CARGO_TERM_COLOR", "never")
        .output()
        .unwrap()
}

fn tail(o: &Output) -> String {
    let e = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = e.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

fn skip(major: u32) {
    eprintln!(
        "SKIPPED the CUDA {major} build: no toolchain (run scripts/cuda-toolchain.sh {major}; .ci/run does)"
    );
}

#[test]
fn the_worker_compiles_with_cuda_12_and_13() {
    let t0 = std::time::Instant::now();
    match toolchain(12) {
        Some(p) => cuda_12(&p),
        None => skip(12),
    }
    eprintln!("CUDA 12 part: {:.0} s", t0.elapsed().as_secs_f64());
    let t1 = std::time::Instant::now();
    match toolchain(13) {
        Some(p) => {
            let o = cargo(
                &p,
                // The CUDA 12 part's directory: only the crates that see CUDA are checked
                // again (their build scripts read the toolchain), the rest is reused.
                &target_dir().join("cuda"),
                "check --locked -p groundlab-worker --features cuda",
            );
            assert!(o.status.success(), "CUDA 13 check:\n{}", tail(&o));
        }
        None => skip(13),
    }
    eprintln!("CUDA 13 part: {:.0} s", t1.elapsed().as_secs_f64());
}

fn cuda_12(prefix: &Path) {
    let target = target_dir().join("cuda");
    let o = cargo(
        prefix,
        &target,
        "build --release --locked -p groundlab-worker --features cuda",
    );
    assert!(o.status.success(), "CUDA 12 build:\n{}", tail(&o));
    let worker = target.join("release").join("worker");

    // What it links: CUDA 12's libraries and the driver by its soname, nothing unversioned
    // (which only a toolkit's -dev files provide).
    let d = Command::new("readelf")
        .arg("-d")
        .arg(&worker)
        .output()
        .unwrap();
    let d = String::from_utf8_lossy(&d.stdout);
    let needed: Vec<&str> = d
        .lines()
        .filter(|l| l.contains("(NEEDED)"))
        .filter_map(|l| l.split('[').nth(1)?.split(']').next())
        .collect();
    for lib in [
        "libcuda.so.1",
        "libcublas.so.12",
        "libcurand.so.10",
        "libcudart.so.12",
    ] {
        assert!(needed.contains(&lib), "{lib} not in {needed:?}");
    }
    assert!(
        needed.iter().all(|l| !l.ends_with(".so")),
        "an unversioned library: {needed:?}"
    );

    // Stripped, it fits what a device check carries (64 MiB with the fixtures, 4 MiB).
    let stripped = target.join("worker.stripped");
    let s = Command::new("strip")
        .arg("-o")
        .arg(&stripped)
        .arg(&worker)
        .status()
        .unwrap();
    assert!(s.success());
    let mib = std::fs::metadata(&stripped).unwrap().len() as f64 / (1 << 20) as f64;
    eprintln!("stripped CUDA 12 worker: {mib:.1} MiB");
    assert!(mib < 48.0, "{mib:.1} MiB");

    // It runs here, on the toolchain's libraries and the driver stub: its CPU path (the
    // composite ops, what the GPU runs) matches PyTorch on every fixture, ...
    let libs = format!("{0}/lib:{0}/lib/stubs", prefix.display());
    let fixtures = repo_root().join("fixtures").join("parity");
    let run = |device: &str, kernels: &str| {
        Command::new(&stripped)
            .args(["check", "parity", "--fixtures"])
            .arg(&fixtures)
            .args(["--device", device])
            .env("LD_LIBRARY_PATH", &libs)
            .env("GROUNDLAB_KERNELS", kernels)
            .output()
            .unwrap()
    };
    for kernels in ["composite", "fused"] {
        let o = run("cpu", kernels);
        assert!(o.status.success(), "{kernels}: {}", tail(&o));
        let out = String::from_utf8_lossy(&o.stdout);
        let lines: Vec<serde_json::Value> = out
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 10, "{out}");
        assert!(lines.iter().all(|l| l["ok"] == true), "{out}");
    }
    // ... and a CUDA device it cannot have is an error that says so, not a crash.
    let o = run("cuda:0", "fused");
    assert_eq!(o.status.code(), Some(1), "{}", tail(&o));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("CUDA_ERROR_NO_DEVICE"), "{e}");

    let o = cargo(
        prefix,
        &target,
        "check --tests --locked -p groundlab-worker --features cuda",
    );
    assert!(o.status.success(), "CUDA 12 check --tests:\n{}", tail(&o));
}
