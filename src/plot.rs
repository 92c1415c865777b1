//! `truthsim plot`: an SVG report of a [`RunLog`] that a person understands at a glance.
//!
//! Owns the picture: a header (scenario, runs, seed, status, verdict and the first rejected
//! tests), a legend, and per state two panels — the sample σ(t) against the analytic σ(t) with
//! the pointwise acceptance band for a sample σ of N runs, and the sample mean against the
//! analytic mean with its band μ ± z·σ/√N. Checkpoints are marked; a checkpoint where a test on
//! the state (or a joint test) rejected is marked red.
//!
//! The SVG is written by hand: the picture needs lines, filled bands and text only, the output is
//! deterministic and small, and no plotting crate (with its font and image dependencies) enters
//! the build. It reads a `RunLog` only; it computes no statistics beyond the bands' quantiles and
//! does no I/O except in [`write_report`].
//!
//! # Algorithm
//! Bands at level 1 − α (α from `truthsim.acceptance`, else 0.01), pointwise in time:
//! - sample σ of N runs about the sample mean: (N−1)s²/σ² ~ χ²_{N−1}, so
//!   s ∈ [σ·√(χ²_{N−1,α/2}/(N−1)), σ·√(χ²_{N−1,1−α/2}/(N−1))];
//! - sample mean: x̄ ~ N(μ, σ²/N), so x̄ ∈ μ ± z_{1−α/2}·σ/√N.
//!
//! Long series are thinned for drawing: smooth analytic curves by an even stride, noisy sample
//! curves by keeping the minimum and maximum of each pixel column, so no spike disappears.
//!
//! # Correctness
//! The quantiles come from statrs (χ² by safeguarded Newton on the regularized gamma function,
//! the normal by the inverse error function); the band formulas are the `mean_z` and
//! `var_chi2_sample_mean` tests of `docs/statistics.md` §3 at a single epoch, so an ensemble
//! that passes those tests stays inside its band at about the 1 − α rate per epoch (not
//! family-wise: some excursions are expected).

use std::fmt::Write as _;
use std::path::Path;

use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

use crate::error::{Error, InputError, Result};
use crate::log::{RunConfig, RunLog, Status};
use crate::moments::Moments;

const WIDTH: f64 = 1200.0;
const MARGIN_LEFT: f64 = 90.0;
const MARGIN_RIGHT: f64 = 30.0;
const GAP: f64 = 100.0;
const HEADER: f64 = 150.0;
const ROW: f64 = 250.0;
const PANEL_H: f64 = 180.0;
const FOOTER: f64 = 40.0;

const C_ANALYTIC: &str = "#1f4e9c";
const C_SAMPLE: &str = "#e6550d";
const C_BAND: &str = "#9ecae1";
const C_GRID: &str = "#e4e4e4";
const C_CHECK: &str = "#8c8c8c";
const C_REJECT: &str = "#d62728";
const C_PASS: &str = "#2ca02c";
const C_REPORTED: &str = "#6a3d9a";
const FONT: &str = "DejaVu Sans, Helvetica, Arial, sans-serif";

