//! The bc folders' loading, aggregation, tables and figure, and their
//! hostile-input (mutation) tests.

use super::*;

const HEADER: &str = "epoch,lr,seed,train_nll,val_nll,val_mse,env_return\n";

/// Write `<dir>/lr<lr>_seed<seed>/bc.csv` with rows (epoch, val_nll, val_mse, env_return).
fn run(dir: &Path, lr: f64, seed: u64, rows: &[(u64, f64, f64, Option<f64>)]) {
    let d = dir.join(format!("lr{lr:e}_seed{seed}"));
    std::fs::create_dir_all(&d).unwrap();
    let mut s = HEADER.to_string();
    for (e, nll, mse, ret) in rows {
        let train = if *e == 0 {
            String::new()
        } else {
            format!("{}", nll + 0.5)
        };
        let ret = ret.map(|r| r.to_string()).unwrap_or_default();
        s.push_str(&format!("{e},{lr},{seed},{train},{nll},{mse},{ret}\n"));
    }
    std::fs::write(d.join(BC_CSV), s).unwrap();
}

fn summary(dir: &Path, best_lr: f64, arch: &str, aug: &str) {
    let v = serde_json::json!({
        "architecture": arch, "augmentation": aug, "best_lr": best_lr, "epochs": 2,
    });
    std::fs::write(dir.join(SUMMARY_JSON), v.to_string()).unwrap();
}

#[test]
fn best_lr_seeds_are_averaged_epoch_by_epoch() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("pixel32-crop");
    run(
        &d,
        3e-4,
        0,
        &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, Some(100.0))],
    );
    run(
        &d,
        3e-4,
        1,
        &[(0, 4.0, 3.0, None), (1, 3.0, 0.5, Some(300.0))],
    );
    // Another lr that must be ignored.
    run(
        &d,
        1e-3,
        0,
        &[(0, 99.0, 99.0, None), (1, 99.0, 99.0, Some(-5.0))],
    );
    summary(&d, 3e-4, "pixel-32", "crop");
    assert!(is_bc_folder(&d));
    let s = load_bc_folder(&d).unwrap();
    assert_eq!(s.label, "pixel-32 + crop");
    assert_eq!(s.lr, 3e-4);
    assert_eq!(s.seeds.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
    let nll = s.curve(BcMetric::ValNll);
    assert_eq!(nll.len(), 2);
    assert_eq!(
        (nll[0].x, nll[0].mean, nll[0].std, nll[0].n),
        (0, 3.0, 1.0, 2)
    );
    assert_eq!((nll[1].x, nll[1].mean, nll[1].std), (1, 2.0, 1.0));
    let mse = s.curve(BcMetric::ValMse);
    assert_eq!((mse[0].mean, mse[0].std), (2.0, 1.0));
    assert_eq!((mse[1].mean, mse[1].std), (0.5, 0.0));
    // env_return is empty at epoch 0: only epoch 1 has a point.
    let ret = s.curve(BcMetric::EnvReturn);
    assert_eq!(ret.len(), 1);
    assert_eq!((ret[0].x, ret[0].mean, ret[0].std), (1, 200.0, 100.0));
    // Training NLL is empty at epoch 0.
    assert_eq!(s.curve(BcMetric::TrainNll)[0].x, 1);
    let f = s.final_value(BcMetric::ValNll).unwrap();
    assert_eq!((f.x, f.mean, f.std, f.n), (1, 2.0, 1.0, 2));
    assert_eq!(s.final_epochs(), (1, 1));
}

