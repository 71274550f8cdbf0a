//! End-to-end tests of the `rlatte` binary: every command with a tiny budget
//! (32×32 fast renders, small networks, a few thousand env steps of cartpole
//! at action repeat 8), configuration error messages with file, line and
//! column, resuming an interrupted run from its checkpoint, and `sweep`
//! skipping finished runs. They need MuJoCo (rpath from .cargo/config.toml).

mod common;

use common::tensorboard_scalars;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A small network and cheap rendering: an episode of cartpole is 125 agent steps.
const TINY: &str = r#"// tiny test configuration
(
    env: (render: (width: 32, height: 32, mode: Fast), image_size: 32),
    sac: (
        observation: Pixels((encoder: RLatte((frame_filters: 2, num_filters: 4, num_layers: 1, feature_dim: 8)))),
        hidden_dims: [16, 16],
        batch_size: 8,
    ),
    train: (
        init_steps: 20,
        eval_every_agent_steps: 125,
        eval_episodes: 1,
        checkpoint_every_agent_steps: Some(1),
        replay: (capacity: 2000),
    ),
    log: (update_every: 10),
)
"#;

fn rlatte(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlatte"))
        .args(args)
        .current_dir(dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("the rlatte binary runs")
}

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = rlatte(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.success(),
        "rlatte {args:?} failed:\nstdout: {}\nstderr: {stderr}",
        String::from_utf8_lossy(&out.stdout)
    );
    format!("{}{stderr}", String::from_utf8_lossy(&out.stdout))
}

fn fails(dir: &Path, args: &[&str]) -> String {
    let out = rlatte(dir, args);
    assert!(!out.status.success(), "rlatte {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let tiny = dir.path().join("tiny.ron");
    std::fs::write(&tiny, TINY).unwrap();
    (dir, tiny)
}

fn eval_steps(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("env_step,mean_return,std_return,episodes")
    );
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            assert_eq!(c.len(), 4, "{l}");
            let r: f64 = c[1].parse().unwrap();
            assert!(r.is_finite() && r >= 0.0, "{l}");
            c[0].parse().unwrap()
        })
        .collect()
}

/// (episode index, env step) of every episode row of train.csv.
fn episode_rows(run: &Path) -> Vec<(u64, u64)> {
    let text = std::fs::read_to_string(run.join("train.csv")).unwrap();
    let mut lines = text.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("kind,env_step,episode,episode_return"));
    lines
        .filter(|l| l.starts_with("episode,"))
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[2].parse().unwrap(), c[1].parse().unwrap())
        })
        .collect()
}

fn runs_in(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("config.ron").is_file())
        .collect();
    v.sort();
    v
}