/// Renders the report of `log` as an SVG document.
pub fn report_svg(log: &RunLog) -> Result<String, InputError> {
    if log.analytic.is_empty() && log.ensemble.is_empty() {
        return Err(InputError::at(
            "",
            "has no /analytic/moments and no /ensemble/moments to plot",
        )
        .in_file(&log.path));
    }
    let cfg = &log.config;
    let n = cfg.n();
    let alpha = log.acceptance_summary.as_ref().map_or(0.01, |a| a.alpha);
    let runs = log.ensemble.last().map_or(0, |m| m.runs);
    let bands = Bands::new(runs, alpha);
    let time = TimeAxis::new(cfg.duration_s());
    // One row per state, then one per design state of each filter (its estimation error).
    let mut rows: Vec<Row<'_>> = (0..n)
        .map(|i| Row {
            title: cfg.states[i].clone(),
            label: cfg.states[i].clone(),
            unit: cfg.units[i].clone(),
            analytic: &log.analytic,
            ensemble: &log.ensemble,
            reported: None,
            i,
            marks: checkpoint_marks(log, i),
        })
        .collect();
    for (name, states) in filter_list(log) {
        let Some(f) = log.filters.get(&name) else {
            continue;
        };
        for (i, st) in states.iter().enumerate() {
            let unit = cfg
                .states
                .iter()
                .position(|s| s == st)
                .map_or(String::new(), |k| cfg.units[k].clone());
            rows.push(Row {
                title: format!("{name} e({st})"),
                label: format!("e {st}"),
                unit,
                analytic: &f.analytic,
                ensemble: &f.error,
                reported: Some(&f.reported),
                i,
                marks: Vec::new(),
            });
        }
    }
    let height = HEADER + ROW * rows.len() as f64 + FOOTER;

    let mut svg = String::with_capacity(1 << 16);
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" viewBox="0 0 {WIDTH} {height}" font-family="{FONT}">"#
    );
    let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
    header(&mut svg, log, &bands, runs);

    let panel_w = (WIDTH - MARGIN_LEFT - MARGIN_RIGHT - GAP) / 2.0;
    let count = rows.len();
    for (r, row) in rows.iter().enumerate() {
        let top = HEADER + ROW * r as f64 + 34.0;
        let (name, unit, i, marks) = (&row.title, &row.unit, row.i, &row.marks);
        let bottom_row = r + 1 == count;

        // σ panel (a filter's: actual σ of the ensemble, analytic σ_e and reported σ̂).
        let a_sd = series(cfg, row.analytic, |m| m.std_of(i));
        let s_sd = series(cfg, row.ensemble, |m| m.std_of(i));
        let r_sd = row
            .reported
            .map_or(Vec::new(), |rep| series(cfg, rep, |m| m.std_of(i)));
        let (lo, hi) = match &bands.sigma {
            Some((qlo, qhi)) => (scaled(&a_sd, *qlo), scaled(&a_sd, *qhi)),
            None => (Vec::new(), Vec::new()),
        };
        let all_sd: Vec<(f64, f64)> = a_sd.iter().chain(&r_sd).copied().collect();
        let left = Panel::new(
            MARGIN_LEFT,
            top,
            panel_w,
            &time,
            [&all_sd, &s_sd, &lo, &hi],
            &format!("σ({})", row.label),
            unit,
            bottom_row,
        );
        let title = if row.reported.is_some() {
            format!("{name}: σ ensemble, analytic, reported (dashed)")
        } else {
            format!("{name}: standard deviation")
        };
        left.draw(&mut svg, &title, marks, |svg, p| {
            p.band(svg, &lo, &hi);
            p.line(svg, &a_sd, C_ANALYTIC, 2.0, false);
            p.dashed(svg, &r_sd, C_REPORTED, 1.8);
            p.line(svg, &s_sd, C_SAMPLE, 1.3, true);
        });

        // Mean panel.
        let a_mu = series(cfg, row.analytic, |m| m.mean[i]);
        let s_mu = series(cfg, row.ensemble, |m| m.mean[i]);
        let (lo, hi) = match bands.z {
            Some(z) if runs > 0 => {
                let half = z / (runs as f64).sqrt();
                let lo = a_mu
                    .iter()
                    .zip(&a_sd)
                    .map(|(m, s)| (m.0, m.1 - half * s.1))
                    .collect();
                let hi = a_mu
                    .iter()
                    .zip(&a_sd)
                    .map(|(m, s)| (m.0, m.1 + half * s.1))
                    .collect();
                (lo, hi)
            }
            _ => (Vec::new(), Vec::new()),
        };
        let right = Panel::new(
            MARGIN_LEFT + panel_w + GAP,
            top,
            panel_w,
            &time,
            [&a_mu, &s_mu, &lo, &hi],
            &format!("mean({})", row.label),
            unit,
            bottom_row,
        );
        right.draw(&mut svg, &format!("{name}: mean"), marks, |svg, p| {
            p.band(svg, &lo, &hi);
            p.line(svg, &a_mu, C_ANALYTIC, 2.0, false);
            p.line(svg, &s_mu, C_SAMPLE, 1.3, true);
        });
    }
    let _ = writeln!(
        svg,
        r##"<text x="{MARGIN_LEFT}" y="{:.1}" font-size="12" fill="#666">Bands are pointwise (per epoch) at level 1 − α; the acceptance tests control the family-wise rate over all checkpoints. Written by truthsim {} from {}.</text>"##,
        height - 14.0,
        esc(&cfg.version),
        esc(&file_name(&log.path))
    );
    svg.push_str("</svg>\n");
    Ok(svg)
}