#[test]
fn final_values_take_each_seeds_last_logged_epoch() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("rlatte32");
    // Seed 1 stopped one epoch early; seed 0 evaluated the env at epoch 1 only.
    run(
        &d,
        3e-4,
        0,
        &[
            (0, 5.0, 1.0, None),
            (1, 4.0, 0.8, Some(10.0)),
            (2, 2.0, 0.2, None),
        ],
    );
    run(
        &d,
        3e-4,
        1,
        &[(0, 5.0, 1.0, None), (1, 4.0, 0.4, Some(30.0))],
    );
    // No summary.json, one lr: all runs, labelled by the folder name.
    let s = load_bc_folder(&d).unwrap();
    assert_eq!(s.label, "rlatte32");
    assert_eq!(s.final_epochs(), (1, 2));
    let nll = s.final_value(BcMetric::ValNll).unwrap();
    assert_eq!((nll.x, nll.mean, nll.std), (2, 3.0, 1.0));
    let ret = s.final_value(BcMetric::EnvReturn).unwrap();
    assert_eq!((ret.x, ret.mean, ret.std), (1, 20.0, 10.0));
    let md = markdown_table(std::slice::from_ref(&s));
    let lines: Vec<&str> = md.lines().collect();
    assert_eq!(
        lines[0],
        "| architecture | lr | seeds | epochs | final validation NLL | final validation action MSE | final env return |"
    );
    assert_eq!(lines[1], "| --- | --- | --- | --- | --- | --- | --- |");
    assert_eq!(
        lines[2],
        "| rlatte32 | 3e-4 | 2 | 1–2 | 3.000 ± 1.000 | 0.3000 ± 0.1000 | 20.00 ± 10.00 |"
    );
    let csv = csv_table(std::slice::from_ref(&s));
    let rows: Vec<&str> = csv.lines().collect();
    assert!(
        rows[0].starts_with("label,dir,lr,seeds,first_final_epoch,last_final_epoch,train_nll_mean")
    );
    let cells: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(cells[0], "rlatte32");
    assert_eq!(&cells[2..6], &["0.0003", "2", "1", "2"]);
    // val_nll mean, std, epoch come after train_nll's three cells.
    assert_eq!(&cells[9..12], &["3", "1", "2"]);
    assert_eq!(&cells[15..18], &["20", "10", "1"]);
}

#[test]
fn several_lrs_without_summary_and_unknown_best_lr_are_refused() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("b");
    run(&d, 3e-4, 0, &[(0, 1.0, 1.0, None)]);
    run(&d, 1e-3, 0, &[(0, 1.0, 1.0, None)]);
    let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
    assert!(e.contains("several learning rates"), "{e}");
    summary(&d, 3e-3, "rlatte-32", "none");
    let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
    assert!(
        e.contains("best_lr 0.003") && e.contains("no run with it"),
        "{e}"
    );
    std::fs::write(d.join(SUMMARY_JSON), "{not json").unwrap();
    let e = format!("{:#}", load_bc_folder(&d).unwrap_err());
    assert!(e.contains("summary.json:1:2: not valid JSON"), "{e}");
    let empty = t.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(!is_bc_folder(&empty));
    assert!(load_bc_folder(&empty).is_err());
}

#[test]
fn corrupt_rows_name_the_file_and_line() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join(BC_CSV);
    let cases = [
        (
            format!("{HEADER}0,0.0003,0,,1.0,0.5,\n1,0.0003,0,1.2,abc,0.4,\n"),
            ":3:",
            "`abc` is not a number in column `val_nll`",
        ),
        (
            format!("{HEADER}0,0.0003,0,,1.0\n"),
            ":2:",
            "5 cells, expected 7",
        ),
        (
            format!("{HEADER}0,0.0003,0,,1.0,0.5,\n0,0.0003,0,,1.0,0.5,\n"),
            ":3:",
            "epoch 0 appears twice",
        ),
        (
            format!("{HEADER}x,0.0003,0,,1.0,0.5,\n"),
            ":2:",
            "column `epoch`",
        ),
        (
            format!("{HEADER}0,0.0003,0,,1.0,0.5,\n1,0.0003,1,,1.0,0.5,\n"),
            ":3:",
            "differ from the file's first row",
        ),
        ("epoch,lr\n".to_string(), ":1:", "unexpected header"),
        (String::new(), ":1:", "empty file"),
    ];
    for (text, line, what) in cases {
        std::fs::write(&p, &text).unwrap();
        let e = format!("{:#}", read_bc_csv(&p).unwrap_err());
        let want = format!("{}{line}", p.display());
        assert!(e.contains(&want) && e.contains(what), "{text:?}: {e}");
    }
    // Header only: no rows, no error; blank lines are skipped.
    std::fs::write(&p, format!("{HEADER}\n")).unwrap();
    assert!(read_bc_csv(&p).unwrap().is_empty());
}

#[test]
fn colliding_summary_labels_fall_back_to_folder_names() {
    let t = tempfile::tempdir().unwrap();
    let mut studies = Vec::new();
    for name in ["walker-a", "walker-b", "other"] {
        let d = t.path().join(name);
        run(&d, 3e-4, 0, &[(0, 1.0, 1.0, None)]);
        let arch = if name == "other" {
            "pixel-64"
        } else {
            "rlatte-32"
        };
        summary(&d, 3e-4, arch, "none");
        studies.push(load_bc_folder(&d).unwrap());
    }
    dedup_labels(&mut studies);
    let labels: Vec<&str> = studies.iter().map(|s| s.label.as_str()).collect();
    assert_eq!(labels, vec!["walker-a", "walker-b", "pixel-64"]);
}

