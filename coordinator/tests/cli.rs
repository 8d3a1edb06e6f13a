//! The `coordinator` binary's own command line (its sweeps are tested end to end in
//! `tests/`). Being an integration test of this package also makes `cargo test --workspace`
//! build the binary that those end-to-end tests run.

use std::process::Command;

fn coordinator(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap()
}

#[test]
fn version_and_help_name_the_commands() {
    let v = coordinator(&["--version"]);
    assert!(v.status.success());
    assert!(String::from_utf8_lossy(&v.stdout).contains(env!("CARGO_PKG_VERSION")));
    let h = String::from_utf8_lossy(&coordinator(&["--help"]).stdout).to_string();
    for c in [
        "sweep", "status", "results", "compare", "report", "export", "upgrade",
    ] {
        assert!(h.contains(c), "help lacks {c}: {h}");
    }
}

/// The quick grid lists its six jobs, and without a grid file the sweep is its built-in copy
/// (the README's main job): the same jobs, named as the built-in grid.
#[test]
fn the_quick_sweep_dry_run_lists_six_jobs_and_is_the_built_in_grid() {
    // Without timing probes: a probe's figures differ from run to run (and would keep a
    // database and a dataset in the crate's folder).
    let out = coordinator(&[
        "sweep",
        "../experiments/quick.toml",
        "--dry-run",
        "--no-probe",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("sweep quick: 6 jobs") && text.contains("total: 6 jobs"),
        "{text}"
    );
    let built_in = coordinator(&["sweep", "--dry-run", "--no-probe"]);
    assert!(built_in.status.success());
    assert_eq!(built_in.stdout, out.stdout);
    assert!(
        String::from_utf8_lossy(&built_in.stderr).contains("built-in experiments/quick.toml"),
        "the built-in grid is named"
    );
}

#[test]
fn status_without_a_database_says_so() {
    let out = coordinator(&["status", "--db", "/nonexistent/groundlab.db"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no such database"), "{err}");
}

#[test]
fn completions_generate_for_every_shell() {
    for shell in ["bash", "zsh", "fish", "elvish", "powershell"] {
        let out = coordinator(&["completions", shell]);
        assert!(out.status.success(), "{shell}");
        let script = String::from_utf8_lossy(&out.stdout);
        assert!(
            script.contains("coordinator")
                && script.contains("sweep")
                && script.contains("--sweep"),
            "{shell}: {}",
            &script[..script.len().min(300)]
        );
    }
    let bad = coordinator(&["completions", "tcsh"]);
    assert_eq!(bad.status.code(), Some(2), "clap's usage error");
}

/// `KEY=VALUE` settings over the grid's: applied (the built-in grid too), and a misspelt
/// key is an error naming it, as in a grid file.
#[test]
fn settings_over_the_grid_apply_and_misspelt_keys_are_refused() {
    let out = coordinator(&[
        "sweep",
        "../experiments/quick.toml",
        "grid.seeds=1",
        "grid.archs=[\"lstm_flat\"]",
        "--dry-run",
        "--no-probe",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.starts_with("sweep quick: 1 jobs"), "{text}");
    let out = coordinator(&["sweep", "grid.seeds=3", "--dry-run", "--no-probe"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with("sweep quick: 9 jobs"),
        "the built-in grid, 3 seeds: {text}"
    );
    let out = coordinator(&[
        "sweep",
        "../experiments/quick.toml",
        "fixed.stepz=5",
        "--dry-run",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("key `fixed.stepz`: unknown field `stepz`"),
        "{err}"
    );
    let out = coordinator(&["sweep", "../experiments/quick.toml", "steps", "--dry-run"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("override `steps`: expected KEY=VALUE"),
        "{err}"
    );
}