/// One row of panels: a state, or one design state's estimation error of a filter.
struct Row<'a> {
    title: String,
    /// The quantity in the axis labels.
    label: String,
    unit: String,
    analytic: &'a [Moments],
    ensemble: &'a [Moments],
    /// A filter's reported P̂.
    reported: Option<&'a [Moments]>,
    i: usize,
    marks: Vec<(f64, bool)>,
}

/// The filters of `truthsim.filters`: name and design states, in order.
fn filter_list(log: &RunLog) -> Vec<(String, Vec<String>)> {
    log.metadata
        .get(crate::log::metadata::FILTERS)
        .and_then(|m| m.get("filters"))
        .and_then(|t| serde_json::from_str::<Vec<serde_json::Value>>(t).ok())
        .unwrap_or_default()
        .iter()
        .filter_map(|f| {
            let name = f["name"].as_str()?.to_string();
            let states = f["states"]
                .as_array()?
                .iter()
                .filter_map(|s| s.as_str().map(str::to_string))
                .collect();
            Some((name, states))
        })
        .collect()
}

/// Renders the report and writes it to `path`.
pub fn write_report(log: &RunLog, path: impl AsRef<Path>) -> Result<()> {
    let svg = report_svg(log)?;
    let path = path.as_ref();
    std::fs::write(path, svg).map_err(|e| Error::io(format!("writing {}", path.display()), e))
}

fn file_name(path: &str) -> String {
    Path::new(path)
        .file_name()
        .map_or_else(|| path.to_string(), |f| f.to_string_lossy().into_owned())
}

/// XML text escaping.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            _ => out.push(c),
        }
    }
    out
}

/// The band multipliers for N runs at level 1 − α.
struct Bands {
    alpha: f64,
    /// √(χ²_{N−1,α/2}/(N−1)), √(χ²_{N−1,1−α/2}/(N−1)).
    sigma: Option<(f64, f64)>,
    /// z_{1−α/2}.
    z: Option<f64>,
}

impl Bands {
    fn new(runs: u64, alpha: f64) -> Bands {
        if runs < 2 {
            return Bands {
                alpha,
                sigma: None,
                z: None,
            };
        }
        let dof = (runs - 1) as f64;
        let chi2 = ChiSquared::new(dof).expect("dof >= 1");
        let q = |p: f64| (chi2.inverse_cdf(p) / dof).sqrt();
        let normal = Normal::new(0.0, 1.0).expect("standard normal");
        Bands {
            alpha,
            sigma: Some((q(alpha / 2.0), q(1.0 - alpha / 2.0))),
            z: Some(normal.inverse_cdf(1.0 - alpha / 2.0)),
        }
    }

