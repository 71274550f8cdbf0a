//! `rlatte plot` on fake `rlatte bc` output folders (Figure 4): the figure
//! and the final-value table are written with the known means and standard
//! deviations, and a corrupt bc.csv fails with its file and line. Fast: no
//! training, no MuJoCo episode.

use std::path::Path;
use std::process::{Command, Output};

const HEADER: &str = "epoch,lr,seed,train_nll,val_nll,val_mse,env_return\n";

fn rlatte(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlatte"))
        .args(args)
        .current_dir(dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("the rlatte binary runs")
}

/// One bc folder as `rlatte bc` writes it: seeds 0 and 1 at the best lr 3e-4
/// (val_nll = base + seed and base + 2 - seed at the last epoch, ...), and a
/// worse lr 1e-3 that the figure must leave out.
fn bc_folder(root: &Path, name: &str, arch: &str, aug: &str, base: f64) {
    let dir = root.join("bc").join(name);
    for (lr, seed, shift) in [(3e-4, 0u64, 0.0), (3e-4, 1, 2.0), (1e-3, 0, 50.0)] {
        let run = dir.join(format!("lr{lr:e}_seed{seed}"));
        std::fs::create_dir_all(&run).unwrap();
        let mut s = HEADER.to_string();
        s.push_str(&format!(
            "0,{lr},{seed},,{},{},\n",
            base + 10.0 + shift,
            1.0 + shift
        ));
        s.push_str(&format!(
            "1,{lr},{seed},{},{},{},{}\n",
            base + 6.0,
            base + shift,
            0.1 + shift / 10.0,
            100.0 * base + 10.0 * shift
        ));
        std::fs::write(run.join("bc.csv"), s).unwrap();
    }
    let summary = serde_json::json!({
        "architecture": arch, "augmentation": aug, "best_lr": 3e-4, "epochs": 1,
    });
    std::fs::write(dir.join("summary.json"), summary.to_string()).unwrap();
}

#[test]
fn figure4_and_table_from_bc_folders() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    bc_folder(root, "rlatte32", "rlatte-32", "none", 1.0);
    bc_folder(root, "pixel32-crop", "pixel-32", "crop", 3.0);
    let out = rlatte(
        root,
        &[
            "plot",
            "bc/rlatte32",
            "bc/pixel32-crop",
            "--out",
            "figs/fig4.png",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let figs = root.join("figs");
    let img = image::open(figs.join("fig4.png")).unwrap();
    // Three panels in a row.
    assert_eq!((img.width(), img.height()), (1380, 360));
    let svg = std::fs::read_to_string(figs.join("fig4.svg")).unwrap();
    for text in [
        "validation NLL",
        "validation action MSE",
        "env return",
        "rlatte-32",
        "pixel-32 + crop",
    ] {
        assert!(svg.contains(text), "svg lacks {text}");
    }
    // Seeds at the last epoch: val_nll base and base + 2 (mean base + 1, std 1);
    // val_mse 0.1 and 0.3 (0.2 ± 0.1); env_return 100 base and 100 base + 20.
    let md = std::fs::read_to_string(figs.join("fig4.md")).unwrap();
    let rows: Vec<&str> = md.lines().collect();
    assert_eq!(rows.len(), 4, "{md}");
    assert_eq!(
        rows[2],
        "| rlatte-32 | 3e-4 | 2 | 1 | 2.000 ± 1.000 | 0.2000 ± 0.1000 | 110.0 ± 10.0 |"
    );
    assert_eq!(
        rows[3],
        "| pixel-32 + crop | 3e-4 | 2 | 1 | 4.000 ± 1.000 | 0.2000 ± 0.1000 | 310.0 ± 10.0 |"
    );
    let csv = std::fs::read_to_string(figs.join("fig4.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3);
    let cells: Vec<&str> = lines[2].split(',').collect();
    assert_eq!(cells[0], "pixel-32 + crop");
    assert_eq!(&cells[2..4], &["0.0003", "2"]);
    let num = |i: usize| cells[i].parse::<f64>().unwrap();
    // val_nll (cells 9..12), val_mse (12..15), env_return (15..18): mean, std, epoch.
    assert_eq!((num(9), num(10), num(11)), (4.0, 1.0, 1.0));
    assert!((num(12) - 0.2).abs() < 1e-12 && (num(13) - 0.1).abs() < 1e-12);
    assert_eq!((num(15), num(16)), (310.0, 10.0));
}

#[test]
fn a_folder_of_bc_folders_defaults_to_figure4_png() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    bc_folder(root, "a", "rlatte-32", "none", 1.0);
    bc_folder(root, "b", "pixel-64", "crop", 2.0);
    let out = rlatte(root, &["plot", "bc"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["figure4.png", "figure4.svg", "figure4.md", "figure4.csv"] {
        assert!(root.join(f).is_file(), "{f} missing");
    }
    let md = std::fs::read_to_string(root.join("figure4.md")).unwrap();
    assert!(
        md.contains("| pixel-64 + crop |") && md.contains("| rlatte-32 |"),
        "{md}"
    );
}

#[test]
fn corrupt_bc_csv_names_the_file_and_line() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    bc_folder(root, "rlatte32", "rlatte-32", "none", 1.0);
    let bad = root.join("bc/rlatte32/lr3e-4_seed1/bc.csv");
    std::fs::write(
        &bad,
        format!("{HEADER}0,0.0003,1,,3.0,1.0,\n1,0.0003,1,2.5,oops,0.3,\n"),
    )
    .unwrap();
    let out = rlatte(root, &["plot", "bc/rlatte32", "--out", "f.png"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("bc/rlatte32/lr3e-4_seed1/bc.csv:3:") && stderr.contains("`oops`"),
        "{stderr}"
    );
    assert!(!root.join("f.png").exists());
    // A bc folder whose summary names an lr it has no run for.
    std::fs::write(bad, HEADER).unwrap();
    std::fs::write(
        root.join("bc/rlatte32/summary.json"),
        r#"{"architecture":"rlatte-32","best_lr":0.003}"#,
    )
    .unwrap();
    let out = rlatte(root, &["plot", "bc/rlatte32"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("best_lr 0.003"), "{stderr}");
}
