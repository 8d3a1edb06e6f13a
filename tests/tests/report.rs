//! The report end to end: a real small sweep, `coordinator report`, the HTML opened in
//! headless Chromium (Debian's `chromium`, installed by `.ci/run`): no console messages,
//! the expected figures and tables, and a screenshot kept as a test artifact.

use groundlab_tests::{bin, repo_root, scratch, shared_data_cache};
use std::path::Path;
use std::process::Command;

const GRID: &str = r#"name = "report"
[grid]
archs = ["lstm_flat", "transformer_ut"]
lrs = [1e-3]
seeds = 2
conditions = [{ hidden = 8, layers = 1, heads = 2 }]

[fixed]
steps = 20
batch_size = 16
eval_every = 10
log_every = 5

[fixed.data]
min_positives = 2
obs_test_traces = 400
hard_negatives_per_description = 30

[fixed.eval]
test_size = 10
obs_test = true
obs_test_size = 10
hard_negatives = true
"#;

fn coordinator(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(bin("coordinator"))
        .current_dir(dir)
        .args(args)
        .env("GROUNDLAB_WORKER", bin("worker"))
        .output()
        .unwrap()
}

fn chromium() -> Option<std::path::PathBuf> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .iter()
        .map(std::path::PathBuf::from)
        .find(|p| p.exists())
}

#[test]
fn the_report_of_a_real_sweep_renders_in_chromium() {
    let dir = scratch("report");
    std::fs::write(dir.join("grid.toml"), GRID).unwrap();
    let cache = shared_data_cache().display().to_string();
    let out = coordinator(
        &dir,
        &[
            "sweep",
            "grid.toml",
            "--workers",
            "2",
            "--data-cache",
            &cache,
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = coordinator(&dir, &["report", "--sweep", "report", "--out", "rep"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = std::fs::read_to_string(dir.join("rep/report.md")).unwrap();
    let html = std::fs::read_to_string(dir.join("rep/report.html")).unwrap();
    for needle in [
        "Summary",
        "The paper's numbers come from 150,000 steps",
        "these runs had 20 steps × 16",
        "Learning curves",
        "Learning curves: training loss",
        "Learning curves: F1 on the random split",
        "verdict",
        "Random split: held-out descriptions",
        "New observations",
        "Hard negatives on test set random",
        "Pairwise tests",
        "The paper's comparisons",
        "The paper's numbers",
        "5 runs; tests have little power",
    ] {
        assert!(md.contains(needle), "report.md lacks {needle}");
        assert!(
            html.contains(needle) || html.contains(&needle.replace('\'', "&#39;")),
            "report.html lacks {needle}"
        );
    }
    assert_eq!(
        html.matches("<svg").count(),
        5,
        "one figure per test set, and the two learning-curve figures"
    );
    assert!(
        !html.contains("src=\"http") && !html.contains("<link"),
        "self-contained"
    );

    // compare on the same database: the CLI view of one test.
    let out = coordinator(
        &dir,
        &[
            "compare",
            "arch=transformer_ut",
            "arch=lstm_flat",
            "--category",
            "basic",
        ],
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("(n = 2)") && (text.contains("Welch: t =") || text.contains("undefined")),
        "{text}"
    );
    assert!(text.contains("verdict at α = 0.05: "), "{text}");
    let bad = coordinator(
        &dir,
        &[
            "compare",
            "colour=red",
            "arch=lstm_flat",
            "--category",
            "basic",
        ],
    );
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown key `colour`"));

    let Some(chrome) = chromium() else {
        eprintln!(
            "SKIPPED: no chromium at /usr/bin/chromium (install Debian's chromium; .ci/run does)"
        );
        return;
    };
    let artifacts = repo_root().join("target").join("test-artifacts");
    std::fs::create_dir_all(&artifacts).unwrap();
    let page = format!("file://{}", dir.join("rep/report.html").display());
    let flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
    ];
    let profile = dir.join("chrome-profile");
    let run = |extra: &[String]| {
        Command::new(&chrome)
            .args(flags)
            .arg(format!("--user-data-dir={}", profile.display()))
            .args(extra)
            .arg(&page)
            .output()
            .unwrap()
    };
    let dom = run(&["--dump-dom".into()]);
    assert!(
        dom.status.success(),
        "{}",
        String::from_utf8_lossy(&dom.stderr)
    );
    let dom_text = String::from_utf8_lossy(&dom.stdout);
    assert_eq!(
        dom_text.matches("<svg").count(),
        5,
        "figures in the rendered DOM, the learning curves among them"
    );
    assert!(dom_text.contains("Learning curves: training loss"));
    assert!(
        dom_text.matches("<table").count() >= 5,
        "tables in the rendered DOM"
    );
    let log = String::from_utf8_lossy(&dom.stderr);
    let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE(")).collect();
    assert!(console.is_empty(), "console messages: {console:?}");
    let shot = artifacts.join("report.png");
    let _ = std::fs::remove_file(&shot);
    let s = run(&[
        format!("--screenshot={}", shot.display()),
        "--window-size=1200,2400".into(),
    ]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    let png = std::fs::read(&shot).expect("screenshot written");
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "a real screenshot"
    );
    eprintln!("screenshot: {}", shot.display());
}
