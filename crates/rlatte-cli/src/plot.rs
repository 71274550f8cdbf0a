//! Figures: the learning curves (one panel per task, one line per encoder or
//! variant, mean ± standard deviation across seeds, x in env steps, optional
//! dashed reference levels such as published scores), the table of every
//! label's returns at one env step ([`table_at`]), labels pooled or renamed
//! on request ([`relabel`], which also refuses a seed counted twice), and the shared panel
//! drawing that `plot_bc` uses for Figure 4; PNG and SVG.
//!
//! Text in the PNG uses plotters' pure-Rust `ab_glyph` backend with a TrueType
//! font loaded at run time (`RLATTE_FONT`, else DejaVu Sans or Liberation Sans
//! from the usual system folders), so building needs no fontconfig. Without a
//! font the PNG is drawn without text and a warning says how to get one; the
//! SVG always has text (the viewer renders it).

use crate::csv::EvalRow;
use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One run's learning curve, labelled.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Task name (one panel each).
    pub task: String,
    /// Encoder or variant label (one line each).
    pub label: String,
    /// The run's seed (for tables).
    pub seed: u64,
    /// Its evaluations.
    pub rows: Vec<EvalRow>,
}

/// A horizontal reference level (e.g. a published score) drawn dashed.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// Only in this task's panel (`None`: every panel).
    pub task: Option<String>,
    /// Legend text.
    pub label: String,
    /// The level (return).
    pub value: f64,
}

impl std::str::FromStr for Reference {
    type Err = String;

    /// `[TASK:]LABEL=VALUE`, e.g. `cartpole_swingup:DrQ, published (100k)=759`.
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        let (head, value) = s
            .rsplit_once('=')
            .ok_or_else(|| format!("`{s}`: expected [TASK:]LABEL=VALUE"))?;
        let value: f64 = value
            .trim()
            .parse()
            .map_err(|e| format!("`{s}`: the value `{value}` is not a number ({e})"))?;
        if !value.is_finite() {
            return Err(format!("`{s}`: the value must be finite"));
        }
        let (task, label) = match head.split_once(':') {
            Some((t, l)) if !t.is_empty() && !t.contains(' ') => (Some(t.to_string()), l),
            _ => (None, head),
        };
        if label.trim().is_empty() {
            return Err(format!("`{s}`: the label is empty"));
        }
        Ok(Reference {
            task,
            label: label.trim().to_string(),
            value,
        })
    }
}

/// `--relabel FROM=TO`: draw and tabulate the runs labelled FROM as TO, so
/// that runs of two labels (e.g. the bf16 and the fp32 seeds of one agent)
/// make one curve.
#[derive(Debug, Clone, PartialEq)]
pub struct Relabel {
    /// A run label, as in run folder names (`rlatte-bf16`).
    pub from: String,
    /// The label drawn instead.
    pub to: String,
}

impl std::str::FromStr for Relabel {
    type Err = String;

    /// `FROM=TO`, e.g. `rlatte-bf16=R-LAtte`.
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        let (from, to) = s
            .split_once('=')
            .ok_or_else(|| format!("`{s}`: expected FROM=TO"))?;
        let (from, to) = (from.trim(), to.trim());
        if from.is_empty() || to.is_empty() {
            return Err(format!("`{s}`: both labels must be given, FROM=TO"));
        }
        Ok(Relabel {
            from: from.to_string(),
            to: to.to_string(),
        })
    }
}

/// Apply `relabels` to `curves` (read from `dirs`, one each, in order), then
/// check that no task has two runs of one seed under one label, which would
/// count that seed twice. A FROM given twice, a FROM no run has, and such a
/// double seed are errors naming the label or both folders.
pub fn relabel(curves: &mut [Curve], dirs: &[PathBuf], relabels: &[Relabel]) -> Result<()> {
    for (i, r) in relabels.iter().enumerate() {
        if relabels[..i].iter().any(|o| o.from == r.from) {
            bail!("--relabel: `{}` is relabelled twice", r.from);
        }
        if !curves.iter().any(|c| c.label == r.from) {
            let mut have: Vec<&str> = curves.iter().map(|c| c.label.as_str()).collect();
            have.sort_unstable();
            have.dedup();
            bail!(
                "--relabel {}={}: no run is labelled `{}` (the runs' labels: {})",
                r.from,
                r.to,
                r.from,
                have.join(", ")
            );
        }
    }
    for c in curves.iter_mut() {
        if let Some(r) = relabels.iter().find(|r| r.from == c.label) {
            c.label = r.to.clone();
        }
    }
    let mut seen: BTreeMap<(&str, &str, u64), &Path> = BTreeMap::new();
    for (c, d) in curves.iter().zip(dirs) {
        if let Some(first) = seen.insert((&c.task, &c.label, c.seed), d) {
            bail!(
                "{} and {} are both seed {} of `{}` on {}: a seed would count twice; \
                 pass only one of them (or give one another label with --relabel)",
                first.display(),
                d.display(),
                c.seed,
                c.label,
                c.task
            );
        }
    }
    Ok(())
}