#[test]
fn train_eval_attention_and_plot_end_to_end() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let log = ok(
        d,
        &[
            "train",
            "--config",
            tiny.to_str().unwrap(),
            "--env-steps",
            "2000",
            "--seed",
            "4",
            "--runs-root",
            "runs",
        ],
    );
    assert!(log.contains("eval  env_step"), "{log}");
    let runs = runs_in(&d.join("runs"));
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    let name = run.file_name().unwrap().to_string_lossy().to_string();
    assert!(name.starts_with("cartpole_swingup__rlatte__s4__"), "{name}");
    assert_eq!(
        name.len(),
        "cartpole_swingup__rlatte__s4__".len() + 15,
        "{name}"
    );
    for f in [
        "config.ron",
        "git_commit.txt",
        "eval.csv",
        "train.csv",
        "DONE",
        "checkpoints/latest",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let cfg = std::fs::read_to_string(run.join("config.ron")).unwrap();
    assert!(
        cfg.contains("seed: 4") && cfg.contains("total_env_steps: 2000"),
        "{cfg}"
    );
    assert!(
        cfg.contains("action_repeat: 8") && cfg.contains("eval_every_agent_steps: 125"),
        "{cfg}"
    );
    assert_eq!(eval_steps(run), vec![0, 1000, 2000]);
    assert_eq!(episode_rows(run), vec![(0, 1000), (1, 2000)]);
    let updates = std::fs::read_to_string(run.join("train.csv"))
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("update,"))
        .count();
    // 250 agent steps, updates from step 20: 230 updates, one row every 10.
    assert_eq!(updates, 23);

    let run_s = run.to_str().unwrap();
    let out = ok(
        d,
        &[
            "eval",
            "--run-dir",
            run_s,
            "--episodes",
            "2",
            "--video",
            "ep.gif",
        ],
    );
    assert!(out.contains("over 2 episodes"), "{out}");
    let frames = common::gif_frames(&d.join("ep.gif"));
    assert_eq!(frames.len(), 125);
    assert_eq!(frames[0].buffer().dimensions(), (32, 32));

    ok(
        d,
        &[
            "attention",
            "--run-dir",
            run_s,
            "--out",
            "att",
            "--steps",
            "3",
            "--panel",
            "16",
        ],
    );
    for t in 0..3 {
        let img = image::open(d.join(format!("att/step_{t:03}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (96, 16));
    }
    assert!(!d.join("att/step_003.png").exists());
    let share = std::fs::read_to_string(d.join("att/attention_share.csv")).unwrap();
    let rows: Vec<Vec<f64>> = share
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(share.lines().next(), Some("step,rms_x_f,rms_sigma_x_hat_f"));
    assert_eq!(rows.len(), 3, "{share}");
    // rms values: finite and non-negative; this early in training (σ starts
    // at 0) the attention branch adds no more than x_f holds (the tiny
    // network's ReLUs may all be off: then both are 0)
    assert!(
        rows.iter()
            .all(|r| r[1] >= 0.0 && r[2] >= 0.0 && r[2].is_finite() && r[2] <= r[1] + 1e-6),
        "{share}"
    );

    ok(
        d,
        &[
            "plot",
            "runs",
            "--out",
            "fig/curves.png",
            "--train-metrics",
            "alpha,sigma_abs_mean",
        ],
    );
    let train_svg = std::fs::read_to_string(d.join("fig/curves_train.svg")).unwrap();
    assert!(
        train_svg.contains("alpha") && train_svg.contains("sigma_abs_mean"),
        "one panel per metric"
    );
    let err = fails(d, &["plot", "runs", "--train-metrics", "episode_return"]);
    assert!(err.contains("not an update metric"), "{err}");
    let png = image::open(d.join("fig/curves.png")).unwrap();
    assert!(png.width() > 100 && png.height() > 100);
    let svg = std::fs::read_to_string(d.join("fig/curves.svg")).unwrap();
    assert!(svg.contains("cartpole swingup") && svg.contains("rlatte"));
}

/// A misspelt `RLATTE_CPU_ISA` is refused before any work starts (the
/// kernels alone would ignore it); a valid one lets the command go on to its
/// own errors.
#[test]
fn a_misspelt_cpu_isa_cap_is_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("runs");
    let run = |cap: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_rlatte"))
            .args(["train", "--task", "cartpole_swingup", "--config"])
            .arg(dir.path().join("missing.ron"))
            .arg("--runs-root")
            .arg(&root)
            .current_dir(dir.path())
            .env("RLATTE_CPU_ISA", cap)
            .output()
            .expect("the rlatte binary runs");
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let e = run("avx-2");
    assert!(e.contains("RLATTE_CPU_ISA") && e.contains("avx-2"), "{e}");
    assert!(!root.exists(), "nothing may be written");
    let e = run("avx2");
    assert!(
        !e.contains("RLATTE_CPU_ISA") && e.contains("missing.ron"),
        "{e}"
    );
}

/// `--device` is one flag on every command that builds networks: a
/// misspelt device is a usage error, and CUDA in a build without the `cuda`
/// feature says how to get it, before anything is written.
#[test]
fn the_device_flag_is_parsed_once_and_cuda_needs_its_feature() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("runs");
    let root_s = root.to_str().unwrap();
    let e = fails(
        dir.path(),
        &[
            "train",
            "--task",
            "cartpole_swingup",
            "--device",
            "gpu",
            "--runs-root",
            root_s,
        ],
    );
    assert!(e.contains("use cpu, cuda or cuda:N"), "{e}");
    for cmd in [
        vec!["train", "--task", "cartpole_swingup", "--runs-root", root_s],
        vec!["eval", "--run-dir", root_s],
        vec![
            "sweep",
            "--tasks",
            "cartpole_swingup",
            "--encoders",
            "state",
            "--runs-root",
            root_s,
        ],
    ] {
        let mut args = cmd.clone();
        args.extend(["--device", "cuda:0"]);
        let e = fails(dir.path(), &args);
        if cfg!(feature = "cuda") {
            assert!(!e.contains("built without CUDA"), "{e}");
        } else {
            assert!(
                e.contains("built without CUDA") && e.contains("--features cuda"),
                "{cmd:?}: {e}"
            );
        }
    }
    assert!(
        !root.exists() || runs_in(&root).is_empty(),
        "no run may start"
    );
}

