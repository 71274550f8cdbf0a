//! Drawing a Figure 4: three panels (validation NLL, validation action MSE,
//! environment return) against the epoch, and the table files beside it.

use super::*;

/// Files written by [`plot_bc`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BcFigure {
    /// The figure as PNG.
    pub png: PathBuf,
    /// The figure as SVG.
    pub svg: PathBuf,
    /// The final-value table as Markdown.
    pub markdown: PathBuf,
    /// The final-value table as CSV.
    pub csv: PathBuf,
    /// Metrics that no study logged (their panel is left out).
    pub missing: Vec<BcMetric>,
}

/// Draw Figure 4 from loaded studies into `<out stem>.{png,svg}` and write
/// the table to `<out stem>.{md,csv}`.
pub fn plot_bc(studies: &[BcStudy], out: &Path) -> Result<BcFigure> {
    if studies.is_empty() {
        bail!("no bc folders to plot");
    }
    let mut panels = Vec::new();
    let mut missing = Vec::new();
    for m in BcMetric::FIGURE {
        // The untrained actor's NLL (epoch 0) is orders of magnitude above
        // the rest and would flatten every curve: the NLL panel starts at
        // epoch 1 (the table and the CSV keep every epoch).
        let first_epoch = if m == BcMetric::ValNll { 1 } else { 0 };
        let lines: Vec<(String, Vec<Point>)> = studies
            .iter()
            .map(|s| {
                let pts = s
                    .curve(m)
                    .into_iter()
                    .filter(|p| p.x >= first_epoch)
                    .collect();
                (s.label.clone(), pts)
            })
            .filter(|(_, p): &(String, Vec<Point>)| !p.is_empty())
            .collect();
        if lines.is_empty() {
            missing.push(m);
            continue;
        }
        panels.push(Panel {
            title: if first_epoch > 0 {
                format!("{} (from epoch {first_epoch})", m.title())
            } else {
                m.title().to_string()
            },
            x_desc: "epoch".into(),
            y_desc: m.title().to_string(),
            legend: m.legend(),
            references: Vec::new(),
            lines,
        });
    }
    let (png, svg) = draw_figure(&panels, out)?;
    let markdown = out.with_extension("md");
    let csv = out.with_extension("csv");
    crate::atomic_file::write(&markdown, markdown_table(studies))?;
    crate::atomic_file::write(&csv, csv_table(studies))?;
    Ok(BcFigure {
        png,
        svg,
        markdown,
        csv,
        missing,
    })
}