/// Mean and standard deviation across seeds at one env step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Env step.
    pub x: u64,
    /// Mean over the seeds that evaluated at this step.
    pub mean: f64,
    /// Population standard deviation over those seeds.
    pub std: f64,
    /// How many seeds evaluated here.
    pub n: usize,
}

/// Mean and population standard deviation of `v` at `x` (`v` not empty).
pub fn point(x: u64, v: &[f64]) -> Point {
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let var = v.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / n as f64;
    Point {
        x,
        mean,
        std: var.sqrt(),
        n,
    }
}

/// Group curves by task, then label, and aggregate seeds step by step.
pub fn aggregate(curves: &[Curve]) -> BTreeMap<String, BTreeMap<String, Vec<Point>>> {
    aggregate_series(curves.iter().map(|c| {
        let xy = c.rows.iter().map(|r| (r.env_step, r.mean_return));
        (c.task.clone(), c.label.clone(), xy.collect())
    }))
}

/// Group `(panel, label, [(x, y)])` series by panel, then label, and
/// aggregate the series of one label (its seeds) x by x.
pub fn aggregate_series(
    series: impl IntoIterator<Item = (String, String, Vec<(u64, f64)>)>,
) -> BTreeMap<String, BTreeMap<String, Vec<Point>>> {
    let mut raw: BTreeMap<String, BTreeMap<String, BTreeMap<u64, Vec<f64>>>> = BTreeMap::new();
    for (panel, label, xy) in series {
        let by_step = raw.entry(panel).or_default().entry(label).or_default();
        for (x, y) in xy {
            by_step.entry(x).or_default().push(y);
        }
    }
    raw.into_iter()
        .map(|(panel, labels)| {
            let labels = labels
                .into_iter()
                .map(|(label, steps)| {
                    let pts = steps.into_iter().map(|(x, v)| point(x, &v)).collect();
                    (label, pts)
                })
                .collect();
            (panel, labels)
        })
        .collect()
}

/// One run's values of one training metric.
#[derive(Debug, Clone)]
pub struct MetricSeries {
    /// Task name (with the metric, one panel).
    pub task: String,
    /// The train.csv column.
    pub metric: String,
    /// Encoder or variant label (one line).
    pub label: String,
    /// `(env step, value)`.
    pub points: Vec<(u64, f64)>,
}

/// One panel per (task, metric) of the training metrics, one line per label:
/// mean ± std over a label's runs. Drawn into `<out stem>.png/.svg`.
pub fn plot_train_metrics(series: Vec<MetricSeries>, out: &Path) -> Result<(PathBuf, PathBuf)> {
    let mut metric_of: BTreeMap<String, String> = BTreeMap::new();
    let keyed = series.into_iter().map(|m| {
        let key = format!("{} · {}", m.task.replace('_', " "), m.metric);
        metric_of.insert(key.clone(), m.metric);
        (key, m.label, m.points)
    });
    let agg = aggregate_series(keyed.collect::<Vec<_>>());
    let panels: Vec<Panel> = agg
        .into_iter()
        .map(|(title, lines)| Panel {
            y_desc: metric_of.get(&title).cloned().unwrap_or_default(),
            title,
            x_desc: "env steps".into(),
            legend: LegendCorner::UpperRight,
            references: Vec::new(),
            lines: lines.into_iter().collect(),
        })
        .collect();
    if panels.is_empty() {
        bail!("no update rows with these metrics in the runs' train.csv files");
    }
    draw_figure(&panels, out)
}