#[test]
fn figure_and_tables_are_written_and_missing_panels_reported() {
    let t = tempfile::tempdir().unwrap();
    let a = t.path().join("a");
    let b = t.path().join("b");
    run(&a, 3e-4, 0, &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, None)]);
    run(&b, 3e-4, 0, &[(0, 3.0, 2.0, None), (1, 1.5, 0.7, None)]);
    let studies = vec![load_bc_folder(&a).unwrap(), load_bc_folder(&b).unwrap()];
    let f = plot_bc(&studies, &t.path().join("fig/fig4.png")).unwrap();
    // No env evaluations: two panels side by side.
    assert_eq!(f.missing, vec![BcMetric::EnvReturn]);
    let img = image::open(&f.png).unwrap();
    assert_eq!((img.width(), img.height()), (920, 360));
    let svg = std::fs::read_to_string(&f.svg).unwrap();
    assert!(svg.contains("validation NLL") && svg.contains("epoch"));
    let md = std::fs::read_to_string(&f.markdown).unwrap();
    assert_eq!(md.lines().count(), 4);
    assert!(
        md.contains("| a | 3e-4 | 1 | 1 | 1.000 ± 0.000 | 0.5000 ± 0.0000 | – |"),
        "{md}"
    );
    assert_eq!(f.csv, t.path().join("fig/fig4.csv"));
    assert_eq!(std::fs::read_to_string(&f.csv).unwrap().lines().count(), 3);
}

/// Every truncation and 512 random corruptions of a bc.csv and of a
/// summary.json: rows or an error naming the file, never a panic; what
/// reads is loaded as a folder too. Huge and non-finite values in a
/// bc.csv still draw (or are refused); a long file is read in linear time.
#[test]
fn truncated_corrupted_and_hostile_bc_files_are_errors_not_panics() {
    use crate::mutation::mutate;
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("pixel32");
    run(
        &d,
        3e-4,
        0,
        &[
            (0, 2.5, 1.25, Some(10.0)),
            (1, 1.5, 0.75, None),
            (2, 1.25, 0.5, Some(120.5)),
        ],
    );
    run(&d, 3e-4, 1, &[(0, 2.0, 1.0, None), (1, 1.0, 0.5, None)]);
    summary(&d, 3e-4, "pixel32", "crop");
    let csv = d.join("lr3e-4_seed0").join(BC_CSV);
    let good_csv = std::fs::read(&csv).unwrap();
    let c = mutate(&csv, &good_csv, 512, false, |p| {
        read_bc_csv(p)?;
        let _ = load_bc_folder(&d);
        Ok(())
    });
    std::fs::write(&csv, &good_csv).unwrap();
    let json = d.join(SUMMARY_JSON);
    let good_json = std::fs::read(&json).unwrap();
    let j = mutate(&json, &good_json, 512, false, |p| {
        BcSummary::read(p)?;
        let _ = load_bc_folder(&d);
        Ok(())
    });
    std::fs::write(&json, &good_json).unwrap();
    assert!(c.total() > 600 && j.total() > 550, "{c:?} {j:?}");

    for (i, cell) in ["inf", "-inf", "NaN", "1e308", "-1e308", "1e-320"]
        .iter()
        .enumerate()
    {
        let e = t.path().join(format!("hostile{i}"));
        let rows = format!("0,3e-4,0,,{cell},{cell},{cell}\n1,3e-4,0,{cell},1,{cell},{cell}\n");
        std::fs::create_dir_all(e.join("lr3e-4_seed0")).unwrap();
        std::fs::write(
            e.join("lr3e-4_seed0").join(BC_CSV),
            format!("{HEADER}{rows}"),
        )
        .unwrap();
        if let Ok(s) = load_bc_folder(&e) {
            let _ = plot_bc(&[s], &t.path().join(format!("fig{i}.png")));
        }
    }
    // 200,000 rows: quadratic duplicate checks would take minutes
    let mut long = HEADER.to_string();
    for e in 0..200_000u64 {
        long.push_str(&format!("{e},3e-4,0,1,1,1,\n"));
    }
    std::fs::write(&csv, long).unwrap();
    assert_eq!(read_bc_csv(&csv).unwrap().len(), 200_000);
}
