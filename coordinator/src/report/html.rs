//! `report.html`: the document as one self-contained page (inline SVG figures, inline CSS,
//! every text escaped).

use super::document::{Block, Doc, Table};
use std::fmt::Write as _;

pub fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

const CSS: &str = "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left;font-size:14px}\
th{background:#f4f4f4}caption{font-weight:600;text-align:left;padding:4px 0}figure{margin:1em 0}\
figcaption{font-size:13px;color:#555}.warn li{color:#8a4b00}";

pub fn render(doc: &Doc) -> String {
    let mut html = String::new();
    let title = escape(&doc.title);
    let _ = writeln!(html, "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title><style>{CSS}</style></head><body><h1>{title}</h1>");
    for b in &doc.blocks {
        match b {
            Block::Heading(h) => {
                let _ = writeln!(html, "<h2>{}</h2>", escape(h));
            }
            Block::Para(p) => {
                let _ = writeln!(html, "<p>{}</p>", escape(p));
            }
            Block::Warnings(ws) => {
                let _ = writeln!(html, "<ul class=\"warn\">");
                for w in ws {
                    let _ = writeln!(html, "<li>{}</li>", escape(w));
                }
                let _ = writeln!(html, "</ul>");
            }
            Block::Figure { title, svg, .. } => {
                // The SVG inline, without its XML declaration.
                let body = svg.trim_start_matches(|c| c != '<');
                let body = if body.starts_with("<?xml") {
                    &body[body.find("?>").map_or(0, |i| i + 2)..]
                } else {
                    body
                };
                let _ = writeln!(
                    html,
                    "<figure>{}<figcaption>{}</figcaption></figure>",
                    body.trim(),
                    escape(title)
                );
            }
            Block::Table(t) => table(&mut html, t),
        }
    }
    let _ = writeln!(html, "</body></html>");
    html
}

fn table(html: &mut String, t: &Table) {
    match t.class {
        Some(c) => {
            let _ = write!(html, "<table class=\"{c}\">");
        }
        None => html.push_str("<table>"),
    }
    if let Some(c) = &t.caption {
        let _ = write!(html, "<caption>{}</caption>", escape(c));
    }
    html.push_str("<tr>");
    for h in &t.header {
        let _ = write!(html, "<th>{}</th>", escape(h));
    }
    let _ = writeln!(html, "</tr>");
    for (label, cells) in &t.rows {
        html.push_str("<tr>");
        if let Some(l) = label {
            let _ = write!(html, "<th>{}</th>", escape(l));
        }
        for c in cells {
            let _ = write!(html, "<td>{}</td>", escape(c));
        }
        let _ = writeln!(html, "</tr>");
    }
    let _ = writeln!(html, "</table>");
}

#[cfg(test)]
mod tests {
    use super::super::document::{Block, Doc, Table};

    /// One document, both renderings: the same headings, rows and chance line; HTML escapes.
    #[test]
    fn markdown_and_html_render_the_same_document() {
        let doc = Doc {
            title: "groundlab report: <s>".into(),
            blocks: vec![
                Block::Heading("Warnings".into()),
                Block::Warnings(vec!["a & b".into()]),
                Block::Table(Table {
                    caption: Some("random / basic".into()),
                    class: Some("matrix"),
                    header: vec!["configuration".into(), "basic".into()],
                    rows: vec![(
                        Some("always true (chance level)".into()),
                        vec!["0.180".into()],
                    )],
                }),
            ],
        };
        let md = super::super::markdown::render(&doc);
        let html = super::render(&doc);
        assert!(md.starts_with("# groundlab report: <s>\n"));
        assert!(md.contains("## Warnings\n\n- a & b\n"));
        assert!(md.contains("**random / basic**\n\n| configuration | basic |\n|---|---|\n"));
        assert!(md.contains("| always true (chance level) | 0.180 |"));
        assert!(html.contains("<h1>groundlab report: &lt;s&gt;</h1>"));
        assert!(html.contains("<li>a &amp; b</li>"));
        assert!(html.contains("<table class=\"matrix\"><caption>random / basic</caption>"));
        assert!(html.contains("<tr><th>always true (chance level)</th><td>0.180</td></tr>"));
        assert!(html.ends_with("</body></html>\n"));
    }
}
