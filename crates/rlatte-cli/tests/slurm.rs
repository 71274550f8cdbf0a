//! `sweep --slurm` against a real Slurm: a one-node cluster on this machine
//! (scripts/slurm/one_node_cluster.sh installs Debian's slurm-wlm and munge
//! as root, and starts munged, slurmctld and slurmd with their files in a
//! temporary folder), a small grid submitted with `--submit`, a cell stopped
//! with SIGTERM and requeued by hand, a cell warned with SIGUSR1 that requeues
//! itself, a check that every interrupted cell ends with exactly the rows
//! of an uninterrupted one, and a tiny Dreamer cell run to its end. The
//! daemons are stopped by their pids at the end.
//!
//! It needs root (or Slurm and munge installed and root to run the daemons).
//! `RLATTE_NO_SLURM_TEST=1` leaves the cluster out; the test then checks what
//! a machine without Slurm gets: the clear error of `--submit`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const STATE: &str = r#"// a small state-SAC run: a checkpoint every 2000 env steps of cartpole
(
    sac: (hidden_dims: [256, 256], batch_size: 64),
    train: (
        init_steps: 100,
        eval_every_agent_steps: 250,
        eval_episodes: 1,
        checkpoint_every_agent_steps: Some(250),
        replay: (capacity: 10000),
    ),
    log: (update_every: 25),
)
"#;

/// The tiny Dreamer configuration of tests/dreamer.rs.
const TINY_DREAMER: &str = include_str!("common/tiny_dreamer.ron");

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The one-node cluster; stopped (and its jobs cancelled) when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl Cluster {
    fn start() -> Self {
        let dir = tempfile::Builder::new().prefix("slurm").tempdir().unwrap();
        let ports: Vec<String> = (0..2)
            .map(|_| {
                let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
                l.local_addr().unwrap().port().to_string()
            })
            .collect();
        let out = Command::new(repo_root().join("scripts/slurm/one_node_cluster.sh"))
            .arg("start")
            .arg(dir.path())
            .env("SLURM_TEST_PORTS", ports.join(" "))
            .output()
            .expect("scripts/slurm/one_node_cluster.sh runs");
        assert!(
            out.status.success(),
            "the one-node Slurm did not start (it needs root; RLATTE_NO_SLURM_TEST=1 leaves \
             this test out):\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let conf = dir.path().join("slurm.conf");
        Self { dir, conf }
    }

    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn run(&self, program: &str, args: &[&str]) -> String {
        let out = self.cmd(program).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    }

    /// `scontrol show job ID` as `key=value` pairs.
    fn job(&self, id: &str) -> String {
        self.run("scontrol", &["show", "job", id])
    }

    fn wait_until(&self, what: &str, secs: u64, mut f: impl FnMut() -> bool) {
        let t = Instant::now();
        while !f() {
            assert!(
                t.elapsed() < Duration::from_secs(secs),
                "timed out after {secs} s waiting for {what}; slurmctld log:\n{}",
                std::fs::read_to_string(self.dir.path().join("log/slurmctld.log"))
                    .unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Whether the array `job` has no pending or running task left.
    fn array_finished(&self, job: &str) -> bool {
        self.run("squeue", &["-h", "-j", job, "-o", "%i %T"])
            .trim()
            .is_empty()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.cmd("scancel").arg("--user=root").output();
        let _ = Command::new(repo_root().join("scripts/slurm/one_node_cluster.sh"))
            .arg("stop")
            .arg(self.dir.path())
            .output();
    }
}

fn rlatte(cluster: Option<&Cluster>, dir: &Path, args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rlatte"));
    if let Some(cl) = cluster {
        c.env("SLURM_CONF", &cl.conf);
    }
    c.args(args)
        .current_dir(dir)
        .env("RUST_LOG", "info")
        .output()
        .unwrap()
}

fn ok(cluster: &Cluster, dir: &Path, args: &[&str]) -> String {
    let out = rlatte(Some(cluster), dir, args);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "rlatte {args:?} failed:\n{text}");
    text
}

/// The first column of every data row of a CSV file.
fn env_steps(path: &Path, kind: Option<&str>) -> Vec<u64> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "env_step").unwrap();
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|c| kind.is_none_or(|k| c[0] == k))
        .map(|c| c[col].parse().unwrap())
        .collect()
}

/// The run folder of `cell` (its name's prefix) under `root`.
fn run_of(root: &Path, cell: &str) -> PathBuf {
    let mut found: Vec<PathBuf> = std::fs::read_dir(root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&format!("{cell}__"))
        })
        .collect();
    assert_eq!(found.len(), 1, "{cell}: {found:?}");
    found.pop().unwrap()
}

fn submitted_id(text: &str) -> String {
    let rest = text
        .split("submitted job array ")
        .nth(1)
        .unwrap_or_else(|| panic!("no job id in:\n{text}"));
    rest.split(':').next().unwrap().trim().to_string()
}