#[test]
fn config_errors_name_the_file_line_and_column() {
    let (dir, _) = setup();
    let d = dir.path();
    let cases = [
        // unknown field
        (
            "unknown.ron",
            "(\n    sac: (\n        batch_sise: 64,\n    ),\n)\n",
            ":3:9",
            "batch_sise",
        ),
        // wrong type
        (
            "type.ron",
            "(\n    train: (seed: \"one\"),\n)\n",
            ":2:19",
            "`train.seed`: Expected integer",
        ),
        // impossible values
        (
            "zero.ron",
            "(\n  sac: (batch_size: 0),\n)\n",
            ":2:9",
            "sac.batch_size",
        ),
        (
            "eval.ron",
            "(train: (\n  eval_every_agent_steps: 0))",
            ":2:3",
            "eval_every_agent_steps",
        ),
        // rules the library configs own, located by the CLI: nested fields
        // of the train and sac sections
        (
            "headroom.ron",
            "(\n  train: (replay: (\n    frame_headroom: 99.0)))",
            ":3:5",
            "`train.replay.frame_headroom` must be in [0, 16]",
        ),
        (
            "lr.ron",
            "(\n sac: (\n  critic_optimizer: (lr: -1.0, beta1: 0.9, beta2: 0.999, eps: 1e-8)))",
            ":3:22",
            "`sac.critic_optimizer.lr` must be finite",
        ),
        // syntax
        (
            "syntax.ron",
            "(\n  train: (seed: 1,\n)\n",
            ":4:1",
            "end of RON",
        ),
    ];
    for (file, text, pos, word) in cases {
        std::fs::write(d.join(file), text).unwrap();
        let err = fails(d, &["config", "--config", file]);
        assert!(err.contains(&format!("{file}{pos}")), "{file}: {err}");
        assert!(err.contains(word), "{file}: {err}");
        // train fails the same way, before creating anything
        let err = fails(d, &["train", "--config", file, "--runs-root", "runs"]);
        assert!(err.contains(&format!("{file}{pos}")), "{file}: {err}");
    }
    assert!(!d.join("runs").exists());
    // a flag that makes an impossible value is named as the flag
    let err = fails(d, &["config", "--env-steps", "0"]);
    assert!(
        err.contains("command line (--env-steps)") && err.contains("total_env_steps"),
        "{err}"
    );
    let err = fails(d, &["config", "--task", "walker_run"]);
    assert!(
        err.contains("walker_walk") && err.contains("cartpole_swingup"),
        "{err}"
    );
    let err = fails(d, &["config", "--variant", "triple"]);
    assert!(err.contains("concat"), "{err}");
    // a good overlay composes with task files and flags
    let out = ok(
        d,
        &[
            "config",
            "--task",
            "cheetah_run",
            "--variant",
            "concat",
            "--aug",
            "crop",
            "--seed",
            "7",
        ],
    );
    assert!(
        out.contains("task: cheetah_run") && out.contains("variant: Concat"),
        "{out}"
    );
    assert!(
        out.contains("lr: 0.0002") && out.contains("Crop(") && out.contains("seed: 7"),
        "{out}"
    );
}

#[test]
fn interrupted_run_resumes_from_its_checkpoint() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let err = fails(
        d,
        &[
            "train",
            "--config",
            tiny.to_str().unwrap(),
            "--env-steps",
            "3000",
            "--run-dir",
            "run",
            "--stop-after-checkpoints",
            "1",
        ],
    );
    assert!(
        err.contains("stopped after a checkpoint at env step 1000"),
        "{err}"
    );
    let run = d.join("run");
    assert!(!run.join("DONE").exists());
    assert_eq!(
        std::fs::read_to_string(run.join("checkpoints/latest")).unwrap(),
        "step-0000000125"
    );
    assert_eq!(eval_steps(&run), vec![0]);
    let log = ok(d, &["train", "--resume", "run"]);
    assert!(log.contains("at env step 1000"), "{log}");
    assert!(run.join("DONE").is_file());
    assert_eq!(eval_steps(&run), vec![0, 1000, 2000, 3000]);
    assert_eq!(episode_rows(&run), vec![(0, 1000), (1, 2000), (2, 3000)]);
    // A finished run only extends with a larger --env-steps; other flags are refused.
    let err = fails(d, &["train", "--resume", "run", "--seed", "3"]);
    assert!(err.contains("only --env-steps"), "{err}");
    let err = fails(d, &["train", "--resume", "run"]);
    assert!(err.contains("already reached 3000 env steps"), "{err}");
    ok(d, &["train", "--resume", "run", "--env-steps", "4000"]);
    assert!(run.join("DONE").is_file());
    assert_eq!(eval_steps(&run), vec![0, 1000, 2000, 3000, 4000]);
    assert_eq!(
        episode_rows(&run),
        vec![(0, 1000), (1, 2000), (2, 3000), (3, 4000)]
    );
    assert!(std::fs::read_to_string(run.join("config.ron"))
        .unwrap()
        .contains("total_env_steps: 4000"));
}

#[test]
fn sweep_skips_finished_runs_and_resumes_unfinished_ones() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let t = tiny.to_str().unwrap();
    // seed 2 is interrupted after its first checkpoint
    fails(
        d,
        &[
            "train",
            "--config",
            t,
            "--encoder",
            "state",
            "--seed",
            "2",
            "--env-steps",
            "2000",
            "--runs-root",
            "runs",
            "--stop-after-checkpoints",
            "1",
        ],
    );
    let sweep = [
        "sweep",
        "--tasks",
        "cartpole_swingup",
        "--encoders",
        "state",
        "--seeds",
        "1,2",
        "--env-steps",
        "2000",
        "--config",
        t,
        "--runs-root",
        "runs",
        "--jobs",
        "2",
    ];
    let log = ok(d, &sweep);
    assert!(log.contains("start  cartpole_swingup__state__s1"), "{log}");
    assert!(log.contains("resume cartpole_swingup__state__s2"), "{log}");
    let runs = runs_in(&d.join("runs"));
    assert_eq!(runs.len(), 2);
    for r in &runs {
        assert!(r.join("DONE").is_file(), "{}", r.display());
        assert_eq!(eval_steps(r), vec![0, 1000, 2000]);
    }
    let log = ok(d, &sweep);
    assert!(log.contains("skip   cartpole_swingup__state__s1"), "{log}");
    assert!(log.contains("skip   cartpole_swingup__state__s2"), "{log}");
    assert_eq!(runs_in(&d.join("runs")), runs);
}

