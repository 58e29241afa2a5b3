//! The results figures as standalone SVG, in the style of a paper's user-study figure:
//! - preference bars: per question, one 100% bar per condition pair split into
//!   "A preferred | tie | B preferred", with the 95% Wilson interval of each side as a
//!   whisker at its edge;
//! - strengths: per question, the Bradley-Terry strength of each condition with its
//!   bootstrap 95% interval.
//!
//! Every label comes from the admin's input and is XML-escaped.

use super::results::{PairResult, Summary};
use std::fmt::Write as _;

/// Colours of conditions (and of the A and B sides of a pair).
const PALETTE: [&str; 8] = ["#4c9aff", "#f5a524", "#36c98e", "#ff5c7a", "#a78bfa", "#22d3ee", "#f472b6", "#94a3b8"];
const TIE: &str = "#5b6473";
const TEXT: &str = "#e6e9ef";
const MUTED: &str = "#8c96a8";
const FONT: &str = "system-ui, -apple-system, Segoe UI, Roboto, Helvetica, Arial, sans-serif";

/// Escape text for SVG/XML content and attributes.
pub fn xml(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c if (c as u32) < 0x20 && c != '\n' && c != '\t' => {}
            c => out.push(c),
        }
    }
    out
}

/// At most `n` characters, with an ellipsis when cut.
fn clip(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(n - 1).collect::<String>())
    }
}

fn pct(x: f64) -> String {
    format!("{:.0}%", x * 100.0)
}

