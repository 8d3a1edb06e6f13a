//! An SVG picture of one episode: the arena, every object as a coloured, labelled shape at
//! its final size with its path, the agent's path, grasp (▲) and release (▼) marks, and the
//! final true descriptions listed beside it.

use crate::env::{Category, CLIP};
use crate::episode::bot::Episode;
use crate::grammar::descriptions;
use std::fmt::Write;

const ARENA: f64 = 560.0;
const MARGIN: f64 = 20.0;
const PANEL: f64 = 420.0;

fn px(x: f64) -> f64 {
    MARGIN + (x + CLIP) / (2.0 * CLIP) * ARENA
}

fn py(y: f64) -> f64 {
    MARGIN + (CLIP - y) / (2.0 * CLIP) * ARENA
}

fn scale(len: f64) -> f64 {
    len / (2.0 * CLIP) * ARENA
}

/// Escapes text for SVG/XML content and attribute values.
pub fn escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            _ => o.push(c),
        }
    }
    o
}

fn rgb(c: [f64; 3]) -> String {
    let b = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    format!("#{:02x}{:02x}{:02x}", b(c[0]), b(c[1]), b(c[2]))
}

fn path(points: impl Iterator<Item = [f64; 2]>) -> String {
    points
        .map(|p| format!("{:.1},{:.1}", px(p[0]), py(p[1])))
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn render(e: &Episode, title: &str) -> String {
    let frames = e.recorded();
    let last = frames.last().expect("an episode has frames");
    let labels: Vec<&str> = descriptions().texts(&e.labels).collect();
    let line_h = 13.0;
    let height = (ARENA + 2.0 * MARGIN).max(70.0 + line_h * labels.len() as f64);
    let width = ARENA + 2.0 * MARGIN + PANEL;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif">"#
    );
    let _ = writeln!(s, "<title>{}</title>", escape(title));
    let _ = writeln!(
        s,
        r##"<rect x="{MARGIN}" y="{MARGIN}" width="{ARENA}" height="{ARENA}" fill="#fafafa" stroke="#888"/>"##
    );
    // The initial square [-1, 1]² and the axes.
    let (a, b) = (px(-1.0), px(1.0));
    let _ = writeln!(
        s,
        r##"<rect x="{a:.1}" y="{a:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#ccc" stroke-dasharray="4 4"/>"##,
        b - a,
        b - a
    );
    for (i, spec) in e.objects.iter().enumerate() {
        let colour = rgb(spec.rgb);
        let pts = path(frames.iter().map(|f| f.objects[i].pos));
        let _ = writeln!(
            s,
            r#"<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="2" opacity="0.6"/>"#
        );
        let o = &last.objects[i];
        let (cx, cy, r) = (px(o.pos[0]), py(o.pos[1]), scale(o.size / 2.0));
        let shape = match spec.kind.category() {
            Category::Animal => format!(
                r##"<circle cx="{cx:.1}" cy="{cy:.1}" r="{r:.1}" fill="{colour}" stroke="#333"/>"##
            ),
            Category::Plant => format!(
                r##"<polygon points="{:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="{colour}" stroke="#333"/>"##,
                cx,
                cy - r,
                cx - r,
                cy + r,
                cx + r,
                cy + r
            ),
            Category::Furniture => format!(
                r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}" stroke="#333"/>"##,
                cx - r,
                cy - r,
                2.0 * r,
                2.0 * r
            ),
            Category::Supply => format!(
                r##"<polygon points="{:.1},{:.1} {:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="{colour}" stroke="#333"/>"##,
                cx,
                cy - r,
                cx + r,
                cy,
                cx,
                cy + r,
                cx - r,
                cy
            ),
        };
        s.push_str(&shape);
        s.push('\n');
        let mut flags = Vec::new();
        for (on, name) in [
            (o.grasped, "grasped"),
            (o.grow, "growing"),
            (o.shake, "shaking"),
        ] {
            if on {
                flags.push(name);
            }
        }
        let label = format!(
            "{i}: {} {}{}",
            spec.colour,
            spec.kind,
            if flags.is_empty() {
                String::new()
            } else {
                format!(" ({})", flags.join(", "))
            }
        );
        let _ = writeln!(
            s,
            r##"<text x="{cx:.1}" y="{:.1}" font-size="12" text-anchor="middle" fill="#111">{}</text>"##,
            cy - r - 4.0,
            escape(&label)
        );
    }
    let agent_pts = path(frames.iter().map(|f| f.agent));
    let _ = writeln!(
        s,
        r##"<polyline points="{agent_pts}" fill="none" stroke="#222" stroke-width="1.5" stroke-dasharray="5 3"/>"##
    );
    for w in frames.windows(2) {
        for i in 0..e.objects.len() {
            let (before, after) = (w[0].objects[i].grasped, w[1].objects[i].grasped);
            if before != after {
                let (x, y) = (px(w[1].agent[0]), py(w[1].agent[1]));
                let (glyph, fill) = if after {
                    ("▲", "#0a7d00")
                } else {
                    ("▼", "#b00020")
                };
                let _ = writeln!(
                    s,
                    r#"<text x="{x:.1}" y="{:.1}" font-size="14" text-anchor="middle" fill="{fill}">{glyph}</text>"#,
                    y + 5.0
                );
            }
        }
    }
    let _ = writeln!(
        s,
        r##"<circle cx="{:.1}" cy="{:.1}" r="5" fill="{}" stroke="#000"/>"##,
        px(last.agent[0]),
        py(last.agent[1]),
        if last.gripper > 0.0 { "#000" } else { "#fff" }
    );
    let x0 = ARENA + 2.0 * MARGIN + 10.0;
    let _ = writeln!(
        s,
        r#"<text x="{x0}" y="{}" font-size="15" font-weight="bold">{}</text>"#,
        MARGIN + 12.0,
        escape(title)
    );
    let _ = writeln!(
        s,
        r#"<text x="{x0}" y="{}" font-size="12">{} true descriptions at the last step:</text>"#,
        MARGIN + 32.0,
        labels.len()
    );
    for (k, l) in labels.iter().enumerate() {
        let _ = writeln!(
            s,
            r#"<text x="{x0}" y="{:.1}" font-size="11">{}</text>"#,
            MARGIN + 50.0 + line_h * k as f64,
            escape(l)
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_every_object_and_escapes() {
        let e = crate::episode::bot::play(3, 0, None, &Default::default());
        let svg = render(&e, "a <test> & more");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("a &lt;test&gt; &amp; more"));
        for o in &e.objects {
            assert!(svg.contains(o.kind.name()));
        }
        assert_eq!(svg.matches("<polyline").count(), 4);
    }
}