fn font_loaded() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(p) = std::env::var_os("RLATTE_FONT") {
            candidates.push(PathBuf::from(p));
        }
        for p in [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
            "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
            "/System/Library/Fonts/Supplemental/Arial.ttf",
            "/Library/Fonts/Arial.ttf",
        ] {
            candidates.push(PathBuf::from(p));
        }
        for p in candidates {
            if let Ok(bytes) = std::fs::read(&p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    tracing::debug!("plot font: {}", p.display());
                    return true;
                }
            }
        }
        tracing::warn!(
            "no TrueType font found: the PNG is drawn without text (the SVG has it). \
             Install fonts-dejavu-core or set RLATTE_FONT=/path/to/font.ttf"
        );
        false
    })
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Colours of the dashed reference levels (greys and browns, unlike the lines').
const REFERENCE_COLORS: [RGBColor; 4] = [
    RGBColor(90, 90, 90),
    RGBColor(160, 120, 60),
    RGBColor(150, 150, 150),
    RGBColor(100, 60, 30),
];

/// Where a panel's legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegendCorner {
    /// Lower right (rising curves: returns).
    LowerRight,
    /// Upper right (falling curves: losses).
    UpperRight,
}

/// One panel of a figure: its title, axis names and lines (label, points).
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption above the panel.
    pub title: String,
    /// Name of the x axis.
    pub x_desc: String,
    /// Name of the y axis.
    pub y_desc: String,
    /// Where the legend goes.
    pub legend: LegendCorner,
    /// One line per label, in legend order.
    pub lines: Vec<(String, Vec<Point>)>,
    /// Dashed horizontal levels (label, value), after the lines in the legend.
    pub references: Vec<(String, f64)>,
}

/// Decimals for y tick labels so that ticks over `span` stay distinct.
fn y_decimals(span: f64) -> usize {
    if !(span.is_finite() && span > 0.0) {
        return 2;
    }
    // About 10 ticks over the span: one significant digit of span / 10.
    let step = span / 10.0;
    (-step.log10().floor()).clamp(0.0, 6.0) as usize
}