#[test]
fn ablate_runs_the_variant_and_full_model_on_the_same_seeds() {
    let (dir, tiny) = setup();
    let d = dir.path();
    ok(
        d,
        &[
            "ablate",
            "--variant",
            "concat",
            "--seeds",
            "1",
            "--env-steps",
            "1000",
            "--config",
            tiny.to_str().unwrap(),
            "--runs-root",
            "runs",
        ],
    );
    let names: Vec<String> = runs_in(&d.join("runs"))
        .iter()
        .map(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .split("__")
                .take(3)
                .collect::<Vec<_>>()
                .join("__")
        })
        .collect();
    assert_eq!(
        names,
        vec![
            "cartpole_swingup__rlatte-concat__s1",
            "cartpole_swingup__rlatte__s1"
        ]
    );
    for r in runs_in(&d.join("runs")) {
        assert!(r.join("DONE").is_file());
        let cfg = std::fs::read_to_string(r.join("config.ron")).unwrap();
        assert!(
            cfg.contains("num_filters: 4"),
            "the tiny network is kept: {cfg}"
        );
    }
}

#[test]
fn rollout_writes_a_trajectory_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("actions.jsonl"), "[0.5]\n[-0.5]\n[1.0]\n").unwrap();
    ok(
        d,
        &[
            "rollout",
            "--task",
            "cartpole_swingup",
            "--seed",
            "3",
            "--steps",
            "3",
            "--out",
            "t.jsonl",
            "--actions",
            "actions.jsonl",
            "--frames",
            "frames",
            "--size",
            "24",
        ],
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(d.join("t.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    assert_eq!(lines[0]["task"], "cartpole_swingup");
    assert_eq!(lines[0]["seed"], 3);
    assert_eq!(lines[2]["action"][0], -0.5);
    for t in 0..3 {
        let img = image::open(d.join(format!("frames/frame_{t:04}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (24, 24));
    }
    let err = fails(
        d,
        &[
            "rollout",
            "--steps",
            "5",
            "--actions",
            "actions.jsonl",
            "--out",
            "u.jsonl",
        ],
    );
    assert!(err.contains("3 actions given for 5 steps"), "{err}");
}

#[test]
fn params_lists_every_encoder_and_help_works_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = ok(d, &["params"]);
    let count = |name: &str| -> (u64, u64) {
        let l = out
            .lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("{name} missing: {out}"));
        let c: Vec<u64> = l
            .split_whitespace()
            .skip(1)
            .map(|x| x.parse().unwrap())
            .collect();
        (c[0], c[1])
    };
    for v in [
        "pixel",
        "rlatte",
        "rlatte-stack-then-encode",
        "rlatte-hadamard-before",
        "rlatte-hadamard-after",
        "rlatte-add",
    ] {
        count(v);
    }
    // concat's head takes twice the features.
    let (_, head) = count("rlatte");
    let (_, concat_head) = count("rlatte-concat");
    assert_eq!(concat_head - 150, 2 * (head - 150));
    for cmd in [
        "train",
        "eval",
        "ablate",
        "sweep",
        "plot",
        "attention",
        "rollout",
        "params",
        "config",
    ] {
        let out = ok(d, &[cmd, "--help"]);
        assert!(out.contains("Usage: rlatte"), "{cmd}: {out}");
    }
    let err = fails(d, &["eval", "--run-dir", "nowhere"]);
    assert!(err.contains("not a run folder"), "{err}");
}

#[test]
fn pixel_encoder_with_crop_stores_the_render_and_crops_to_the_image_size() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("crop.ron"),
        "(\n    env: (render: (width: 40, height: 40, mode: Fast), image_size: 32),\n    sac: (\n        observation: Pixels((encoder: Pixel((num_filters: 4, num_layers: 2, feature_dim: 8)))),\n        hidden_dims: [16, 16],\n        batch_size: 8,\n    ),\n    train: (init_steps: 20, eval_every_agent_steps: 125, eval_episodes: 1, replay: (capacity: 2000)),\n)\n",
    )
    .unwrap();
    ok(
        d,
        &[
            "train",
            "--config",
            "crop.ron",
            "--encoder",
            "pixel",
            "--aug",
            "crop",
            "--env-steps",
            "1000",
            "--run-dir",
            "run",
        ],
    );
    let cfg = std::fs::read_to_string(d.join("run/config.ron")).unwrap();
    assert!(
        cfg.contains("Pixel((") && cfg.contains("num_filters: 4") && cfg.contains("size: 32"),
        "{cfg}"
    );
    assert_eq!(eval_steps(&d.join("run")), vec![0, 1000]);
    ok(
        d,
        &[
            "eval",
            "--run-dir",
            "run",
            "--episodes",
            "1",
            "--video",
            "v.gif",
        ],
    );
    let frames = common::gif_frames(&d.join("v.gif"));
    // The agent stores (and the video shows) the 40x40 render; it sees 32x32 crops.
    assert_eq!(frames[0].buffer().dimensions(), (40, 40));
    let err = fails(d, &["attention", "--run-dir", "run", "--out", "att"]);
    assert!(err.contains("not an R-LAtte run"), "{err}");
}

/// `(update index)` of every update row of train.csv.
fn update_rows(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("train.csv")).unwrap_or_default();
    text.lines()
        .filter(|l| l.starts_with("update,"))
        .map(|l| l.split(',').nth(6).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn sigterm_checkpoints_and_the_resumed_run_logs_nothing_twice() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let common = [
        "train",
        "--config",
        tiny.to_str().unwrap(),
        "--env-steps",
        "4000",
    ];
    // the uninterrupted reference
    ok(d, &[&common[..], &["--run-dir", "whole"]].concat());
    let mut child = Command::new(env!("CARGO_BIN_EXE_rlatte"))
        .args(common)
        .args(["--run-dir", "cut"])
        .current_dir(d)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let cut = d.join("cut");
    // wait until it is mid-run (past its first updates), then SIGTERM it
    let mut waited = 0;
    while update_rows(&cut).len() < 3 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it could be interrupted"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
        waited += 1;
        assert!(waited < 30_000, "the run never logged its first updates");
    }
    let pid = child.id().to_string();
    let kill = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(75), "{stderr}");
    assert!(
        stderr.contains("checkpoint written at env step"),
        "{stderr}"
    );
    assert!(!cut.join("DONE").exists());
    let latest = std::fs::read_to_string(cut.join("checkpoints/latest")).unwrap();
    let state =
        std::fs::read_to_string(cut.join("checkpoints").join(&latest).join("state.ron")).unwrap();
    assert!(state.contains("kind: Interrupted"), "{state}");
    ok(d, &["train", "--resume", "cut"]);
    assert!(cut.join("DONE").is_file());
    let whole = d.join("whole");
    assert_eq!(eval_steps(&cut), eval_steps(&whole));
    assert_eq!(update_rows(&cut), update_rows(&whole));
    let eps = episode_rows(&cut);
    assert!(
        eps.windows(2).all(|w| w[0].0 < w[1].0 && w[0].1 < w[1].1),
        "episode rows repeat: {eps:?}"
    );
    // the commit the binary was built from, the same in both files
    let commit = std::fs::read_to_string(cut.join("git_commit.txt")).unwrap();
    let commit = commit.trim();
    let hash = commit.strip_suffix("-dirty").unwrap_or(commit);
    assert!(
        commit == "unknown" || (hash.len() == 40 && hash.chars().all(|c| c.is_ascii_hexdigit())),
        "{commit}"
    );
    let machine = std::fs::read_to_string(cut.join("machine.csv")).unwrap();
    assert!(
        machine.lines().skip(1).all(|l| l.ends_with(commit)),
        "{machine}"
    );
    assert_eq!(
        machine.lines().count(),
        3,
        "a header and one row per start: {machine}"
    );
    // TensorBoard: one event file per start; what TensorBoard shows (each
    // later file supersedes the earlier ones from its restart step on) is
    // exactly eval.csv, and the same as the uninterrupted run's steps
    let (files, shown) = tensorboard_scalars(&cut, "eval/mean_return");
    assert_eq!(files, 2);
    let csv = std::fs::read_to_string(cut.join("eval.csv")).unwrap();
    let want: Vec<(i64, f32)> = csv
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[0].parse().unwrap(), c[1].parse::<f64>().unwrap() as f32)
        })
        .collect();
    assert_eq!(shown, want);
    let (files, whole_shown) = tensorboard_scalars(&whole, "eval/mean_return");
    assert_eq!(files, 1);
    let steps = |v: &[(i64, f32)]| v.iter().map(|x| x.0).collect::<Vec<_>>();
    assert_eq!(steps(&shown), steps(&whole_shown));
    let (_, alpha) = tensorboard_scalars(&cut, "train/alpha");
    assert_eq!(alpha.len(), update_rows(&cut).len());
}

