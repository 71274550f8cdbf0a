//! End-to-end tests of `rlatte train --agent dreamer`: a tiny Dreamer on
//! cartpole (64×64 fast renders, small networks, 2,000 env steps at action
//! repeat 2) writes a run folder like SAC's, resumes to a larger budget, is
//! evaluated (with a video) by `rlatte eval`, and refuses flags and values
//! that do not apply, with file, line and column.
//! They need MuJoCo (rpath from .cargo/config.toml).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The tiny Dreamer configuration the CLI tests share.
const TINY: &str = include_str!("common/tiny_dreamer.ron");

fn rlatte(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlatte"))
        .args(args)
        .current_dir(dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("the rlatte binary runs")
}

fn ok(dir: &Path, args: &[&str]) {
    let out = rlatte(dir, args);
    assert!(
        out.status.success(),
        "rlatte {args:?} failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn fails(dir: &Path, args: &[&str]) -> String {
    let out = rlatte(dir, args);
    assert!(!out.status.success(), "rlatte {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn column(run: &Path, file: &str, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(run.join(file)).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(i).unwrap().to_string())
        .collect()
}

#[test]
fn dreamer_trains_in_a_run_folder_and_resumes_to_a_larger_budget() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = dir.path().join("tiny.ron");
    std::fs::write(&tiny, TINY).unwrap();
    let tiny = tiny.to_str().unwrap();
    ok(
        dir.path(),
        &[
            "train",
            "--agent",
            "dreamer",
            "--config",
            tiny,
            "--env-steps",
            "2000",
            "--seed",
            "2",
            "--runs-root",
            "runs",
        ],
    );
    let runs: Vec<PathBuf> = std::fs::read_dir(dir.path().join("runs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    let name = run.file_name().unwrap().to_string_lossy().to_string();
    assert!(
        name.starts_with("cartpole_swingup__dreamer__s2__"),
        "{name}"
    );
    assert_eq!(column(run, "eval.csv", "env_step"), ["0", "1000", "2000"]);
    // Two episodes of 500 agent steps.
    let kinds = column(run, "train.csv", "kind");
    assert_eq!(kinds, ["episode", "episode"]);
    assert_eq!(column(run, "train.csv", "env_step"), ["1000", "2000"]);
    // Training rounds at 1000 and 1500 env steps, two steps each.
    assert_eq!(
        column(run, "dreamer.csv", "env_step"),
        ["1000", "1000", "1500", "1500"]
    );
    for v in column(run, "dreamer.csv", "model_loss") {
        assert!(v.parse::<f32>().unwrap().is_finite(), "{v}");
    }
    assert_eq!(
        std::fs::read_to_string(run.join("checkpoints/latest")).unwrap(),
        "final"
    );
    assert!(run.join("DONE").exists());
    assert!(run.join("tensorboard").is_dir());
    let config = std::fs::read_to_string(run.join("config.ron")).unwrap();
    assert!(
        config.contains("dreamer:") && config.contains("batch_length: 8"),
        "{config}"
    );

    // Extend it: the final checkpoint followed the evaluation at 2000.
    let r = run.to_str().unwrap();
    let e = fails(dir.path(), &["train", "--resume", r, "--seed", "3"]);
    assert!(e.contains("only --env-steps"), "{e}");
    let e = fails(dir.path(), &["train", "--resume", r]);
    assert!(e.contains("already reached 2000"), "{e}");
    ok(dir.path(), &["train", "--resume", r, "--env-steps", "3000"]);
    assert_eq!(
        column(run, "eval.csv", "env_step"),
        ["0", "1000", "2000", "3000"]
    );
    assert_eq!(
        column(run, "train.csv", "env_step"),
        ["1000", "2000", "3000"]
    );
    // TensorBoard shows every evaluation once, the one at 2000 kept across the restart.
    let (files, shown) = common::tensorboard_scalars(run, "eval/mean_return");
    assert_eq!(files, 2);
    let at: Vec<i64> = shown.iter().map(|p| p.0).collect();
    assert_eq!(at, vec![0, 1000, 2000, 3000]);
    let steps: Vec<u64> = column(run, "dreamer.csv", "train_step")
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(steps, (0..8).collect::<Vec<_>>());
    // `plot` reads the Dreamer run like any other.
    let png = dir.path().join("curve.png");
    ok(
        dir.path(),
        &[
            "plot",
            dir.path().join("runs").to_str().unwrap(),
            "--out",
            png.to_str().unwrap(),
        ],
    );
    assert!(std::fs::metadata(&png).unwrap().len() > 0);

    // `eval` acts with the final checkpoint's policy mode and records what
    // it sees: 500 agent steps of 64×64 frames; the same seed gives the same
    // returns, another seed other episodes.
    let eval = |seed: &str, video: &str| {
        let args = [
            "eval",
            "--run-dir",
            r,
            "--episodes",
            "2",
            "--seed",
            seed,
            "--video",
            video,
        ];
        let out = rlatte(dir.path(), &args);
        assert!(
            out.status.success(),
            "rlatte {args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let line = String::from_utf8_lossy(&out.stdout).trim().to_string();
        assert!(
            line.contains("checkpoints/final (env step 3000)") && line.contains("over 2 episodes"),
            "{line}"
        );
        line.split("return ").nth(1).unwrap().to_string()
    };
    let first = eval("7", "a.gif");
    assert_eq!(eval("7", "b.gif"), first);
    assert_ne!(eval("8", "c.gif"), first);
    let frames = common::gif_frames(&dir.path().join("a.gif"));
    assert_eq!(frames.len(), 500);
    assert_eq!(frames[0].buffer().dimensions(), (64, 64));
    assert_eq!(
        std::fs::read(dir.path().join("a.gif")).unwrap(),
        std::fs::read(dir.path().join("b.gif")).unwrap()
    );
    let e = fails(dir.path(), &["attention", "--run-dir", r, "--out", "att"]);
    assert!(e.contains("is a Dreamer run"), "{e}");
    // A config.ron whose task is not the checkpoint's (two actions, not one)
    // is refused before acting.
    let cfg_path = run.join("config.ron");
    let text = std::fs::read_to_string(&cfg_path).unwrap();
    assert!(text.contains("task: cartpole_swingup"), "{text}");
    std::fs::write(
        &cfg_path,
        text.replace("task: cartpole_swingup", "task: reacher_easy"),
    )
    .unwrap();
    let e = fails(dir.path(), &["eval", "--run-dir", r, "--episodes", "1"]);
    assert!(
        e.contains("the checkpoint was trained on `cartpole_swingup`") && e.contains("2 actions"),
        "{e}"
    );
    // Without a checkpoint, `eval` and `train --resume` say what to do.
    std::fs::write(&cfg_path, text).unwrap();
    std::fs::remove_dir_all(run.join("checkpoints")).unwrap();
    let e = fails(dir.path(), &["eval", "--run-dir", r]);
    assert!(
        e.contains("has no checkpoint yet; a Dreamer run has one after"),
        "{e}"
    );
    let e = fails(dir.path(), &["train", "--resume", r]);
    assert!(
        e.contains("has no checkpoint yet; delete the folder"),
        "{e}"
    );
}

#[test]
fn dreamer_refuses_sac_flags_and_locates_bad_values() {
    let dir = tempfile::tempdir().unwrap();
    let e = fails(
        dir.path(),
        &["train", "--agent", "dreamer", "--encoder", "pixel"],
    );
    assert!(e.contains("--agent dreamer has its own networks"), "{e}");
    let bad = dir.path().join("bad.ron");
    std::fs::write(&bad, "(\n    dreamer: (horizon: 1),\n)\n").unwrap();
    let e = fails(
        dir.path(),
        &[
            "train",
            "--agent",
            "dreamer",
            "--config",
            bad.to_str().unwrap(),
        ],
    );
    assert!(
        e.contains("bad.ron:2:") && e.contains("dreamer.horizon"),
        "{e}"
    );
    std::fs::write(&bad, "(env: (render: (width: 84, height: 84)))").unwrap();
    let e = fails(
        dir.path(),
        &[
            "train",
            "--agent",
            "dreamer",
            "--config",
            bad.to_str().unwrap(),
        ],
    );
    assert!(e.contains("bad.ron:1:") && e.contains("env.render"), "{e}");
    // A sweep of Dreamer checks its configuration as `train` does, before
    // anything runs, and refuses SAC's flags and Slurm.
    let e = fails(
        dir.path(),
        &[
            "sweep",
            "--encoders",
            "dreamer",
            "--config",
            bad.to_str().unwrap(),
        ],
    );
    assert!(e.contains("bad.ron:1:") && e.contains("env.render"), "{e}");
    let e = fails(
        dir.path(),
        &["sweep", "--encoders", "dreamer", "--conv-precision", "bf16"],
    );
    assert!(e.contains("--conv-precision and --aug do not apply"), "{e}");
    assert!(!dir.path().join("runs").exists());
}

#[test]
fn a_slurm_grid_holds_dreamer_cells_that_run_resume_and_report_status() {
    // The grid file and one array task's command, run here (no cluster
    // needed: the cell is what each Slurm array task executes).
    let dir = tempfile::tempdir().unwrap();
    let tiny = dir.path().join("tiny.ron");
    std::fs::write(&tiny, TINY).unwrap();
    ok(
        dir.path(),
        &[
            "sweep",
            "--encoders",
            "dreamer",
            "--seeds",
            "3",
            "--env-steps",
            "1000",
            "--config",
            tiny.to_str().unwrap(),
            "--runs-root",
            "g",
            "--slurm",
        ],
    );
    let grid = std::fs::read_to_string(dir.path().join("g/grid.ron")).unwrap();
    assert!(
        grid.contains("cartpole_swingup__dreamer__s3") && grid.contains("Dreamer("),
        "{grid}"
    );
    let out = rlatte(dir.path(), &["sweep", "--status", "g"]);
    let status = String::from_utf8_lossy(&out.stdout);
    assert!(
        status.contains("1 cells: 0 done, 0 started, 1 not started"),
        "{status}"
    );
    ok(
        dir.path(),
        &["sweep", "--grid", "g/grid.ron", "--cell", "0"],
    );
    let out = rlatte(dir.path(), &["sweep", "--status", "g"]);
    let status = String::from_utf8_lossy(&out.stdout);
    assert!(status.contains("done (1000 env steps)"), "{status}");
    let runs: Vec<PathBuf> = std::fs::read_dir(dir.path().join("g"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("config.ron").is_file())
        .collect();
    assert_eq!(runs.len(), 1);
    assert_eq!(column(&runs[0], "eval.csv", "env_step"), ["0", "1000"]);
    // the cell again: finished, left alone
    let out = rlatte(
        dir.path(),
        &["sweep", "--grid", "g/grid.ron", "--cell", "0"],
    );
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("is finished"));
}

#[test]
fn a_sweep_runs_dreamer_seeds_restarts_a_dead_attempt_and_skips_finished_runs() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = dir.path().join("tiny.ron");
    std::fs::write(&tiny, TINY).unwrap();
    // seed 2 died before its first checkpoint: a folder with a config only
    let dead = dir
        .path()
        .join("runs/cartpole_swingup__dreamer__s2__20260101-000000");
    std::fs::create_dir_all(&dead).unwrap();
    std::fs::write(dead.join("config.ron"), "()").unwrap();
    std::fs::write(dead.join("dreamer.csv"), "stale\n").unwrap();
    // `config` prints the resolved Dreamer configuration the sweep will use
    let out = rlatte(
        dir.path(),
        &[
            "config",
            "--agent",
            "dreamer",
            "--config",
            tiny.to_str().unwrap(),
        ],
    );
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(
        printed.contains("dreamer:") && printed.contains("batch_length: 8"),
        "{printed}"
    );
    let sweep = [
        "sweep",
        "--encoders",
        "dreamer",
        "--seeds",
        "1,2",
        "--env-steps",
        "1000",
        "--config",
        tiny.to_str().unwrap(),
        "--runs-root",
        "runs",
    ];
    let out = rlatte(dir.path(), &sweep);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(
        log.contains("start  cartpole_swingup__dreamer__s1"),
        "{log}"
    );
    assert!(
        log.contains("start  cartpole_swingup__dreamer__s2"),
        "{log}"
    );
    let mut runs: Vec<String> = std::fs::read_dir(dir.path().join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("cartpole_swingup__"))
        .collect();
    runs.sort();
    assert_eq!(runs.len(), 2, "{runs:?}");
    assert!(runs[0].starts_with("cartpole_swingup__dreamer__s1__"));
    // the dead attempt's folder was cleared and reused
    assert_eq!(runs[1], "cartpole_swingup__dreamer__s2__20260101-000000");
    for r in &runs {
        let run = dir.path().join("runs").join(r);
        assert!(run.join("DONE").exists(), "{r}");
        assert_eq!(column(&run, "eval.csv", "env_step"), ["0", "1000"], "{r}");
        let config = std::fs::read_to_string(run.join("config.ron")).unwrap();
        assert!(config.contains("batch_length: 8"), "{config}");
    }
    let csv = std::fs::read_to_string(dead.join("dreamer.csv")).unwrap();
    assert!(!csv.contains("stale"), "{csv}");
    // the same sweep again: both finished, nothing runs
    let out = rlatte(dir.path(), &sweep);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(
        log.contains("skip   cartpole_swingup__dreamer__s1"),
        "{log}"
    );
    assert!(
        log.contains("skip   cartpole_swingup__dreamer__s2"),
        "{log}"
    );
}
