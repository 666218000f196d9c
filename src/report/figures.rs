//! The paper's analysis figures, each written as PNG and SVG with plotters: Q against V per
//! chunk (with Pearson's r for successful and failed rollouts), histograms of Q, success rates
//! with interval bars, and the critic's ranking of N candidate chunks at one state.
//!
//! Text needs a font: plotters' pure-Rust `ab_glyph` path is used with a TrueType font read once
//! from `PACL_FONT` or the usual system locations (DejaVu, Liberation, Noto). Without one, figures
//! fail with an error that says so; nothing is half-written (temp file, then rename).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use thiserror::Error;

use crate::stats::pearson;

#[derive(Debug, Error)]
pub enum FigureError {
    #[error("no TrueType font found for figure text: set PACL_FONT to a .ttf file (looked in {0})")]
    NoFont(String),
    #[error("drawing {path}: {message}")]
    Draw { path: PathBuf, message: String },
    #[error("writing {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("figure '{0}' has no data to draw")]
    Empty(String),
}

const FONT_CANDIDATES: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/noto/NotoSans-Regular.ttf",
];

/// Registers the figure font once per process.
fn ensure_font() -> Result<(), FigureError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(path) = std::env::var_os("PACL_FONT") {
            candidates.push(path.into());
        }
        candidates.extend(FONT_CANDIDATES.iter().map(PathBuf::from));
        for path in &candidates {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))
    })
    .clone()
    .map_err(FigureError::NoFont)
}