    fn level_percent(&self) -> String {
        let p = 100.0 * (1.0 - self.alpha);
        let s = format!("{p:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// (t, value) pairs of one component of a moment topic.
fn series(cfg: &RunConfig, ms: &[Moments], f: impl Fn(&Moments) -> f64) -> Vec<(f64, f64)> {
    ms.iter().map(|m| (cfg.time(m.step as u64), f(m))).collect()
}

fn scaled(s: &[(f64, f64)], k: f64) -> Vec<(f64, f64)> {
    s.iter().map(|&(t, v)| (t, v * k)).collect()
}

/// Checkpoint times for state `i`, each with whether a test on `i` (or a joint test) rejected.
fn checkpoint_marks(log: &RunLog, i: usize) -> Vec<(f64, bool)> {
    let cfg = &log.config;
    cfg.checkpoints
        .iter()
        .map(|&k| {
            let rejected = log.acceptance.iter().any(|r| {
                r.step == k
                    && !r.passed
                    && !r.test.starts_with(crate::acceptance::MEASUREMENT_PREFIX)
                    && !r.test.starts_with(crate::acceptance::INNOVATION_PREFIX)
                    && (r.state == i as i64 || r.state < 0)
            });
            (cfg.time(k), rejected)
        })
        .collect()
}

fn header(svg: &mut String, log: &RunLog, bands: &Bands, runs: u64) {
    let cfg = &log.config;
    let _ = writeln!(
        svg,
        r##"<text x="{MARGIN_LEFT}" y="36" font-size="24" font-weight="bold" fill="#222">{}</text>"##,
        esc(&format!("truthsim report — {}", cfg.scenario))
    );
    let status = match log.status {
        Status::Complete => String::from("complete"),
        Status::Interrupted => format!(
            "INTERRUPTED after {} of {} runs",
            log.runs_completed, cfg.runs
        ),
        Status::Partial => format!("PARTIAL merge: {} of {} runs", log.runs_completed, cfg.runs),
    };
    let _ = writeln!(
        svg,
        r##"<text x="{MARGIN_LEFT}" y="60" font-size="14" fill="#444">{}</text>"##,
        esc(&format!(
            "{runs} runs · seed {} · dt = {} s · {} steps ({} s) · {} · qd: {} · run {status}",
            cfg.seed,
            cfg.dt_s,
            cfg.steps,
            cfg.duration_s(),
            plural(cfg.n(), "state"),
            cfg.qd_method
        ))
    );
    let (text, color) = match &log.acceptance_summary {
        Some(a) => {
            let accepted = a.rejected == 0;
            (
                format!(
                    "Verdict: {} — {} of {} tests rejected at family-wise α = {}",
                    if accepted { "ACCEPTED" } else { "REJECTED" },
                    a.rejected,
                    a.tests,
                    a.alpha
                ),
                if accepted { C_PASS } else { C_REJECT },
            )
        }
        None => ("Verdict: acceptance tests not run".to_string(), "#666"),
    };
    let _ = writeln!(
        svg,
        r#"<text x="{MARGIN_LEFT}" y="86" font-size="16" font-weight="bold" fill="{color}">{}</text>"#,
        esc(&text)
    );
    let rejected: Vec<String> = log
        .acceptance
        .iter()
        .filter(|r| !r.passed)
        .take(3)
        .map(|r| {
            format!(
                "{} on {} at t = {} s (Holm p = {:.2e})",
                r.test,
                log.test_label(&r.test, r.state),
                cfg.time(r.step),
                r.p_adjusted
            )
        })
        .collect();
    if !rejected.is_empty() {
        let more = log.acceptance.iter().filter(|r| !r.passed).count() - rejected.len();
        let tail = if more > 0 {
            format!("; and {more} more")
        } else {
            String::new()
        };
        let _ = writeln!(
            svg,
            r#"<text x="{MARGIN_LEFT}" y="106" font-size="13" fill="{C_REJECT}">{}</text>"#,
            esc(&format!("Rejected: {}{tail}", rejected.join("; ")))
        );
    }

    // Legend.
    let y = 132.0;
    let mut x = MARGIN_LEFT;
    let mut item = |svg: &mut String, label: &str, glyph: &dyn Fn(&mut String, f64)| {
        glyph(svg, x);
        let _ = writeln!(
            svg,
            r##"<text x="{:.1}" y="{:.1}" font-size="13" fill="#222">{}</text>"##,
            x + 34.0,
            y + 4.5,
            esc(label)
        );
        x += 34.0 + 7.4 * label.chars().count() as f64 + 26.0;
    };
    item(svg, "analytic", &|svg, x| {
        let _ = writeln!(
            svg,
            r#"<line x1="{x:.1}" y1="{y}" x2="{:.1}" y2="{y}" stroke="{C_ANALYTIC}" stroke-width="2.5"/>"#,
            x + 26.0
        );
    });
    item(svg, &format!("sample ({runs} runs)"), &|svg, x| {
        let _ = writeln!(
            svg,
            r#"<line x1="{x:.1}" y1="{y}" x2="{:.1}" y2="{y}" stroke="{C_SAMPLE}" stroke-width="2"/>"#,
            x + 26.0
        );
    });
    if bands.sigma.is_some() {
        item(
            svg,
            &format!(
                "{} % band for the sample of N = {runs}",
                bands.level_percent()
            ),
            &|svg, x| {
                let _ = writeln!(
                    svg,
                    r#"<rect x="{x:.1}" y="{:.1}" width="26" height="12" fill="{C_BAND}" fill-opacity="0.55"/>"#,
                    y - 6.0
                );
            },
        );
    }
    item(svg, "checkpoint", &|svg, x| {
        let _ = writeln!(
            svg,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{C_CHECK}" stroke-width="1" stroke-dasharray="3,3"/>"#,
            x + 13.0,
            y - 8.0,
            x + 13.0,
            y + 8.0
        );
    });
    item(svg, "test rejected here", &|svg, x| {
        let _ = writeln!(
            svg,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{C_REJECT}" stroke-width="2.5"/>"#,
            x + 13.0,
            y - 8.0,
            x + 13.0,
            y + 8.0
        );
    });
}

fn plural(k: usize, word: &str) -> String {
    if k == 1 {
        format!("1 {word}")
    } else {
        format!("{k} {word}s")
    }
}

/// Time axis unit chosen from the duration, so tick labels stay short.
struct TimeAxis {
    max_s: f64,
    unit: &'static str,
    per_unit_s: f64,
}

impl TimeAxis {
    fn new(duration_s: f64) -> TimeAxis {
        let (unit, per_unit_s) = if duration_s <= 1200.0 {
            ("s", 1.0)
        } else if duration_s <= 72_000.0 {
            ("min", 60.0)
        } else {
            ("h", 3600.0)
        };
        TimeAxis {
            max_s: duration_s.max(f64::MIN_POSITIVE),
            unit,
            per_unit_s,
        }
    }
}

/// "Nice" tick positions covering [lo, hi] (steps of 1, 2 or 5 × 10^k).
fn ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let raw = (hi - lo) / target as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    ((first..=last).map(|k| k as f64 * step).collect(), step)
}

/// Tick label text: at most the decimals the step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s.trim_start_matches(['-', '0', '.']).is_empty() {
        s[1..].to_string()
    } else {
        s
    }
}