#[test]
fn a_run_stopped_by_its_own_signal_stops_its_sweep_with_status_75() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let sweep = [
        "sweep",
        "--tasks",
        "cartpole_swingup",
        "--encoders",
        "rlatte",
        "--seeds",
        "1,2",
        "--env-steps",
        "4000",
        "--config",
        tiny.to_str().unwrap(),
        "--runs-root",
        "runs",
        "--jobs",
        "1",
    ];
    let mut child = Command::new(env!("CARGO_BIN_EXE_rlatte"))
        .args(sweep)
        .current_dir(d)
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // wait until seed 1 is mid-run, then SIGTERM its `train` process (the
    // pid its LOCK names), not the sweep
    let runs = d.join("runs");
    let mut waited = 0;
    let (run, pid) = loop {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the sweep ended before its run could be interrupted"
        );
        let first = if runs.is_dir() {
            runs_in(&runs)
        } else {
            Vec::new()
        };
        let found = first.into_iter().next().and_then(|r| {
            let lock = std::fs::read_to_string(r.join("LOCK")).ok()?;
            let pid = lock.split("pid:").nth(1)?.split(',').next()?.to_string();
            (update_rows(&r).len() >= 3).then_some((r, pid))
        });
        if let Some(f) = found {
            break f;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        waited += 1;
        assert!(waited < 30_000, "seed 1 never logged its first updates");
    };
    assert!(
        run.to_string_lossy().contains("__s1__"),
        "{}",
        run.display()
    );
    let kill = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(75), "{stderr}");
    assert!(stderr.contains("a run was stopped by a signal"), "{stderr}");
    assert!(
        stderr.contains("starting none of the 1 runs left"),
        "{stderr}"
    );
    // seed 2 never started; seed 1 is resumable and the same sweep finishes both
    assert_eq!(runs_in(&runs), vec![run.clone()]);
    assert!(!run.join("DONE").exists());
    let log = ok(d, &sweep);
    assert!(log.contains("resume cartpole_swingup__rlatte__s1"), "{log}");
    assert!(log.contains("start  cartpole_swingup__rlatte__s2"), "{log}");
    let all = runs_in(&runs);
    assert_eq!(all.len(), 2);
    assert!(all.iter().all(|r| r.join("DONE").is_file()));
}