/// Draws `draw` into `<stem>.png` and `<stem>.svg`, each through a temporary file.
fn write_both(
    stem: &Path,
    size: (u32, u32),
    svg: impl Fn(DrawingArea<SVGBackend, Shift>) -> Result<(), String>,
    png: impl Fn(DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
) -> Result<Vec<PathBuf>, FigureError> {
    ensure_font()?;
    if let Some(parent) = stem.parent() {
        std::fs::create_dir_all(parent).map_err(|source| FigureError::Io { path: parent.to_path_buf(), source })?;
    }
    let mut written = Vec::new();
    for ext in ["svg", "png"] {
        let path = stem.with_extension(ext);
        // The image encoder picks the format from the extension: keep it last.
        let tmp = stem.with_extension(format!("tmp.{ext}"));
        let result = if ext == "svg" {
            svg(SVGBackend::new(&tmp, size).into_drawing_area())
        } else {
            png(BitMapBackend::new(&tmp, size).into_drawing_area())
        };
        result.map_err(|message| {
            let _ = std::fs::remove_file(&tmp);
            FigureError::Draw { path: path.clone(), message }
        })?;
        std::fs::rename(&tmp, &path).map_err(|source| FigureError::Io { path: path.clone(), source })?;
        written.push(path);
    }
    Ok(written)
}

/// Runs one figure body on both backends.
macro_rules! both_backends {
    ($stem:expr, $size:expr, |$root:ident| $body:block) => {
        write_both(
            $stem,
            $size,
            |$root: DrawingArea<SVGBackend, Shift>| -> Result<(), String> { $body },
            |$root: DrawingArea<BitMapBackend, Shift>| -> Result<(), String> { $body },
        )
    };
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| (l.min(v), h.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

const SUCCESS_COLOR: RGBColor = RGBColor(31, 119, 180);
const FAILURE_COLOR: RGBColor = RGBColor(214, 39, 40);

/// The files a figure function wrote, and the Pearson r of the successful and of the failed
/// series (`None` for fewer than two points or no spread).
pub type FilesAndCorrelations = (Vec<PathBuf>, Option<f64>, Option<f64>);

/// Q against V per chunk, successful rollouts and failed rollouts in two colours, each series
/// labelled with its Pearson r. Returns the files written and the two coefficients.
pub fn q_against_v(
    stem: &Path,
    success: &[(f64, f64)],
    failure: &[(f64, f64)],
) -> Result<FilesAndCorrelations, FigureError> {
    if success.is_empty() && failure.is_empty() {
        return Err(FigureError::Empty("q_against_v".into()));
    }
    let r = |pts: &[(f64, f64)]| {
        let (q, v): (Vec<f64>, Vec<f64>) = pts.iter().copied().unzip();
        pearson(&v, &q)
    };
    let (r_success, r_failure) = (r(success), r(failure));
    let label = |name: &str, r: Option<f64>| match r {
        Some(r) => format!("{name} (r = {r:.3})"),
        None => format!("{name} (r undefined)"),
    };
    let (ls, lf) = (label("successful rollouts", r_success), label("failed rollouts", r_failure));
    let all = || success.iter().chain(failure);
    let (vx, vy) = (bounds(all().map(|p| p.1)), bounds(all().map(|p| p.0)));
    let files = both_backends!(stem, (720, 560), |root| {
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Q against V per chunk", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(vx.0..vx.1, vy.0..vy.1)
            .map_err(err)?;
        chart.configure_mesh().x_desc("V(z_t)").y_desc("min_j Q_j(z_t, A_t)").draw().map_err(err)?;
        for (points, color, name) in [(success, SUCCESS_COLOR, &ls), (failure, FAILURE_COLOR, &lf)] {
            chart
                .draw_series(points.iter().map(|&(q, v)| Circle::new((v, q), 2, color.mix(0.5).filled())))
                .map_err(err)?
                .label(name.as_str())
                .legend(move |(x, y)| Circle::new((x, y), 4, color.filled()));
        }
        chart.configure_series_labels().border_style(BLACK).background_style(WHITE.mix(0.8)).draw().map_err(err)?;
        root.present().map_err(err)
    })?;
    Ok((files, r_success, r_failure))
}

/// Histograms of Q over the chunks of successful and of failed rollouts, on shared bins.
pub fn q_histograms(stem: &Path, success: &[f64], failure: &[f64], bins: usize) -> Result<Vec<PathBuf>, FigureError> {
    if success.is_empty() && failure.is_empty() {
        return Err(FigureError::Empty("q_histograms".into()));
    }
    let (lo, hi) = bounds(success.iter().chain(failure).copied());
    let bins = bins.max(1);
    let width = (hi - lo) / bins as f64;
    let count = |values: &[f64]| {
        let mut c = vec![0u32; bins];
        for &v in values {
            c[(((v - lo) / width) as usize).min(bins - 1)] += 1;
        }
        c
    };
    let (cs, cf) = (count(success), count(failure));
    let top = cs.iter().chain(&cf).copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    both_backends!(stem, (720, 480), |root| {
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Q on successful vs failed rollouts", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(lo..hi, 0.0..top)
            .map_err(err)?;
        chart.configure_mesh().x_desc("min_j Q_j").y_desc("chunks").draw().map_err(err)?;
        for (counts, color, name) in
            [(&cs, SUCCESS_COLOR, "successful rollouts"), (&cf, FAILURE_COLOR, "failed rollouts")]
        {
            chart
                .draw_series(counts.iter().enumerate().map(|(i, &c)| {
                    let x0 = lo + i as f64 * width;
                    Rectangle::new([(x0, 0.0), (x0 + width, c as f64)], color.mix(0.45).filled())
                }))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
        }
        chart.configure_series_labels().border_style(BLACK).background_style(WHITE.mix(0.8)).draw().map_err(err)?;
        root.present().map_err(err)
    })
}

/// One bar of a success-rate figure.
#[derive(Debug, Clone, PartialEq)]
pub struct RateBar {
    pub label: String,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

/// Success rates (percent) as bars with their 95% interval as error bars.
///
/// Bar `i` is centred on `x = i` of a continuous axis over `[−0.5, n − 0.5]`, so the axis has
/// exactly `n` slots (plotters' segmented integer axis over `0..n` has `n + 1`, which left an
/// empty slot at the right), and the axis's `n` key points are the integers, where the labels go.
/// The grid is the ten-percent lines only, no minor lines.
pub fn success_rates(stem: &Path, title: &str, bars: &[RateBar]) -> Result<Vec<PathBuf>, FigureError> {
    if bars.is_empty() {
        return Err(FigureError::Empty("success_rates".into()));
    }
    let n = bars.len();
    both_backends!(stem, ((160 + 90 * n as u32).max(480), 480), |root| {
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(55)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, 0.0..100.0)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_desc("success rate (%)")
            .y_labels(11)
            .y_max_light_lines(0)
            .y_label_formatter(&|y| format!("{y:.0}"))
            .x_labels(n)
            .x_label_formatter(&|&x| {
                // At most n key points over a width of n: the step is 1, the points the centres.
                let i = x.round();
                let label = (i >= 0.0 && (x - i).abs() < 1e-6).then(|| bars.get(i as usize)).flatten();
                label.map(|b| b.label.clone()).unwrap_or_default()
            })
            .draw()
            .map_err(err)?;
        chart
            .draw_series(bars.iter().enumerate().map(|(i, b)| {
                let x = i as f64;
                Rectangle::new([(x - 0.35, 0.0), (x + 0.35, 100.0 * b.rate)], SUCCESS_COLOR.mix(0.7).filled())
            }))
            .map_err(err)?;
        chart
            .draw_series(bars.iter().enumerate().map(|(i, b)| {
                let x = i as f64;
                ErrorBar::new_vertical(x, 100.0 * b.low, 100.0 * b.rate, 100.0 * b.high, BLACK.stroke_width(2), 12)
            }))
            .map_err(err)?;
        root.present().map_err(err)
    })
}

/// One candidate chunk at a state: the end-effector path it would take (x, y in metres) and
/// the critic's score.
#[derive(Debug, Clone, PartialEq)]
pub struct RankedCandidate {
    pub path: Vec<(f64, f64)>,
    pub q: f64,
}

/// Width of the candidate figure's legend panel, right of the plot.
const RANKING_LEGEND_WIDTH: u32 = 240;
/// Height of one candidate's line in that legend.
const RANKING_ROW: u32 = 20;

/// The critic's ranking of N candidate chunks at one state: each end-effector path coloured by
/// its Q (blue low, red high), the best one drawn thick. Every candidate carries its rank at the
/// end of its path, and the legend beside the plot gives each rank's Q, best first; the figure
/// grows taller when N needs more rows than fit.
pub fn candidate_ranking(stem: &Path, candidates: &[RankedCandidate]) -> Result<Vec<PathBuf>, FigureError> {
    if candidates.iter().all(|c| c.path.is_empty()) {
        return Err(FigureError::Empty("candidate_ranking".into()));
    }
    let points = || candidates.iter().flat_map(|c| c.path.iter());
    let (xb, yb) = (bounds(points().map(|p| p.0)), bounds(points().map(|p| p.1)));
    // Room on the right for the rank labels at the paths' ends.
    let xb = (xb.0, xb.1 + 0.06 * (xb.1 - xb.0));
    let (qlo, qhi) = candidates.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), c| (l.min(c.q), h.max(c.q)));
    let color = move |q: f64| {
        let s = if qhi > qlo { (q - qlo) / (qhi - qlo) } else { 1.0 };
        RGBColor((40.0 + 200.0 * s) as u8, 60, (240.0 - 200.0 * s) as u8)
    };
    // Candidate indices by rank: the highest Q first (rank 1, the one executed).
    let mut ranked: Vec<usize> = (0..candidates.len()).collect();
    ranked.sort_by(|&a, &b| candidates[b].q.total_cmp(&candidates[a].q));
    let best = ranked[0];
    let height = 560.max(90 + RANKING_ROW * candidates.len() as u32);
    let width = 640 + RANKING_LEGEND_WIDTH;
    both_backends!(stem, (width, height), |root| {
        root.fill(&WHITE).map_err(err)?;
        let (plot, legend) = root.split_horizontally(width - RANKING_LEGEND_WIDTH);
        let mut chart = ChartBuilder::on(&plot)
            .caption(format!("{} candidate chunks ranked by the critic", candidates.len()), ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xb.0..xb.1, yb.0..yb.1)
            .map_err(err)?;
        chart.configure_mesh().x_desc("end-effector x (m)").y_desc("end-effector y (m)").draw().map_err(err)?;
        // The lowest Q first, so the best paths are drawn on top.
        for &i in ranked.iter().rev() {
            let c = &candidates[i];
            let width = if i == best { 4 } else { 1 };
            chart.draw_series(LineSeries::new(c.path.iter().copied(), color(c.q).stroke_width(width))).map_err(err)?;
        }
        chart
            .draw_series(ranked.iter().enumerate().filter_map(|(rank, &i)| {
                let end = *candidates[i].path.last()?;
                // Just beyond the path's end, up and to the right of it.
                let font = ("sans-serif", 13).into_font().color(&color(candidates[i].q));
                Some(EmptyElement::at(end) + Text::new(format!("{}", rank + 1), (5, -14), font))
            }))
            .map_err(err)?;
        if let Some(start) = candidates.iter().find_map(|c| c.path.first().copied()) {
            chart.draw_series([Circle::new(start, 5, BLACK.filled())]).map_err(err)?;
        }
        let text = ("sans-serif", 15).into_font();
        legend.draw(&Text::new("rank: min_j Q_j", (10, 40), text.clone())).map_err(err)?;
        for (rank, &i) in ranked.iter().enumerate() {
            let c = &candidates[i];
            let y = 70 + RANKING_ROW as i32 * rank as i32;
            let stroke = if i == best { 4 } else { 2 };
            legend.draw(&PathElement::new([(10, y), (34, y)], color(c.q).stroke_width(stroke))).map_err(err)?;
            let chosen = if i == best { "  (chosen)" } else { "" };
            let line = format!("{:>2}: Q = {:.3}{chosen}", rank + 1, c.q);
            legend.draw(&Text::new(line, (42, y - 8), text.clone())).map_err(err)?;
        }
        root.present().map_err(err)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("pacl-figures-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn assert_figure(files: &[PathBuf]) {
        assert_eq!(files.len(), 2);
        let svg = std::fs::read_to_string(&files[0]).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("</svg>"));
        let png = std::fs::read(&files[1]).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert!(!files[0].with_extension("tmp.svg").exists());
    }

    #[test]
    fn draws_all_figures_with_their_statistics() {
        let dir = tmpdir("all");
        let success: Vec<(f64, f64)> = (0..50).map(|i| (0.5 + 0.01 * i as f64, 0.48 + 0.01 * i as f64)).collect();
        let failure: Vec<(f64, f64)> =
            (0..50).map(|i| (0.1 + 0.004 * i as f64, 0.12 + 0.003 * (i % 7) as f64)).collect();
        let (files, rs, rf) = q_against_v(&dir.join("q_v"), &success, &failure).unwrap();
        assert_figure(&files);
        assert!((rs.unwrap() - 1.0).abs() < 1e-9);
        assert!(rf.unwrap() < 0.9);
        let svg = std::fs::read_to_string(&files[0]).unwrap();
        assert!(svg.contains("r = 1.000"), "the legend carries Pearson's r");

        let qs: Vec<f64> = success.iter().map(|p| p.0).collect();
        let qf: Vec<f64> = failure.iter().map(|p| p.0).collect();
        assert_figure(&q_histograms(&dir.join("hist"), &qs, &qf, 20).unwrap());

        let bars = vec![
            RateBar { label: "dp".into(), rate: 0.6, low: 0.45, high: 0.73 },
            RateBar { label: "pacl".into(), rate: 0.8, low: 0.67, high: 0.89 },
        ];
        assert_figure(&success_rates(&dir.join("rates"), "success", &bars).unwrap());

        let candidates: Vec<RankedCandidate> = (0..6)
            .map(|k| RankedCandidate {
                path: (0..8).map(|t| (0.01 * t as f64, 0.002 * (k as f64 - 3.0) * t as f64)).collect(),
                q: k as f64 / 5.0,
            })
            .collect();
        let files = candidate_ranking(&dir.join("rank"), &candidates).unwrap();
        assert_figure(&files);
        let svg = std::fs::read_to_string(&files[0]).unwrap();
        for (rank, q) in ["1.000", "0.800", "0.600", "0.400", "0.200", "0.000"].iter().enumerate() {
            let line = format!("{:>2}: Q = {q}", rank + 1);
            assert!(svg.contains(&line), "every candidate's Q is in the legend: {line}");
        }
        assert!(svg.contains("Q = 1.000  (chosen)"), "the best is marked");
    }

    #[test]
    fn success_rates_label_every_bar_and_only_bars() {
        let dir = tmpdir("rates");
        for n in [1usize, 3, 8] {
            let bars: Vec<RateBar> = (0..n)
                .map(|i| {
                    let rate = 0.2 + 0.7 * i as f64 / n as f64;
                    RateBar { label: format!("method{i}"), rate, low: rate - 0.1, high: (rate + 0.1).min(1.0) }
                })
                .collect();
            let files = success_rates(&dir.join(format!("rates{n}")), "success", &bars).unwrap();
            assert_figure(&files);
            let svg = std::fs::read_to_string(&files[0]).unwrap();
            for bar in &bars {
                assert_eq!(svg.matches(bar.label.as_str()).count(), 1, "{n} bars: {} once", bar.label);
            }
        }
    }

    #[test]
    fn empty_data_is_an_error_not_a_blank_figure() {
        let dir = tmpdir("empty");
        assert!(matches!(q_against_v(&dir.join("a"), &[], &[]), Err(FigureError::Empty(_))));
        assert!(matches!(success_rates(&dir.join("b"), "t", &[]), Err(FigureError::Empty(_))));
        assert!(!dir.join("a.svg").exists());
    }
}