/// Thins a smooth series to at most `max` points by an even stride (keeping the last point).
fn stride(s: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if s.len() <= max {
        return s.to_vec();
    }
    let k = s.len().div_ceil(max);
    let mut out: Vec<(f64, f64)> = s.iter().step_by(k).copied().collect();
    if let Some(&last) = s.last()
        && out.last() != Some(&last)
    {
        out.push(last);
    }
    out
}

/// Thins a noisy series to the minimum and maximum of each of `bins` equal time bins, in time
/// order, so the drawn envelope keeps every excursion.
fn min_max(s: &[(f64, f64)], bins: usize, t_max: f64) -> Vec<(f64, f64)> {
    if s.len() <= 2 * bins {
        return s.to_vec();
    }
    let mut out = Vec::with_capacity(2 * bins + 2);
    let mut i = 0;
    while i < s.len() {
        let bin = ((s[i].0 / t_max) * bins as f64).floor();
        let mut j = i;
        let (mut lo, mut hi) = (i, i);
        while j < s.len() && ((s[j].0 / t_max) * bins as f64).floor() == bin {
            if s[j].1 < s[lo].1 {
                lo = j;
            }
            if s[j].1 > s[hi].1 {
                hi = j;
            }
            j += 1;
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push(s[a]);
        if b != a {
            out.push(s[b]);
        }
        i = j;
    }
    out
}

/// One plot area with its data ranges.
struct Panel<'a> {
    x0: f64,
    y0: f64,
    w: f64,
    h: f64,
    time: &'a TimeAxis,
    y_lo: f64,
    y_hi: f64,
    /// Values are drawn divided by 10^exp (shown as "×1e{exp}" in the axis label).
    exp: i32,
    y_label: String,
    x_label: bool,
}