/// The event files of a run (their number) and the `tag` scalars TensorBoard
/// shows from them: a file's `SessionLog.START` at step s drops the earlier
/// files' events from step s on.

#[test]
fn drq_is_a_whole_agent_for_train_and_sweep() {
    let (dir, _) = setup();
    let d = dir.path();
    // a tiny SAC-AE encoder of the same kind, so the drq layer's shifts and copies stay
    let tiny = d.join("tiny_drq.ron");
    std::fs::write(
        &tiny,
        TINY.replace(
            "RLatte((frame_filters: 2, num_filters: 4, num_layers: 1, feature_dim: 8))",
            "Pixel((num_filters: 4, num_layers: 1, feature_dim: 8))",
        ),
    )
    .unwrap();
    let t = tiny.to_str().unwrap();
    let cfg = ok(d, &["config", "--agent", "drq", "--config", t]);
    let flat: String = cfg.split_whitespace().collect();
    assert!(flat.contains("copies:(target:2,critic:2,)"), "{cfg}");
    assert!(flat.contains("augmentation:Shift(pad:4,)"), "{cfg}");
    assert!(flat.contains("tanh:true"), "{cfg}");
    let log = ok(
        d,
        &[
            "sweep",
            "--encoders",
            "drq",
            "--seeds",
            "1",
            "--env-steps",
            "2000",
            "--config",
            t,
            "--runs-root",
            "runs",
        ],
    );
    assert!(log.contains("start  cartpole_swingup__drq__s1"), "{log}");
    let runs = runs_in(&d.join("runs"));
    assert_eq!(runs.len(), 1);
    assert!(runs[0].join("DONE").is_file());
    assert_eq!(eval_steps(&runs[0]), vec![0, 1000, 2000]);
    assert!(
        update_rows(&runs[0]).len() >= 2,
        "the DrQ agent updated and logged"
    );
    // --agent is part of the run's config.ron: a resume may not change it
    let err = fails(
        d,
        &[
            "train",
            "--resume",
            runs[0].to_str().unwrap(),
            "--agent",
            "sac",
        ],
    );
    assert!(err.contains("only --env-steps"), "{err}");
}

#[test]
fn eval_reads_checkpoints_through_the_library_with_its_version_check() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let t = tiny.to_str().unwrap();
    ok(
        d,
        &[
            "train",
            "--config",
            t,
            "--encoder",
            "state",
            "--env-steps",
            "1000",
            "--run-dir",
            "run",
        ],
    );
    ok(d, &["eval", "--run-dir", "run", "--episodes", "1"]);
    let latest = std::fs::read_to_string(d.join("run/checkpoints/latest")).unwrap();
    let state = d
        .join("run/checkpoints")
        .join(latest.trim())
        .join("state.ron");
    let text = std::fs::read_to_string(&state).unwrap();
    assert!(text.contains("format_version: "), "{text}");
    let v = text
        .lines()
        .find(|l| l.contains("format_version"))
        .unwrap()
        .to_string();
    std::fs::write(&state, text.replace(&v, "    format_version: 999,")).unwrap();
    let err = fails(d, &["eval", "--run-dir", "run", "--episodes", "1"]);
    assert!(err.contains("checkpoint format version 999"), "{err}");
}

