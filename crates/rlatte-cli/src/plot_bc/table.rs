//! The table of a Figure 4: the final values of each study (mean ± std over
//! its seeds) as Markdown and as CSV.

use super::*;

/// `mean ± std` with four significant digits of the mean.
fn pm(p: &Point) -> String {
    if !p.mean.is_finite() {
        return format!("{} ± {}", p.mean, p.std);
    }
    let mag = if p.mean == 0.0 {
        0
    } else {
        p.mean.abs().log10().floor() as i64
    };
    let d = (3 - mag).clamp(0, 8) as usize;
    format!("{:.d$} ± {:.d$}", p.mean, p.std)
}

fn epochs_cell(s: &BcStudy) -> String {
    match s.final_epochs() {
        (lo, hi) if lo == hi => lo.to_string(),
        (lo, hi) => format!("{lo}–{hi}"),
    }
}

/// The final-value table as Markdown: one row per architecture, the Figure 4
/// metrics as `mean ± std` over seeds (population std).
pub fn markdown_table(studies: &[BcStudy]) -> String {
    let mut s = String::from("| architecture | lr | seeds | epochs |");
    for m in BcMetric::FIGURE {
        let _ = write!(s, " final {} |", m.title());
    }
    s.push_str("\n| --- | --- | --- | --- |");
    for _ in BcMetric::FIGURE {
        s.push_str(" --- |");
    }
    s.push('\n');
    for st in studies {
        let _ = write!(
            s,
            "| {} | {:e} | {} | {} |",
            st.label,
            st.lr,
            st.seeds.len(),
            epochs_cell(st)
        );
        for m in BcMetric::FIGURE {
            match st.final_value(m) {
                Some(p) => {
                    let _ = write!(s, " {} |", pm(&p));
                }
                None => s.push_str(" – |"),
            }
        }
        s.push('\n');
    }
    s
}

/// The final-value table as CSV (full precision): `label,dir,lr,seeds,
/// first_final_epoch,last_final_epoch`, then `<metric>_mean,<metric>_std,
/// <metric>_epoch` for every metric (empty where never logged).
pub fn csv_table(studies: &[BcStudy]) -> String {
    let mut s = String::from("label,dir,lr,seeds,first_final_epoch,last_final_epoch");
    for m in BcMetric::ALL {
        let c = m.column();
        let _ = write!(s, ",{c}_mean,{c}_std,{c}_epoch");
    }
    s.push('\n');
    let quote = |t: &str| {
        if t.contains([',', '"', '\n']) {
            format!("\"{}\"", t.replace('"', "\"\""))
        } else {
            t.to_string()
        }
    };
    for st in studies {
        let (lo, hi) = st.final_epochs();
        let _ = write!(
            s,
            "{},{},{},{},{lo},{hi}",
            quote(&st.label),
            quote(&st.dir.display().to_string()),
            st.lr,
            st.seeds.len()
        );
        for m in BcMetric::ALL {
            match st.final_value(m) {
                Some(p) => {
                    let _ = write!(s, ",{},{},{}", p.mean, p.std, p.x);
                }
                None => s.push_str(",,,"),
            }
        }
        s.push('\n');
    }
    s
}
