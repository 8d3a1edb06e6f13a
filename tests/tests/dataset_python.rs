//! The Python snippet of docs/dataset-format.md reads a real dataset written by `worker`.
//! Needs python3 with numpy and safetensors (`.ci/run` installs them); otherwise it says so
//! loudly and skips.

use groundlab_tests::{bin, repo_root, scratch};
use std::process::Command;

fn python_ok() -> bool {
    Command::new("python3")
        .args(["-c", "import numpy, safetensors.numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

#[test]
fn documented_python_snippet_reads_a_dataset() {
    if !python_ok() {
        eprintln!("SKIPPED: python3 with numpy and safetensors is not installed (`.ci/run` installs them)");
        return;
    }
    let doc = std::fs::read_to_string(repo_root().join("docs/dataset-format.md")).unwrap();
    let snippet = doc
        .split("```python\n")
        .nth(1)
        .unwrap()
        .split("```")
        .next()
        .unwrap();
    assert!(snippet.lines().count() <= 6, "the snippet stays short");
    let cache = scratch("py");
    let out = Command::new(bin("worker"))
        .args([
            "dataset",
            "generate",
            "--out",
            cache.to_str().unwrap(),
            "--min-positives",
            "1",
            "--obs-test-traces",
            "50",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = String::from_utf8(out.stdout).unwrap().trim().to_string();
    let info = Command::new(bin("worker"))
        .args(["dataset", "info", &dir])
        .output()
        .unwrap();
    assert!(info.status.success());
    let info = String::from_utf8(info.stdout).unwrap();
    let traces: usize = info
        .lines()
        .find_map(|l| l.strip_prefix("traces: "))
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let check = format!(
        "DIR = {dir:?}\n{snippet}\nassert objs.shape[1:] == (30, 3, 39), objs.shape\nassert objs.shape[0] == {traces}\n\
         assert labels.shape == ({traces}, 2672)\nassert ((objs[..., :32].sum(-1)) == 1).all()\n\
         assert set(np.unique(objs[..., 38])) <= {{-1.0, 1.0}}\nassert labels.sum(0).min() >= 1\nprint('ok', objs.shape)\n"
    );
    let py = Command::new("python3")
        .args(["-c", &check])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&py.stdout),
        String::from_utf8_lossy(&py.stderr)
    );
}