fn draw_panels<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    panels_data: &[Panel],
    text: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing failed: {e:?}");
    root.fill(&WHITE).map_err(err)?;
    let n = panels_data.len();
    let cols = n.clamp(1, 3);
    let rows = n.div_ceil(cols);
    let panels = root.split_evenly((rows, cols));
    // One colour per label across all panels, in order of first appearance.
    let mut labels: Vec<&String> = Vec::new();
    for p in panels_data {
        for (l, _) in &p.lines {
            if !labels.contains(&l) {
                labels.push(l);
            }
        }
    }
    for (area, panel) in panels.iter().zip(panels_data) {
        // Points with a non-finite mean (a diverged run), or whose band
        // overflows, are not drawn.
        let finite = |pts: &[Point]| -> Vec<Point> {
            pts.iter()
                .copied()
                .filter(|p| (p.mean - p.std).is_finite() && (p.mean + p.std).is_finite())
                .collect()
        };
        let lines: Vec<(&String, Vec<Point>)> =
            panel.lines.iter().map(|(l, p)| (l, finite(p))).collect();
        let x_max = lines
            .iter()
            .flat_map(|(_, p)| p)
            .map(|p| p.x)
            .max()
            .unwrap_or(1)
            .max(1) as f64;
        let (mut y_min, mut y_max) = lines
            .iter()
            .flat_map(|(_, p)| p)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.mean - p.std), hi.max(p.mean + p.std))
            });
        for (_, v) in &panel.references {
            (y_min, y_max) = (y_min.min(*v), y_max.max(*v));
        }
        if !y_min.is_finite() {
            (y_min, y_max) = (0.0, 1.0);
        }
        if y_max - y_min < 1e-9 {
            y_max = y_min + 1.0;
        }
        if !(y_max - y_min).is_finite() {
            // huge values of both signs: keep the span and its padding finite
            (y_min, y_max) = (y_min.max(f64::MIN / 4.0), y_max.min(f64::MAX / 4.0));
        }
        let pad = 0.05 * (y_max - y_min);
        let mut b = ChartBuilder::on(area);
        b.margin(12);
        if text {
            b.caption(panel.title.as_str(), ("sans-serif", 20))
                .x_label_area_size(36)
                .y_label_area_size(60);
        }
        let mut chart = b
            .build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))
            .map_err(err)?;
        let x_fmt = |x: &f64| {
            if x_max >= 10_000.0 {
                format!("{:.0}k", x / 1000.0)
            } else {
                format!("{x:.0}")
            }
        };
        let decimals = y_decimals(y_max - y_min);
        let y_fmt = |y: &f64| format!("{y:.decimals$}");
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(panel.x_desc.as_str())
                .y_desc(panel.y_desc.as_str())
                .x_labels(6)
                .x_label_formatter(&x_fmt)
                .y_label_formatter(&y_fmt);
        } else {
            mesh.disable_x_mesh()
                .disable_y_mesh()
                .x_labels(0)
                .y_labels(0);
        }
        mesh.draw().map_err(err)?;
        for (label, pts) in &lines {
            let idx = labels.iter().position(|l| l == label).unwrap_or(0);
            let color = COLORS[idx % COLORS.len()];
            let band: Vec<(f64, f64)> = pts
                .iter()
                .map(|p| (p.x as f64, p.mean + p.std))
                .chain(pts.iter().rev().map(|p| (p.x as f64, p.mean - p.std)))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
                .map_err(err)?;
            let series = chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|p| (p.x as f64, p.mean)),
                    color.stroke_width(2),
                ))
                .map_err(err)?;
            if text {
                series.label(label.as_str()).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2))
                });
            }
        }
        for (i, (label, v)) in panel.references.iter().enumerate() {
            let color = REFERENCE_COLORS[i % REFERENCE_COLORS.len()];
            let series = chart
                .draw_series(DashedLineSeries::new(
                    [(0.0, *v), (x_max, *v)],
                    8,
                    5,
                    color.stroke_width(2),
                ))
                .map_err(err)?;
            if text {
                series.label(label.as_str()).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2))
                });
            }
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .position(match panel.legend {
                    LegendCorner::LowerRight => SeriesLabelPosition::LowerRight,
                    LegendCorner::UpperRight => SeriesLabelPosition::UpperRight,
                })
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Draw panels (up to three per row) into `<out stem>.png` and
/// `<out stem>.svg`; returns both paths.
pub fn draw_figure(panels: &[Panel], out: &Path) -> Result<(PathBuf, PathBuf)> {
    if panels.is_empty() {
        bail!("nothing to plot");
    }
    let cols = panels.len().clamp(1, 3) as u32;
    let rows = panels.len().div_ceil(cols as usize) as u32;
    let size = (460 * cols, 360 * rows);
    let png = out.with_extension("png");
    let svg = out.with_extension("svg");
    if let Some(parent) = png.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    let text = font_loaded();
    // drawn in memory, then written atomically: a figure on disk is always whole
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    draw_panels(
        BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area(),
        panels,
        text,
    )
    .with_context(|| format!("cannot draw {}", png.display()))?;
    let img = image::RgbImage::from_raw(size.0, size.1, rgb)
        .context("the drawn figure has the wrong size")?;
    crate::atomic_file::write_png(&png, &img)?;
    let mut svg_text = String::new();
    draw_panels(
        SVGBackend::with_string(&mut svg_text, size).into_drawing_area(),
        panels,
        true,
    )
    .with_context(|| format!("cannot draw {}", svg.display()))?;
    crate::atomic_file::write(&svg, svg_text)?;
    Ok((png, svg))
}

/// Draw the curves, with the reference levels of their tasks, into
/// `<out stem>.png` and `<out stem>.svg`; returns both paths.
pub fn plot(curves: &[Curve], references: &[Reference], out: &Path) -> Result<(PathBuf, PathBuf)> {
    if curves.is_empty() {
        bail!("no evaluations to plot: the run folders have empty eval.csv files");
    }
    let panels: Vec<Panel> = aggregate(curves)
        .into_iter()
        .map(|(task, lines)| Panel {
            title: task.replace('_', " "),
            x_desc: "env steps".into(),
            y_desc: "return".into(),
            legend: LegendCorner::LowerRight,
            references: references
                .iter()
                .filter(|r| r.task.as_deref().is_none_or(|t| t == task))
                .map(|r| (r.label.clone(), r.value))
                .collect(),
            lines: lines.into_iter().collect(),
        })
        .collect();
    draw_figure(&panels, out)
}