/// The preference-bar figure of all questions.
pub fn preference_svg(s: &Summary) -> String {
    let (w, label_w, bar_h, row_h, head_h) = (760.0, 170.0, 20.0, 36.0, 40.0);
    let bar_x = label_w + 10.0;
    let bar_w = w - 2.0 * label_w - 20.0;
    let rows: usize = s.questions.iter().map(|q| q.pairs.len().max(1)).sum();
    let h = 40.0 + s.questions.len() as f64 * head_h + rows as f64 * row_h + 20.0;
    let mut o = String::new();
    let _ = write!(o, r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" font-family="{FONT}" font-size="12" role="img" aria-label="Preference rates per question and condition pair">"#);
    let _ = write!(o, r##"<rect width="100%" height="100%" fill="#151a21"/>"##);
    let _ = write!(o, r#"<text x="{}" y="24" fill="{TEXT}" font-size="14" font-weight="600" text-anchor="middle">Which video is better? Share of votes (95% Wilson intervals)</text>"#, w / 2.0);
    let mut y = 40.0;
    for q in &s.questions {
        let _ = write!(o, r#"<text x="20" y="{}" fill="{TEXT}" font-weight="600">{}</text>"#, y + 26.0, xml(&clip(&q.text, 115)));
        y += head_h;
        if q.pairs.is_empty() {
            y += row_h;
        }
        for p in &q.pairs {
            bar_row(&mut o, p, y, bar_x, bar_w, bar_h, label_w);
            y += row_h;
        }
    }
    o.push_str("</svg>");
    o
}

fn bar_row(o: &mut String, p: &PairResult, y: f64, x: f64, w: f64, h: f64, label_w: f64) {
    let (ca, cb) = (PALETTE[p.a % PALETTE.len()], PALETTE[p.b % PALETTE.len()]);
    let mid = y + h / 2.0 + 4.0;
    let _ = write!(o, r#"<text x="{}" y="{mid}" fill="{TEXT}" text-anchor="end">{}</text>"#, label_w, xml(&clip(&p.a_label, 24)));
    let _ = write!(o, r#"<text x="{}" y="{mid}" fill="{TEXT}">{}</text>"#, x + w + 10.0, xml(&clip(&p.b_label, 24)));
    let (Some(a), Some(t), Some(b)) = (p.a_rate, p.tie_rate, p.b_rate) else {
        let _ = write!(o, r#"<rect x="{x}" y="{y}" width="{w}" height="{h}" fill="none" stroke="{TIE}" stroke-dasharray="4 3"/><text x="{}" y="{mid}" fill="{MUTED}" text-anchor="middle">no votes yet</text>"#, x + w / 2.0);
        return;
    };
    let (wa, wt) = (a.p * w, t.p * w);
    let wb = w - wa - wt;
    let segs = [(x, wa, ca, a.p), (x + wa, wt, TIE, t.p), (x + wa + wt, wb, cb, b.p)];
    for (sx, sw, c, v) in segs {
        if sw > 0.0 {
            let _ = write!(o, r#"<rect x="{sx:.2}" y="{y}" width="{sw:.2}" height="{h}" fill="{c}"/>"#);
            if sw > 34.0 {
                let _ = write!(o, r##"<text x="{:.2}" y="{mid}" fill="#0d1015" font-weight="600" text-anchor="middle">{}</text>"##, sx + sw / 2.0, pct(v));
            }
        }
    }
    // Whiskers under the bar: a's interval from the left edge, b's from the right.
    let whisker = |o: &mut String, lo: f64, hi: f64, c: &str| {
        let (x0, x1, yw) = (x + lo * w, x + hi * w, y + h + 3.0);
        let _ = write!(o, r#"<path d="M{x0:.2} {yw} H{x1:.2} M{x0:.2} {t0} V{t1} M{x1:.2} {t0} V{t1}" stroke="{c}" stroke-width="1.5" fill="none"/>"#, t0 = yw - 3.0, t1 = yw + 3.0);
    };
    whisker(o, a.lo, a.hi, ca);
    whisker(o, 1.0 - b.hi, 1.0 - b.lo, cb);
    let _ = write!(o, r#"<text x="{}" y="{}" fill="{MUTED}" font-size="10" text-anchor="middle">n = {} · ties {} · sign test p = {:.3}</text>"#, x + w / 2.0, y + h + 15.0, p.n, p.ties, p.sign_test_p);
}

/// The Bradley-Terry figure of all questions.
pub fn strengths_svg(s: &Summary) -> String {
    let m = s.conditions.len().max(1);
    let (w, h, top, bottom, left) = (760.0, 330.0, 56.0, 74.0, 50.0);
    let plot_w = w - left - 16.0;
    let plot_h = h - top - bottom;
    let groups = s.questions.len().max(1) as f64;
    let group_w = plot_w / groups;
    let bar_w = (group_w * 0.8 / m as f64).min(46.0);
    let ymax = s.questions.iter().flat_map(|q| q.strengths.iter().map(|st| st.hi)).fold(0.0f64, f64::max).max(1.0 / m as f64) * 1.15;
    let ymax = ((ymax * 10.0).ceil() / 10.0).min(1.0);
    let ypx = |v: f64| top + plot_h * (1.0 - v / ymax);
    let mut o = String::new();
    let _ = write!(o, r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" font-family="{FONT}" font-size="12" role="img" aria-label="Bradley-Terry strengths per question">"#);
    let _ = write!(o, r##"<rect width="100%" height="100%" fill="#151a21"/>"##);
    let _ = write!(o, r#"<text x="{}" y="22" fill="{TEXT}" font-size="14" font-weight="600" text-anchor="middle">Bradley-Terry strength (sums to 1; bootstrap 95% intervals over participants)</text>"#, w / 2.0);
    // Legend.
    let mut lx = left;
    for (i, c) in s.conditions.iter().enumerate() {
        let col = PALETTE[i % PALETTE.len()];
        let _ = write!(o, r#"<rect x="{lx}" y="34" width="10" height="10" fill="{col}"/><text x="{}" y="43" fill="{TEXT}">{}</text>"#, lx + 14.0, xml(&clip(c, 22)));
        lx += 24.0 + clip(c, 22).chars().count() as f64 * 6.6;
    }
    // Axis and grid.
    let mut t = 0.0;
    while t <= ymax + 1e-9 {
        let yy = ypx(t);
        let _ = write!(o, r##"<path d="M{left} {yy:.2} H{}" stroke="#262e3a"/><text x="{}" y="{:.2}" fill="{MUTED}" text-anchor="end">{t:.1}</text>"##, left + plot_w, left - 6.0, yy + 4.0);
        t += 0.1;
    }
    let even = 1.0 / m as f64;
    let _ = write!(o, r#"<path d="M{left} {:.2} H{}" stroke="{MUTED}" stroke-dasharray="5 4"/>"#, ypx(even), left + plot_w);
    for (g, q) in s.questions.iter().enumerate() {
        let gx = left + g as f64 * group_w + (group_w - bar_w * m as f64) / 2.0;
        for st in &q.strengths {
            let x = gx + st.condition as f64 * bar_w;
            let col = PALETTE[st.condition % PALETTE.len()];
            let _ = write!(o, r#"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{:.2}" fill="{col}"><title>{}: {:.3} [{:.3}, {:.3}]</title></rect>"#, x + 2.0, ypx(st.strength), bar_w - 4.0, ypx(0.0) - ypx(st.strength), xml(&st.label), st.strength, st.lo, st.hi);
            let cx = x + bar_w / 2.0;
            let _ = write!(o, r#"<path d="M{cx:.2} {:.2} V{:.2} M{:.2} {:.2} H{:.2} M{:.2} {:.2} H{:.2}" stroke="{TEXT}" stroke-width="1.3"/>"#, ypx(st.lo), ypx(st.hi), cx - 5.0, ypx(st.lo), cx + 5.0, cx - 5.0, ypx(st.hi), cx + 5.0);
        }
        let _ = write!(o, r#"<text x="{:.2}" y="{}" fill="{TEXT}" text-anchor="middle">{}</text>"#, left + (g as f64 + 0.5) * group_w, h - bottom + 20.0, xml(&clip(&q.id, 24)));
        let _ = write!(o, r#"<text x="{:.2}" y="{}" fill="{MUTED}" font-size="10" text-anchor="middle">{}</text>"#, left + (g as f64 + 0.5) * group_w, h - bottom + 36.0, xml(&clip(&q.text, (group_w / 5.5) as usize)));
    }
    let _ = write!(o, r#"<text x="{left}" y="{}" fill="{MUTED}" font-size="10">dashed: all conditions equal (1/{m})</text>"#, h - 10.0);
    o.push_str("</svg>");
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_are_escaped() {
        assert_eq!(xml("<script>alert('x') & \"y\"</script>"), "&lt;script&gt;alert(&#39;x&#39;) &amp; &quot;y&quot;&lt;/script&gt;");
    }
}