#[test]
fn variant_is_a_typed_flag_that_beats_config_files() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let concat = d.join("concat.ron");
    std::fs::write(
        &concat,
        "(sac: (observation: Pixels((encoder: RLatte((variant: Concat))))))",
    )
    .unwrap();
    let c = concat.to_str().unwrap();
    let flat = |args: &[&str]| -> String { ok(d, args).split_whitespace().collect() };
    assert!(flat(&["config", "--config", c]).contains("variant:Concat"));
    // the flag overrides the file, and `full` is a real choice
    assert!(flat(&["config", "--config", c, "--variant", "add"]).contains("variant:Add"));
    assert!(flat(&["config", "--config", c, "--variant", "full"]).contains("variant:Full"));
    let err = fails(d, &["config", "--variant", "bogus"]);
    assert!(
        err.contains("unknown variant `bogus`") && err.contains("stack-then-encode"),
        "{err}"
    );
    let err = fails(d, &["sweep", "--encoders", "rlatte-bogus"]);
    assert!(err.contains("unknown variant `bogus`"), "{err}");
    let err = fails(d, &["ablate", "--variant", "full"]);
    assert!(err.contains("not an ablation"), "{err}");
}

#[test]
fn a_slurm_grid_file_runs_cell_by_cell_and_reports_its_state() {
    // the Slurm side is tested against a real Slurm in tests/slurm.rs; here the
    // grid file, one cell run by hand, the status table and the errors
    let (dir, tiny) = setup();
    let d = dir.path();
    let t = tiny.to_str().unwrap();
    let grid = [
        "sweep",
        "--encoders",
        "state,pixel",
        "--seeds",
        "1",
        "--env-steps",
        "1000",
        "--config",
        t,
        "--runs-root",
        "g",
        "--slurm",
        "--cpus-per-task",
        "2",
        "--max-parallel",
        "1",
    ];
    let out = ok(d, &grid);
    assert!(out.contains("(2 cells)") && out.contains("sbatch"), "{out}");
    let script = std::fs::read_to_string(d.join("g/slurm.sh")).unwrap();
    assert!(script.contains("#SBATCH --array=0-1%1"), "{script}");
    assert!(script.contains("#SBATCH --cpus-per-task=2"), "{script}");
    let status = ok(d, &["sweep", "--status", "g"]);
    assert!(
        status.contains("2 cells: 0 done, 0 started, 2 not started, 0 failed"),
        "{status}"
    );
    // writing the same grid again keeps it; another grid there is refused
    assert!(ok(d, &grid).contains("already holds this grid"));
    let err = fails(d, &[&grid[..4], &["1,2"], &grid[5..]].concat());
    assert!(
        err.contains("already holds a grid with other cells"),
        "{err}"
    );
    // cell 0 (state), run here as an array task would run it
    ok(d, &["sweep", "--grid", "g/grid.ron", "--cell", "0"]);
    let status = ok(d, &["sweep", "--status", "g"]);
    assert!(status.contains("done (1000 env steps)"), "{status}");
    assert!(
        status.contains("2 cells: 1 done, 0 started, 1 not started"),
        "{status}"
    );
    let log = ok(d, &["sweep", "--grid", "g/grid.ron", "--cell", "0"]);
    assert!(log.contains("is finished"), "{log}");
    let err = fails(d, &["sweep", "--grid", "g/grid.ron", "--cell", "2"]);
    assert!(
        err.contains("cell 2 is out of range") && err.contains("has 2 cells"),
        "{err}"
    );
    // a failing cell is recorded for --status: its folder is held by a live
    // process on another host
    let pixel = runs_in(&d.join("g")).len();
    assert_eq!(pixel, 1);
    let text = std::fs::read_to_string(d.join("g/grid.ron")).unwrap();
    let run_dir = text
        .split("run_dir: \"")
        .nth(2)
        .and_then(|s| s.split('"').next())
        .unwrap()
        .to_string();
    std::fs::create_dir_all(d.join("g").join(&run_dir)).unwrap();
    std::fs::write(
        d.join("g").join(&run_dir).join("LOCK"),
        r#"(host: "node7", pid: 9, slurm_job: Some("7"), slurm_array_task: None, since_utc: "20261217-000000")"#,
    )
    .unwrap();
    let err = fails(d, &["sweep", "--grid", "g/grid.ron", "--cell", "1"]);
    assert!(
        err.contains("in use by another run (host node7, pid 9, Slurm job 7"),
        "{err}"
    );
    let status = ok(d, &["sweep", "--status", "g"]);
    assert!(
        status.contains("failed: ") && status.contains("node7"),
        "{status}"
    );
    // a grid file from another version, or none at all
    std::fs::write(
        d.join("g/grid.ron"),
        text.replacen("version: 2", "version: 9", 1),
    )
    .unwrap();
    let err = fails(d, &["sweep", "--status", "g"]);
    assert!(err.contains("version 9 grid file"), "{err}");
    let err = fails(d, &["sweep", "--grid", "nowhere/grid.ron", "--cell", "0"]);
    assert!(err.contains("must be on storage"), "{err}");
    // flags that need --slurm, and --jobs with it
    let err = fails(d, &["sweep", "--submit"]);
    assert!(err.contains("--slurm"), "{err}");
    let err = fails(d, &["sweep", "--runs-root", "h", "--slurm", "--jobs", "2"]);
    assert!(err.contains("--max-parallel"), "{err}");
}

