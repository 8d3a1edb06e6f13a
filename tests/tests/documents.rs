//! The project stands on its own: every file its code and documents cite — a path under one
//! of the repository's folders, or a Markdown link — is in the repository.

use groundlab_tests::repo_root;
use std::path::{Path, PathBuf};

const TOP: [&str; 10] = [
    "docs/",
    "experiments/",
    "fixtures/",
    "scripts/",
    "coordinator/",
    "worker/",
    "shared/",
    "tests/",
    ".ci/",
    "BENCHMARKS.md",
];
const EXT: [&str; 9] = [
    ".md",
    ".py",
    ".sh",
    ".toml",
    ".json",
    ".jsonl",
    ".rs",
    ".sql",
    ".safetensors",
];

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().to_string();
        if name == "target" || name.starts_with('.') && name != ".ci" {
            continue;
        }
        if p.is_dir() {
            sources(&p, out);
        } else if [".rs", ".md", ".toml", ".py", ".sh"]
            .iter()
            .any(|x| name.ends_with(x))
            || name == "run"
        {
            out.push(p);
        }
    }
}

fn is_path_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || "_./-".contains(c)
}

#[test]
fn every_cited_document_is_in_the_repository() {
    let root = repo_root();
    let mut files = Vec::new();
    sources(&root, &mut files);
    assert!(
        files.len() > 50,
        "the walk found the sources: {}",
        files.len()
    );
    let mut missing = Vec::new();
    let mut checked = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap_or_default();
        let here = f.strip_prefix(&root).unwrap().display().to_string();
        // Paths from the repository root, wherever they are written.
        for token in text.split(|c: char| !is_path_char(c)) {
            let t = token.trim_end_matches(['.', ',']);
            if TOP.iter().any(|d| t.starts_with(d)) && EXT.iter().any(|x| t.ends_with(x)) {
                checked += 1;
                if !root.join(t).exists() {
                    missing.push(format!("{here}: {t}"));
                }
            }
        }
        // Markdown links, relative to the file.
        if here.ends_with(".md") {
            for part in text.split("](").skip(1) {
                let Some(end) = part.find(')') else { continue };
                let link = part[..end].split('#').next().unwrap_or("");
                if link.is_empty() || link.contains("://") || link.starts_with("mailto:") {
                    continue;
                }
                checked += 1;
                let base = f.parent().unwrap();
                if !base.join(link).exists() {
                    missing.push(format!("{here}: link ({link})"));
                }
            }
        }
    }
    assert!(checked > 50, "citations found: {checked}");
    assert!(
        missing.is_empty(),
        "cited but not in the repository:\n{}",
        missing.join("\n")
    );
}