/// A Markdown table of every (task, label) at env step `step`: seeds that
/// evaluated there, mean ± population std over them, each seed's value, and
/// the seeds that have not reached `step` yet (with their last evaluated
/// step); then the reference levels of each task.
pub fn table_at(curves: &[Curve], references: &[Reference], step: u64) -> String {
    let mut by: BTreeMap<(&str, &str), Vec<&Curve>> = BTreeMap::new();
    for c in curves {
        by.entry((c.task.as_str(), c.label.as_str()))
            .or_default()
            .push(c);
    }
    let mut out = format!(
        "| task | agent | seeds at {step} | mean ± std at {step} | per seed | not there yet (last step) |\n| --- | --- | ---: | ---: | --- | --- |\n"
    );
    for ((task, label), mut runs) in by {
        runs.sort_by_key(|c| c.seed);
        let mut vals = Vec::new();
        let mut per_seed = Vec::new();
        let mut short = Vec::new();
        for c in runs {
            match c.rows.iter().find(|r| r.env_step == step) {
                Some(r) => {
                    vals.push(r.mean_return);
                    per_seed.push(format!("s{}: {:.1}", c.seed, r.mean_return));
                }
                None => short.push(format!(
                    "s{} ({})",
                    c.seed,
                    c.rows.iter().map(|r| r.env_step).max().unwrap_or(0)
                )),
            }
        }
        let stat = if vals.is_empty() {
            "–".to_string()
        } else {
            let p = point(step, &vals);
            format!("{:.1} ± {:.1}", p.mean, p.std)
        };
        out.push_str(&format!(
            "| {task} | {label} | {} | {stat} | {} | {} |\n",
            vals.len(),
            per_seed.join(", "),
            short.join(", ")
        ));
    }
    if !references.is_empty() {
        out.push_str("\n| task | reference | value |\n| --- | --- | ---: |\n");
        for r in references {
            out.push_str(&format!(
                "| {} | {} | {} |\n",
                r.task.as_deref().unwrap_or("all"),
                r.label,
                r.value
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(env_step: u64, mean_return: f64) -> EvalRow {
        EvalRow {
            env_step,
            mean_return,
            std_return: 0.0,
            episodes: 1,
        }
    }

    #[test]
    fn seeds_are_averaged_per_step() {
        let curves = vec![
            Curve {
                task: "t".into(),
                label: "rlatte".into(),
                seed: 1,
                rows: vec![row(10, 1.0), row(20, 3.0)],
            },
            Curve {
                task: "t".into(),
                label: "rlatte".into(),
                seed: 1,
                rows: vec![row(10, 3.0), row(20, 3.0)],
            },
        ];
        let agg = aggregate(&curves);
        let pts = &agg["t"]["rlatte"];
        assert_eq!(
            pts[0],
            Point {
                x: 10,
                mean: 2.0,
                std: 1.0,
                n: 2
            }
        );
        assert_eq!(
            pts[1],
            Point {
                x: 20,
                mean: 3.0,
                std: 0.0,
                n: 2
            }
        );
    }

    #[test]
    fn png_and_svg_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let curves = vec![
            Curve {
                task: "a".into(),
                label: "x".into(),
                seed: 1,
                rows: vec![row(0, 1.0), row(5, 2.0)],
            },
            Curve {
                task: "b".into(),
                label: "y".into(),
                seed: 1,
                rows: vec![row(0, 0.0), row(5, 4.0)],
            },
        ];
        let refs = vec!["a:published=7".parse::<Reference>().unwrap()];
        let (png, svg) = plot(&curves, &refs, &dir.path().join("c.png")).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (920, 360));
        let s = std::fs::read_to_string(svg).unwrap();
        assert!(s.contains("<svg") && s.contains("env steps"));
        // the reference is drawn (with its legend entry) in panel `a` only
        assert_eq!(s.matches("published").count(), 1, "{s}");
    }

    #[test]
    fn references_parse_with_and_without_a_task() {
        let r: Reference = "cartpole_swingup:DrQ, published (100k)=759"
            .parse()
            .unwrap();
        assert_eq!(r.task.as_deref(), Some("cartpole_swingup"));
        assert_eq!(r.label, "DrQ, published (100k)");
        assert_eq!(r.value, 759.0);
        let r: Reference = "Dreamer = 326.5".parse().unwrap();
        assert_eq!(
            (r.task, r.label.as_str(), r.value),
            (None, "Dreamer", 326.5)
        );
        for bad in ["no value", "x=abc", "=3", "x=inf", "t:=1"] {
            assert!(bad.parse::<Reference>().is_err(), "{bad}");
        }
    }

    #[test]
    fn the_table_lists_seeds_there_and_seeds_not_there_yet() {
        let c = |seed, rows| Curve {
            task: "t".into(),
            label: "rlatte".into(),
            seed,
            rows,
        };
        let curves = vec![
            c(2, vec![row(0, 1.0), row(100, 30.0)]),
            c(1, vec![row(0, 1.0), row(100, 10.0)]),
            c(3, vec![row(0, 1.0), row(50, 5.0)]),
        ];
        let t = table_at(&curves, &[], 100);
        assert!(
            t.contains("| t | rlatte | 2 | 20.0 ± 10.0 | s1: 10.0, s2: 30.0 | s3 (50) |"),
            "{t}"
        );
    }

    /// Values an eval.csv may hold after a diverged run or a corruption
    /// (non-finite, huge of either sign, denormal, env steps near u64::MAX):
    /// the figure is drawn or refused with an error, never a panic or a hang.
    #[test]
    fn hostile_values_in_eval_rows_still_draw() {
        let dir = tempfile::tempdir().unwrap();
        let values = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e308,
            -1e308,
            f64::MAX,
            f64::MIN,
            1e-320,
        ];
        let mut drawn = 0;
        for (i, &v) in values.iter().enumerate() {
            let rows = vec![
                EvalRow {
                    env_step: 0,
                    mean_return: v,
                    std_return: v.abs(),
                    episodes: 1,
                },
                row(u64::MAX, -v),
                row(u64::MAX / 2, 1.0),
            ];
            let curves = vec![Curve {
                task: "t".into(),
                label: "x".into(),
                seed: 1,
                rows,
            }];
            if plot(&curves, &[], &dir.path().join(format!("h{i}.png"))).is_ok() {
                drawn += 1;
            }
            let _ = table_at(&curves, &[], 0);
        }
        assert_eq!(drawn, values.len());
    }

    #[test]
    fn relabel_pools_labels_and_refuses_a_seed_counted_twice() {
        let curve = |label: &str, seed: u64, y: f64| Curve {
            task: "t".into(),
            label: label.into(),
            seed,
            rows: vec![row(10, y)],
        };
        let dirs: Vec<PathBuf> = ["a", "b", "c", "d"].iter().map(PathBuf::from).collect();
        let pool = |from: &str| Relabel {
            from: from.into(),
            to: "R-LAtte".into(),
        };
        let mut curves = vec![
            curve("rlatte-bf16", 1, 100.0),
            curve("rlatte-bf16", 2, 200.0),
            curve("rlatte", 3, 600.0),
            curve("pixel", 1, 5.0),
        ];
        relabel(&mut curves, &dirs, &[pool("rlatte-bf16"), pool("rlatte")]).unwrap();
        let agg = aggregate(&curves);
        assert_eq!(agg["t"].len(), 2);
        let p = agg["t"]["R-LAtte"][0];
        assert_eq!((p.n, p.mean), (3, 300.0));
        assert_eq!(agg["t"]["pixel"][0].n, 1);
        let table = table_at(&curves, &[], 10);
        assert!(
            table.contains("| t | R-LAtte | 3 | 300.0 ± 216.0 |"),
            "{table}"
        );

        // seed 1 twice under one label: by relabelling, or as given
        let mut twice = vec![curve("rlatte-bf16", 1, 1.0), curve("rlatte", 1, 2.0)];
        let e = relabel(&mut twice, &dirs, &[pool("rlatte-bf16"), pool("rlatte")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("a and b are both seed 1 of `R-LAtte`"), "{e}");
        let mut twice = vec![curve("pixel", 2, 1.0), curve("pixel", 2, 2.0)];
        let e = relabel(&mut twice, &dirs, &[]).unwrap_err().to_string();
        assert!(e.contains("both seed 2 of `pixel`"), "{e}");
        // the same seed on two tasks is two runs, not a double count
        let mut tasks = vec![curve("pixel", 1, 1.0), curve("pixel", 1, 2.0)];
        tasks[1].task = "u".into();
        relabel(&mut tasks, &dirs, &[]).unwrap();

        let mut c = vec![curve("pixel", 1, 1.0)];
        let e = relabel(&mut c, &dirs, &[pool("drq")])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no run is labelled `drq` (the runs' labels: pixel)"),
            "{e}"
        );
        let e = relabel(&mut c, &dirs, &[pool("pixel"), pool("pixel")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("relabelled twice"), "{e}");
        assert_eq!(
            "rlatte-bf16 = R-LAtte".parse::<Relabel>().unwrap(),
            pool("rlatte-bf16")
        );
        for bad in ["rlatte", "=x", "x=", " = "] {
            assert!(bad.parse::<Relabel>().is_err(), "{bad}");
        }
    }
}
