//! The `worker` binary end to end: descriptions, golden replay, bot episodes, bad input.

use groundlab_tests::{bin, fixture, scratch};
use std::process::{Command, Stdio};

fn worker(args: &[&str]) -> std::process::Output {
    Command::new(bin("worker"))
        .args(args)
        .output()
        .expect("run worker")
}

#[test]
fn descriptions_tsv_lists_d_sorted() {
    let out = worker(&["descriptions"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2672);
    let sentences: Vec<&str> = lines
        .iter()
        .map(|l| l.split_once('\t').unwrap().1)
        .collect();
    assert!(
        sentences.windows(2).all(|w| w[0] < w[1]),
        "sorted by sentence"
    );
    let count = |c: &str| {
        lines
            .iter()
            .filter(|l| l.split('\t').next() == Some(c))
            .count()
    };
    assert_eq!(
        [
            count("basic"),
            count("spatial"),
            count("temporal"),
            count("spatio-temporal")
        ],
        [152, 156, 648, 1716]
    );
    let json = worker(&["descriptions", "--format", "json"]);
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 2672);
}

#[test]
fn replay_reproduces_the_golden_file() {
    let golden = fixture("golden_traces.jsonl");
    let out = worker(&["replay", golden.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&golden).unwrap();
    let ours: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(ours.len(), 40);
    for (o, g) in ours.iter().zip(text.lines()) {
        let g: serde_json::Value = serde_json::from_str(g).unwrap();
        assert_eq!(o["episode"], g["episode"]);
        let (os, gs) = (
            o["steps"].as_array().unwrap(),
            g["steps"].as_array().unwrap(),
        );
        assert_eq!(os.len(), gs.len());
        for (a, b) in os.iter().zip(gs) {
            let mut want: Vec<String> = serde_json::from_value(b["true_D"].clone()).unwrap();
            want.sort();
            let got: Vec<String> = serde_json::from_value(a["true_D"].clone()).unwrap();
            assert_eq!(got, want);
            assert_eq!(a["gripper"].as_f64(), b["gripper"].as_f64());
        }
    }
}

#[test]
fn replay_reads_stdin_and_rejects_malformed_input_by_line_and_field() {
    let golden = std::fs::read_to_string(fixture("golden_traces.jsonl")).unwrap();
    let first = golden.lines().next().unwrap();
    let bad = first.replacen("\"action\": [", "\"action\": [\"oops\", ", 1);
    let input = format!("{first}\n{bad}\n");
    let mut child = Command::new(bin("worker"))
        .args(["replay", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("line 2") && err.contains("steps[0].action"),
        "{err}"
    );
    let missing = worker(&["replay", "no/such/file.jsonl"]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no/such/file.jsonl"));
}

#[test]
fn episode_is_deterministic_and_draws_an_svg() {
    let a = worker(&["episode", "--seed", "42", "--scenario", "shake", "--json"]);
    let b = worker(&["episode", "--seed", "42", "--scenario", "shake", "--json"]);
    assert!(a.status.success());
    assert_eq!(a.stdout, b.stdout);
    let v: serde_json::Value = serde_json::from_slice(&a.stdout).unwrap();
    assert_eq!(v["scenario"], "shake");
    assert_eq!(v["frames"].as_array().unwrap().len(), 30);
    let dir = scratch("svg");
    let svg = dir.join("ep.svg");
    let s = worker(&["episode", "--seed", "7", "--svg", svg.to_str().unwrap()]);
    assert!(s.status.success());
    let summary = String::from_utf8(s.stdout).unwrap();
    assert!(summary.contains("true descriptions at the last step"));
    let pic = std::fs::read_to_string(&svg).unwrap();
    assert!(pic.starts_with("<svg") && pic.contains("</svg>"));
    let bad = worker(&["episode", "--seed", "1", "--scenario", "jump"]);
    assert!(!bad.status.success());
}

#[test]
fn forward_reproduces_a_parity_fixture_and_refuses_mismatches() {
    let fx = fixture("parity/transformer_tft.safetensors");
    let dir = scratch("fwd");
    let out = dir.join("out.safetensors");
    let f = fx.to_str().unwrap();
    let args = |h: &str, arch: &str| -> Vec<String> {
        [
            "forward",
            "--arch",
            arch,
            "--hidden",
            h,
            "--layers",
            "2",
            "--heads",
            "4",
            "--weights",
            f,
            "--inputs",
            f,
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    // Both paths of the ops: the fused CPU kernels (default) and candle's composite
    // primitives, which CUDA runs (`GROUNDLAB_KERNELS=composite`).
    for kernels in ["fused", "composite"] {
        let ok = Command::new(bin("worker"))
            .args(args("32", "transformer_tft"))
            .env("GROUNDLAB_KERNELS", kernels)
            .output()
            .unwrap();
        assert!(
            ok.status.success(),
            "{kernels}: {}",
            String::from_utf8_lossy(&ok.stderr)
        );
        let py = format!(
        "from safetensors.numpy import load_file\nimport numpy as np\na=load_file({:?})['output.prob']\nb=load_file({:?})['output.prob']\nassert np.abs(a-b).max() <= 1e-5, np.abs(a-b).max()\n",
        out.to_str().unwrap(), f
    );
        if Command::new("python3")
            .args(["-c", "import safetensors.numpy"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
        {
            let r = Command::new("python3").args(["-c", &py]).output().unwrap();
            assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        } else {
            eprintln!("SKIPPED the numeric comparison: python3 with safetensors is not installed");
            assert!(std::fs::metadata(&out).unwrap().len() > 0);
        }
    }
    let bad_switch = Command::new(bin("worker"))
        .args(args("32", "transformer_tft"))
        .env("GROUNDLAB_KERNELS", "fast")
        .output()
        .unwrap();
    assert_eq!(bad_switch.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&bad_switch.stderr)
            .contains("GROUNDLAB_KERNELS=fast: expected `fused` or `composite`"),
        "{}",
        String::from_utf8_lossy(&bad_switch.stderr)
    );
    let wrong = Command::new(bin("worker"))
        .args(args("64", "transformer_tft"))
        .output()
        .unwrap();
    assert!(!wrong.status.success());
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("shape"));
    let arch = Command::new(bin("worker"))
        .args(args("32", "transformer_ut"))
        .output()
        .unwrap();
    assert!(!arch.status.success());
    let err = String::from_utf8_lossy(&arch.stderr);
    assert!(
        err.contains("transformer_tft.safetensors")
            && (err.contains("unexpected") || err.contains("lack")),
        "{err}"
    );
    let bad = Command::new(bin("worker"))
        .args(args("32", "transformer_xyz"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown architecture"));
}

#[test]
fn models_lists_parameter_counts() {
    let out = worker(&["models", "--hidden", "256", "--layers", "4", "--heads", "8"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.lines()
            .any(|l| l.starts_with("transformer_ut ") && l.trim_end().ends_with("1938945")),
        "{text}"
    );
    assert_eq!(text.lines().count(), 9);
}

/// Same spec → same numbers on the CPU whatever the thread count: one run spec trained by
/// separate processes with one and with two compute threads (and twice with two, where
/// work stealing could reorder a parallel sum) gives byte-identical training curves and
/// metrics (bit-identity per CPU kind: all runs are on this machine, compared with each
/// other, never with a recorded number). Sizes are chosen so that the parallel paths run: GEMMs above the threshold for
/// threaded products and gradient column sums over many row blocks. On both paths of the
/// ops: the fused kernels and the composite primitives a CUDA worker runs.
#[test]
fn training_gives_the_same_numbers_whatever_the_thread_count() {
    let root = scratch("threads");
    let cases = [("transformer_ut", 64, 2), ("lstm_flat", 64, 2)];
    for ((arch, hidden, layers), kernels) in cases
        .into_iter()
        .flat_map(|c| ["fused", "composite"].map(|k| (c, k)))
    {
        let spec = root.join(format!("{arch}-{kernels}.toml"));
        std::fs::write(
            &spec,
            format!(
                "steps = 12\nbatch_size = 64\neval_every = 12\ncheckpoint_every = 0\nlog_every = 4\n\
                 lr = 1e-3\npositive_ratio = 0.5\ndata_cache = \"{}\"\n\
                 [model]\narch = \"{arch}\"\nhidden = {hidden}\nlayers = {layers}\nheads = 4\n\
                 [data]\nmin_positives = 2\nobs_test_traces = 100\n\
                 [eval]\ntest_size = 10\nobs_test = false\nhard_negatives = false\n",
                root.join("data").display()
            ),
        )
        .unwrap();
        let mut outputs = Vec::new();
        for (k, threads) in ["1", "2", "2"].into_iter().enumerate() {
            let out = root.join(format!("{arch}-{kernels}-{k}"));
            let r = Command::new(bin("worker"))
                .args(["train", "--config"])
                .arg(&spec)
                .arg("--set")
                .arg(format!("out_dir={}", out.display()))
                .env("RAYON_NUM_THREADS", threads)
                .env("GROUNDLAB_KERNELS", kernels)
                .output()
                .unwrap();
            assert!(
                r.status.success(),
                "{arch}: {}",
                String::from_utf8_lossy(&r.stderr)
            );
            let curve = std::fs::read_to_string(out.join("train_curve.csv")).unwrap();
            let result: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
            // Everything but the timings.
            let evals: Vec<_> = result["evals"]
                .as_array()
                .unwrap()
                .iter()
                .map(|e| e["test_sets"].clone())
                .collect();
            outputs.push((threads, curve, serde_json::to_string(&evals).unwrap()));
        }
        for o in &outputs[1..] {
            assert_eq!(
                o.1, outputs[0].1,
                "{arch} ({kernels}): training curve, {} threads vs {}",
                o.0, outputs[0].0
            );
            assert!(
                o.2 == outputs[0].2,
                "{arch} ({kernels}): evaluation metrics differ, {} threads vs {}",
                o.0,
                outputs[0].0
            );
        }
    }
}

/// `worker check`, the device checks scripts/gpu-check.sh runs on a GPU, here on the CPU:
/// every parity fixture passes, a folder without fixtures is an error, and a step time is
/// measured.
#[test]
fn check_runs_the_parity_fixtures_and_times_a_step() {
    let dir = fixture("parity");
    let out = worker(&["check", "parity", "--fixtures", dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10, "{text}");
    assert!(lines.iter().all(|l| l["ok"] == true), "{text}");
    let empty = scratch("check-empty");
    let out = worker(&["check", "parity", "--fixtures", empty.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no .safetensors fixtures"));
    let out = worker(&[
        "check",
        "step-time",
        "--arch",
        "lstm_flat",
        "--hidden",
        "8",
        "--layers",
        "1",
        "--batch",
        "4",
        "--steps",
        "3",
        "--warmup",
        "1",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(r["median_ms"].as_f64().unwrap() > 0.0, "{r}");
    assert_eq!(r["batch"], 4);
}
