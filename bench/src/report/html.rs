//! The page around the charts: one self-contained HTML document (inline CSS, inline SVG, no
//! script, no external resource), written so that it is also well-formed XML.

use std::fmt::Write as _;

pub use super::svg::esc;

/// The stylesheet (no `<` or `&`, so the page stays well-formed XML).
const CSS: &str = r#"
:root { --fg: #1d1d1f; --muted: #666; --line: #d8d8d8; --bg: #fff; --panel: #f6f7f9; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--fg); background: var(--bg); }
header { padding: 14px 22px 8px; border-bottom: 1px solid var(--line); }
header h1 { font-size: 20px; margin: 0 0 4px; }
header p { margin: 2px 0; color: var(--muted); }
.warning { background: #fff4e5; border: 1px solid #f0b35a; padding: 8px 12px; margin: 10px 22px; border-radius: 4px; }
main { display: grid; grid-template-columns: minmax(0, 1fr) 30rem; gap: 18px; padding: 12px 22px 30px; align-items: start; }
@media (max-width: 1250px) { main { grid-template-columns: minmax(0, 1fr); } }
.figures { min-width: 0; }
aside { position: sticky; top: 8px; max-height: calc(100vh - 16px); overflow: auto; background: var(--panel); border: 1px solid var(--line); border-radius: 6px; padding: 4px 14px 14px; }
aside h2, section h2, .figures h2 { font-size: 15px; margin: 14px 0 6px; }
figure.chart { margin: 0 0 10px; }
figure.chart figcaption { font-weight: 600; margin: 6px 0 0; }
svg.plot { width: 100%; height: auto; display: block; font-size: 11px; }
svg.plot text { fill: #333; }
svg.plot .frame { fill: none; stroke: #bbb; }
svg.plot .domain { stroke: #999; }
svg.plot .grid { stroke: #eee; }
svg.plot .axis-title { font-size: 12px; fill: #444; }
svg.plot .line { fill: none; stroke-width: 1.3; stroke-linejoin: round; }
svg.plot .dashed { stroke-dasharray: 6 4; }
svg.plot .area { opacity: 0.25; stroke: none; }
svg.plot .vline { stroke-width: 1.2; stroke-dasharray: 3 3; }
svg.plot .no-data { fill: #999; font-size: 13px; }
svg.plot .bar-label { font-size: 10px; fill: #444; }
p.note { margin: 0 0 4px 150px; color: var(--muted); font-size: 12.5px; }
table { border-collapse: collapse; width: 100%; margin: 2px 0 8px; font-size: 12.5px; }
th, td { border-bottom: 1px solid var(--line); padding: 3px 6px; text-align: left; vertical-align: top; overflow-wrap: anywhere; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
.pass { color: #11773a; font-weight: 600; }
.fail { color: #b3261e; font-weight: 600; }
.muted { color: var(--muted); }
ul.missing { padding-left: 18px; margin: 4px 0; }
section.wide { padding: 0 22px 20px; }
td.heat { text-align: center; font-variant-numeric: tabular-nums; }
"#;

fn is_num(c: &str) -> bool {
    let t = c.trim();
    let t = t
        .strip_suffix(" s")
        .or_else(|| t.strip_suffix(" %"))
        .or_else(|| t.strip_suffix('%'))
        .unwrap_or(t);
    t.parse::<f64>().is_ok()
}

/// A table: header cells, rows of cells; numbers (with a unit of s or %) are right-aligned,
/// and so is the header of a column of numbers.
pub fn table(out: &mut String, class: &str, head: &[&str], rows: &[Vec<String>]) {
    let _ = write!(out, "<table class=\"{}\"><thead><tr>", esc(class));
    for (i, h) in head.iter().enumerate() {
        let numeric = !rows.is_empty() && rows.iter().all(|r| r.get(i).is_some_and(|c| is_num(c)));
        let _ = write!(
            out,
            "<th{}>{}</th>",
            if numeric { " class=\"num\"" } else { "" },
            esc(h)
        );
    }
    out.push_str("</tr></thead><tbody>");
    for r in rows {
        out.push_str("<tr>");
        for c in r {
            let _ = write!(
                out,
                "<td{}>{}</td>",
                if is_num(c) { " class=\"num\"" } else { "" },
                esc(c)
            );
        }
        out.push_str("</tr>");
    }
    out.push_str("</tbody></table>");
}

/// A table cell that is already HTML (e.g. a PASS/FAIL span).
pub fn raw_cell_table(out: &mut String, class: &str, head: &[&str], rows: &[Vec<String>]) {
    let _ = write!(out, "<table class=\"{}\"><thead><tr>", esc(class));
    for h in head {
        let _ = write!(out, "<th>{}</th>", esc(h));
    }
    out.push_str("</tr></thead><tbody>");
    for r in rows {
        out.push_str("<tr>");
        for c in r {
            let _ = write!(out, "<td>{c}</td>");
        }
        out.push_str("</tr>");
    }
    out.push_str("</tbody></table>");
}

/// The whole page: `header_html`, optional warnings, the figures and the aside (both HTML),
/// and sections below.
pub fn page(
    title: &str,
    header_html: &str,
    warnings: &[String],
    figures_html: &str,
    aside_html: &str,
    below_html: &str,
) -> String {
    let mut out = String::with_capacity(figures_html.len() + aside_html.len() + 8192);
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"/>\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"/>\
         <meta name=\"generator\" content=\"tankbench {}\"/>\
         <title>{}</title><style>{CSS}</style></head><body><header>{header_html}</header>",
        env!("CARGO_PKG_VERSION"),
        esc(title)
    );
    for w in warnings {
        let _ = write!(out, "<div class=\"warning\">{}</div>", esc(w));
    }
    let _ = writeln!(
        out,
        "<main><div class=\"figures\">{figures_html}</div><aside>{aside_html}</aside></main>{below_html}</body></html>"
    );
    out
}

/// `v` with `d` decimals and a unit, or "–" when not finite.
pub fn num(v: f64, d: usize, unit: &str) -> String {
    if v.is_finite() {
        if unit.is_empty() {
            format!("{v:.d$}")
        } else {
            format!("{v:.d$} {unit}")
        }
    } else {
        "–".into()
    }
}

/// Write `html` to `path` atomically (temp file + rename: never half-written).
pub fn write_atomic(path: &std::path::Path, html: &str) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, html)?;
    std::fs::rename(&tmp, path)
}
