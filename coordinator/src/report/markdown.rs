//! `report.md`: the document in Markdown (figures as links to their SVG files).

use super::document::{Block, Doc, Table};
use std::fmt::Write as _;

pub fn render(doc: &Doc) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# {}\n", doc.title);
    for b in &doc.blocks {
        match b {
            Block::Heading(h) => {
                let _ = writeln!(md, "## {h}\n");
            }
            Block::Para(p) => {
                let _ = writeln!(md, "{p}\n");
            }
            Block::Warnings(ws) => {
                for w in ws {
                    let _ = writeln!(md, "- {w}");
                }
                let _ = writeln!(md);
            }
            Block::Figure { file, title, .. } => {
                let _ = writeln!(md, "![{title}]({file})\n");
            }
            Block::Table(t) => table(&mut md, t),
        }
    }
    md
}

fn table(md: &mut String, t: &Table) {
    if let Some(c) = &t.caption {
        let _ = writeln!(md, "**{c}**\n");
    }
    let _ = writeln!(
        md,
        "| {} |\n|{}",
        t.header.join(" | "),
        "---|".repeat(t.header.len())
    );
    for (label, cells) in &t.rows {
        match label {
            Some(l) => {
                let _ = writeln!(md, "| {l} | {} |", cells.join(" | "));
            }
            None => {
                let _ = writeln!(md, "| {} |", cells.join(" | "));
            }
        }
    }
    let _ = writeln!(md);
}