#[test]
fn sweep_restarts_an_attempt_that_died_before_its_first_checkpoint_in_place() {
    let (dir, tiny) = setup();
    let d = dir.path();
    let t = tiny.to_str().unwrap();
    let run = d.join("runs/cartpole_swingup__state__s3__20260101-000000");
    let common = [
        "--config",
        t,
        "--encoder",
        "state",
        "--seed",
        "3",
        "--env-steps",
        "1000",
    ];
    ok(
        d,
        &[
            &["train"][..],
            &common,
            &["--run-dir", run.to_str().unwrap()],
        ]
        .concat(),
    );
    // make it an attempt that died before its first checkpoint
    std::fs::remove_dir_all(run.join("checkpoints")).unwrap();
    std::fs::remove_file(run.join("DONE")).unwrap();
    assert_eq!(
        std::fs::read_dir(run.join("tensorboard")).unwrap().count(),
        1
    );
    let log = ok(
        d,
        &[
            "sweep",
            "--encoders",
            "state",
            "--seeds",
            "3",
            "--env-steps",
            "1000",
            "--config",
            t,
            "--runs-root",
            "runs",
        ],
    );
    assert!(log.contains("start  cartpole_swingup__state__s3"), "{log}");
    assert_eq!(
        runs_in(&d.join("runs")),
        vec![run.clone()],
        "the folder is reused"
    );
    assert!(run.join("DONE").is_file());
    assert_eq!(eval_steps(&run), vec![0, 1000]);
    // the dead attempt's records are gone, not appended to
    let machine = std::fs::read_to_string(run.join("machine.csv")).unwrap();
    assert_eq!(machine.lines().count(), 2, "{machine}");
    assert_eq!(
        std::fs::read_dir(run.join("tensorboard")).unwrap().count(),
        1
    );
    assert!(!run.join("LOCK").exists());
}

/// `collect` rolls a trained pixel agent out through the same episode runner
/// as `eval` (its first episode has exactly `eval`'s return from the same
/// seed), stores whole and cut episodes, and `bc` clones the dataset and
/// evaluates the clone in the expert's environment.
#[test]
fn collect_then_bc_run_the_expert_and_the_clone_through_one_episode_runner() {
    let (dir, tiny) = setup();
    let d = dir.path();
    ok(
        d,
        &[
            "train",
            "--config",
            tiny.to_str().unwrap(),
            "--env-steps",
            "1000",
            "--runs-root",
            "runs",
        ],
    );
    let run = runs_in(&d.join("runs")).remove(0);
    let run_s = run.to_str().unwrap();
    let data = d.join("data.bin");
    // one whole episode (125 agent steps) and 25 steps of the next
    ok(
        d,
        &[
            "collect",
            "--run-dir",
            run_s,
            "--transitions",
            "150",
            "--seed",
            "7",
            "--out",
            data.to_str().unwrap(),
        ],
    );
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("data.bin.json")).unwrap()).unwrap();
    assert_eq!(side["transitions"], 150, "{side}");
    assert_eq!(side["complete_episodes"], 1, "{side}");
    let collected = side["returns"][0].as_f64().unwrap();
    let out = ok(
        d,
        &["eval", "--run-dir", run_s, "--episodes", "1", "--seed", "7"],
    );
    assert!(
        out.contains(&format!("return {collected:.2} ± 0.00")),
        "collect's episode returned {collected}, eval said: {out}"
    );

    let bc_out = d.join("bc");
    ok(
        d,
        &[
            "bc",
            "--data",
            data.to_str().unwrap(),
            "--encoder",
            "pixel",
            "--input-size",
            "32",
            "--seeds",
            "1",
            "--epochs",
            "1",
            "--lr",
            "0.001",
            "--batch-size",
            "16",
            "--eval-episodes",
            "1",
            "--out",
            bc_out.to_str().unwrap(),
        ],
    );
    let runs: Vec<PathBuf> = std::fs::read_dir(&bc_out)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("bc.csv").is_file())
        .collect();
    assert_eq!(runs.len(), 1, "one lr, one seed: {runs:?}");
    let csv = std::fs::read_to_string(runs[0].join("bc.csv")).unwrap();
    let last = csv.lines().last().unwrap();
    let env_return: f64 = last
        .rsplit(',')
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|e| panic!("the last epoch has no env_return ({e}): {csv}"));
    assert!(env_return.is_finite() && env_return >= 0.0, "{csv}");
}