#[test]
fn a_grid_runs_as_a_slurm_job_array_and_survives_signals_and_requeues() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    std::fs::write(w.join("state.ron"), STATE).unwrap();
    std::fs::write(w.join("dreamer.ron"), TINY_DREAMER).unwrap();
    if std::env::var_os("RLATTE_NO_SLURM_TEST").is_some() {
        // no cluster here: what a user without Slurm gets
        let out = Command::new(env!("CARGO_BIN_EXE_rlatte"))
            .args([
                "sweep",
                "--encoders",
                "state",
                "--seeds",
                "1",
                "--runs-root",
                "g",
            ])
            .args(["--config", "state.ron", "--slurm", "--submit"])
            .current_dir(w)
            .env("PATH", "/nonexistent")
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("no `sbatch` on the PATH"), "{err}");
        assert!(w.join("g/slurm.sh").is_file() && w.join("g/grid.ron").is_file());
        return;
    }
    let cl = Cluster::start();

    // 1. 2 tasks × 2 seeds, submitted and run to the end
    let grid = [
        "sweep",
        "--tasks",
        "cartpole_swingup,reacher_easy",
        "--encoders",
        "state",
        "--seeds",
        "1,2",
        "--env-steps",
        "4000",
        "--config",
        "state.ron",
        "--runs-root",
        "a",
        "--slurm",
        "--submit",
    ];
    let job = submitted_id(&ok(&cl, w, &grid));
    cl.wait_until("the first array", 300, || cl.array_finished(&job));
    let status = ok(&cl, w, &["sweep", "--status", "a"]);
    assert!(status.contains("4 cells: 4 done, 0 started"), "{status}");
    let a = w.join("a");
    for (task, every) in [("cartpole_swingup", 2000), ("reacher_easy", 1000)] {
        for seed in [1, 2] {
            let run = run_of(&a, &format!("{task}__state__s{seed}"));
            let want: Vec<u64> = (0..=4000).step_by(every).collect();
            assert_eq!(
                env_steps(&run.join("eval.csv"), None),
                want,
                "{}",
                run.display()
            );
            assert!(run.join("DONE").is_file() && !run.join("LOCK").exists());
        }
    }
    // the same command again keeps the grid; submitting it again changes nothing
    let evals = std::fs::read_to_string(run_of(&a, "cartpole_swingup__state__s1").join("eval.csv"))
        .unwrap();
    let again = ok(&cl, w, &grid);
    assert!(again.contains("already holds this grid"), "{again}");
    let job = submitted_id(&again);
    cl.wait_until("the resubmitted array", 300, || cl.array_finished(&job));
    let log = std::fs::read_to_string(a.join("logs/cell-0.log")).unwrap();
    assert!(log.contains("is finished"), "{log}");
    assert_eq!(
        std::fs::read_to_string(run_of(&a, "cartpole_swingup__state__s1").join("eval.csv"))
            .unwrap(),
        evals
    );
    // a different grid in the same folder is refused
    let mut other = grid.to_vec();
    other[6] = "1,2,3";
    let out = rlatte(Some(&cl), w, &other);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already holds a grid with other cells"));

    // 2. three seeds of a longer run; seed 1 gets SIGTERM and a requeue by
    //    hand, seed 2 SIGUSR1 (the time-limit warning) and requeues itself,
    //    seed 3 runs through as the reference
    let long = [
        "sweep",
        "--encoders",
        "state",
        "--seeds",
        "1..3",
        "--env-steps",
        "48000",
        "--config",
        "state.ron",
        "--runs-root",
        "b",
        "--slurm",
        "--submit",
        "--max-parallel",
        "2",
    ];
    let job = submitted_id(&ok(&cl, w, &long));
    let b = w.join("b");
    let has_checkpoint = |seed: u32| {
        std::fs::read_dir(&b)
            .into_iter()
            .flatten()
            .flatten()
            .any(|e| {
                let p = e.path();
                p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with(&format!("cartpole_swingup__state__s{seed}__"))
                    && p.join("checkpoints/latest").is_file()
            })
    };
    cl.wait_until("the first checkpoints", 120, || {
        has_checkpoint(1) && has_checkpoint(2)
    });
    let run1 = run_of(&b, "cartpole_swingup__state__s1");
    let run2 = run_of(&b, "cartpole_swingup__state__s2");
    assert!(
        !run1.join("DONE").exists(),
        "seed 1 finished before it could be interrupted"
    );
    assert!(
        !run2.join("DONE").exists(),
        "seed 2 finished before it could be interrupted"
    );
    // a second writer of a running cell's folder is refused
    let out = rlatte(Some(&cl), w, &["train", "--resume", run1.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("in use by another run") && err.contains("Slurm job"),
        "{err}"
    );

    let (t1, t2) = (format!("{job}_0"), format!("{job}_1"));
    cl.run("scancel", &["--batch", "--signal=TERM", &t1]);
    cl.run("scancel", &["--batch", "--signal=USR1", &t2]);
    cl.wait_until("seed 1 to stop", 120, || {
        cl.job(&t1).contains("JobState=FAILED")
    });
    assert!(cl.job(&t1).contains("ExitCode=75:0"), "{}", cl.job(&t1));
    let status = ok(&cl, w, &["sweep", "--status", "b"]);
    assert!(
        status
            .lines()
            .any(|l| l.contains("cartpole_swingup__state__s1")
                && l.contains("started (checkpoint at env step")),
        "{status}"
    );
    assert!(
        !run1.join("LOCK").exists(),
        "the stopped cell left its lock"
    );
    // requeued by hand once the first instance has left the queue
    cl.wait_until("seed 1 to leave the queue", 120, || {
        cl.run("squeue", &["-h", "-j", &t1]).trim().is_empty()
    });
    cl.run("scontrol", &["requeue", &t1]);
    // seed 2 requeued itself; both become eligible after the cluster's
    // cred_expire (10 s here, 120 s by default)
    cl.wait_until("seed 2 to requeue itself", 120, || {
        let j = cl.job(&t2);
        j.contains("Restarts=1") && !j.contains("JobState=FAILED")
    });
    cl.wait_until("the second array", 600, || cl.array_finished(&job));
    let status = ok(&cl, w, &["sweep", "--status", "b"]);
    assert!(
        status.contains("3 cells: 3 done"),
        "{status}\n{}\n{}\nslurmd:\n{}",
        cl.job(&t1),
        std::fs::read_to_string(b.join("logs/cell-0.log")).unwrap_or_default(),
        std::fs::read_to_string(cl.dir.path().join("log/slurmd.log")).unwrap_or_default(),
    );
    for (seed, signal) in [(1, "TERM"), (2, "USR1")] {
        let log = std::fs::read_to_string(b.join(format!("logs/cell-{}.log", seed - 1))).unwrap();
        assert!(
            log.contains("checkpoint written at env step"),
            "{signal}: {log}"
        );
        assert!(log.contains("resuming"), "{signal}: {log}");
        if signal == "USR1" {
            assert!(log.contains("requeueing Slurm job"), "{log}");
            assert!(!log.contains("ERROR"), "{log}");
        }
    }
    let reference = run_of(&b, "cartpole_swingup__state__s3");
    for run in [&run1, &run2] {
        assert!(run.join("DONE").is_file());
        // evaluations and updates: exactly the uninterrupted run's rows
        for (file, kind) in [("eval.csv", None), ("train.csv", Some("update"))] {
            let got = env_steps(&run.join(file), kind);
            let want = env_steps(&reference.join(file), kind);
            assert_eq!(got, want, "{} {file} {kind:?}", run.display());
        }
        // episodes: a resume from a mid-episode checkpoint starts a new
        // episode, so the cut one is never logged: at most one row fewer,
        // none repeated
        let got = env_steps(&run.join("train.csv"), Some("episode"));
        let want = env_steps(&reference.join("train.csv"), Some("episode"));
        assert!(got.windows(2).all(|w| w[0] < w[1]), "{got:?}");
        assert!(
            got.len() + 1 >= want.len() && got.len() <= want.len(),
            "{got:?} vs {want:?}"
        );
        let machine = std::fs::read_to_string(run.join("machine.csv")).unwrap();
        assert_eq!(
            machine.lines().count(),
            3,
            "a start and a resume: {machine}"
        );
    }

    // 3. a Dreamer cell: the same job array script runs a Dreamer run
    let dreamer = [
        "sweep",
        "--encoders",
        "dreamer",
        "--seeds",
        "1",
        "--env-steps",
        "2000",
        "--config",
        "dreamer.ron",
        "--runs-root",
        "d",
        "--slurm",
        "--submit",
    ];
    let job = submitted_id(&ok(&cl, w, &dreamer));
    cl.wait_until("the Dreamer array", 300, || cl.array_finished(&job));
    let d = w.join("d");
    let status = ok(&cl, w, &["sweep", "--status", "d"]);
    assert!(
        status.contains("1 cells: 1 done") && status.contains("done (2000 env steps)"),
        "{status}\n{}",
        std::fs::read_to_string(d.join("logs/cell-0.log")).unwrap_or_default()
    );
    let run = run_of(&d, "cartpole_swingup__dreamer__s1");
    assert_eq!(env_steps(&run.join("eval.csv"), None), [0, 1000, 2000]);
    assert_eq!(
        env_steps(&run.join("dreamer.csv"), None),
        [1000, 1000, 1500, 1500]
    );
    assert!(run.join("DONE").is_file() && !run.join("LOCK").exists());
}