impl<'a> Panel<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        x0: f64,
        y0: f64,
        w: f64,
        time: &'a TimeAxis,
        data: [&Vec<(f64, f64)>; 4],
        quantity: &str,
        unit: &str,
        x_label: bool,
    ) -> Panel<'a> {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for s in data {
            for &(_, v) in s.iter() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        if hi - lo <= 1e-12 * hi.abs().max(lo.abs()) {
            let pad = if hi == 0.0 { 1.0 } else { 0.05 * hi.abs() };
            (lo, hi) = (lo - pad, hi + pad);
        } else {
            let pad = 0.06 * (hi - lo);
            (lo, hi) = (lo - pad, hi + pad);
        }
        let big = lo.abs().max(hi.abs());
        let exp = if !(1e-2..1e4).contains(&big) {
            (big.log10().floor() as i32).div_euclid(3) * 3
        } else {
            0
        };
        let unit_text = match (exp, unit.is_empty()) {
            (0, true) => String::new(),
            (0, false) => format!(" [{unit}]"),
            (e, true) => format!(" [×1e{e}]"),
            (e, false) => format!(" [1e{e} {unit}]"),
        };
        Panel {
            x0,
            y0,
            w,
            h: PANEL_H,
            time,
            y_lo: lo,
            y_hi: hi,
            exp,
            y_label: format!("{quantity}{unit_text}"),
            x_label,
        }
    }

    fn px(&self, t_s: f64) -> f64 {
        self.x0 + self.w * (t_s / self.time.max_s)
    }

    fn py(&self, v: f64) -> f64 {
        self.y0 + self.h * (1.0 - (v - self.y_lo) / (self.y_hi - self.y_lo))
    }

    fn draw(
        &self,
        svg: &mut String,
        title: &str,
        marks: &[(f64, bool)],
        content: impl FnOnce(&mut String, &Panel),
    ) {
        let (x0, y0, w, h) = (self.x0, self.y0, self.w, self.h);
        let _ = writeln!(
            svg,
            r##"<text x="{x0:.1}" y="{:.1}" font-size="15" font-weight="bold" fill="#222">{}</text>"##,
            y0 - 10.0,
            esc(title)
        );
        // Grid and tick labels.
        let scale = 10f64.powi(self.exp);
        let (yt, ystep) = ticks(self.y_lo / scale, self.y_hi / scale, 5);
        for v in yt {
            let y = self.py(v * scale);
            let _ = writeln!(
                svg,
                r#"<line x1="{x0:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{C_GRID}" stroke-width="1"/>"#,
                x0 + w
            );
            let _ = writeln!(
                svg,
                r##"<text x="{:.1}" y="{:.1}" font-size="12" fill="#333" text-anchor="end">{}</text>"##,
                x0 - 6.0,
                y + 4.0,
                tick_label(v, ystep)
            );
        }
        let t_max = self.time.max_s / self.time.per_unit_s;
        let (xt, xstep) = ticks(0.0, t_max, 6);
        for v in xt {
            let x = self.px(v * self.time.per_unit_s);
            let _ = writeln!(
                svg,
                r#"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="{C_GRID}" stroke-width="1"/>"#,
                y0 + h
            );
            let _ = writeln!(
                svg,
                r##"<text x="{x:.1}" y="{:.1}" font-size="12" fill="#333" text-anchor="middle">{}</text>"##,
                y0 + h + 16.0,
                tick_label(v, xstep)
            );
        }
        // Checkpoints.
        for &(t, rejected) in marks {
            let x = self.px(t);
            let (color, width, dash) = if rejected {
                (C_REJECT, 2.5, "")
            } else {
                (C_CHECK, 1.0, r#" stroke-dasharray="3,3""#)
            };
            let _ = writeln!(
                svg,
                r#"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="{color}" stroke-width="{width}"{dash}/>"#,
                y0 + h
            );
        }
        // Data, clipped to the frame.
        let clip = format!("clip{}_{}", x0 as i64, y0 as i64);
        let _ = writeln!(
            svg,
            r#"<clipPath id="{clip}"><rect x="{x0:.1}" y="{y0:.1}" width="{w:.1}" height="{h:.1}"/></clipPath><g clip-path="url(#{clip})">"#
        );
        content(svg, self);
        svg.push_str("</g>\n");
        let _ = writeln!(
            svg,
            r##"<rect x="{x0:.1}" y="{y0:.1}" width="{w:.1}" height="{h:.1}" fill="none" stroke="#555" stroke-width="1"/>"##
        );
        // Axis labels.
        let cy = y0 + h / 2.0;
        let lx = x0 - 62.0;
        let _ = writeln!(
            svg,
            r##"<text x="{lx:.1}" y="{cy:.1}" font-size="13" fill="#222" text-anchor="middle" transform="rotate(-90 {lx:.1} {cy:.1})">{}</text>"##,
            esc(&self.y_label)
        );
        if self.x_label {
            let _ = writeln!(
                svg,
                r##"<text x="{:.1}" y="{:.1}" font-size="13" fill="#222" text-anchor="middle">t [{}]</text>"##,
                x0 + w / 2.0,
                y0 + h + 36.0,
                self.time.unit
            );
        }
    }

    fn points(&self, s: &[(f64, f64)]) -> String {
        let mut out = String::with_capacity(s.len() * 14);
        for &(t, v) in s {
            let _ = write!(out, "{:.1},{:.1} ", self.px(t), self.py(v));
        }
        out.pop();
        out
    }

    /// A smooth series dashed (a filter's reported σ̂).
    fn dashed(&self, svg: &mut String, s: &[(f64, f64)], color: &str, width: f64) {
        if s.is_empty() {
            return;
        }
        let s = stride(s, 2 * self.w as usize);
        let _ = writeln!(
            svg,
            r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="{width}" stroke-dasharray="6 4" stroke-linejoin="round"/>"#,
            self.points(&s)
        );
    }

    fn line(&self, svg: &mut String, s: &[(f64, f64)], color: &str, width: f64, noisy: bool) {
        if s.is_empty() {
            return;
        }
        let bins = self.w as usize;
        let s = if noisy {
            min_max(s, bins, self.time.max_s)
        } else {
            stride(s, 2 * bins)
        };
        let _ = writeln!(
            svg,
            r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="{width}" stroke-linejoin="round"/>"#,
            self.points(&s)
        );
    }

    fn band(&self, svg: &mut String, lo: &[(f64, f64)], hi: &[(f64, f64)]) {
        if lo.is_empty() {
            return;
        }
        let bins = 2 * self.w as usize;
        let mut outline = stride(lo, bins);
        outline.extend(stride(hi, bins).into_iter().rev());
        let _ = writeln!(
            svg,
            r#"<polygon points="{}" fill="{C_BAND}" fill-opacity="0.55" stroke="none"/>"#,
            self.points(&outline)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_multipliers_match_known_quantiles() {
        // χ²_{99} quantiles at 0.005 / 0.995: 66.5101 and 138.9868 (tables); z_{0.995} = 2.5758.
        let b = Bands::new(100, 0.01);
        let (lo, hi) = b.sigma.unwrap();
        assert!(
            (lo * lo * 99.0 - 66.5101).abs() < 1e-3,
            "{}",
            lo * lo * 99.0
        );
        assert!(
            (hi * hi * 99.0 - 138.9868).abs() < 1e-3,
            "{}",
            hi * hi * 99.0
        );
        assert!((b.z.unwrap() - 2.575829).abs() < 1e-5);
        assert_eq!(b.level_percent(), "99");
        assert!(Bands::new(1, 0.01).sigma.is_none());
    }

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        let (t, step) = ticks(0.0, 100.0, 6);
        assert_eq!(step, 20.0);
        assert_eq!(t, vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
        let (t, step) = ticks(-0.013, 0.021, 5);
        assert_eq!(step, 0.01);
        assert_eq!(t.len(), 4);
        assert_eq!(tick_label(t[1], step), "0.00");
        assert_eq!(tick_label(-0.0, 1.0), "0");
    }

    #[test]
    fn min_max_keeps_every_extreme() {
        let s: Vec<(f64, f64)> = (0..10_000)
            .map(|k| (k as f64, if k == 4321 { 50.0 } else { (k as f64).sin() }))
            .collect();
        let thin = min_max(&s, 100, 10_000.0);
        assert!(thin.len() <= 200);
        assert!(thin.contains(&(4321.0, 50.0)));
        assert!(thin.windows(2).all(|w| w[0].0 < w[1].0));
    }
}
