//! The xtask commands: `setup`, `test` (set-up, then the workspace tests)
//! and everything else (set-up, build `rlatte` in release mode, run it with
//! the arguments unchanged). Child processes are started with the `cargo`
//! named by `$CARGO`.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::time::Instant;

use anyhow::{bail, Context};

use crate::fetch::PipFetcher;
use crate::gl::{Debian, GlOutcome};
use crate::layout::{Layout, DM_CONTROL_VERSION, MUJOCO_VERSION};
use crate::setup::{Outcome, Report, Setup, SetupEnv};

/// The usage text of `cargo xtask --help`.
pub const HELP: &str = "\
cargo xtask: the front door of the rlatte workspace.

Usage: cargo xtask <command> [args...]

Commands:
  setup          Fetch and verify MuJoCo 3.17.0 (.mujoco/lib), the DMC models
                 (.mujoco/dmc/suite) and the headless GL packages. Fast no-op
                 when everything is in place.
  test [args]    setup, then `cargo test --workspace [args]`.
  <other> [args] setup, `cargo build --release -p rlatte-cli`, then
                 `rlatte <other> [args]` with the arguments unchanged, e.g.
                   cargo xtask train            R-LAtte on cartpole swingup
                   cargo xtask train --help     the rlatte command's own options
                 (eval, ablate, sweep, plot, attention, rollout, collect, bc,
                 params, ...: whatever the rlatte binary provides; see
                 `cargo xtask help-rlatte`).
  help-rlatte    setup, build, then `rlatte --help`.

Environment:
  MUJOCO_DYNAMIC_LINK_DIR  your own MuJoCo 3.17.0 lib/ folder (absolute path)
  RLATTE_DMC_MODELS        your own dm_control/suite folder
  RLATTE_SKIP_GL_CHECK=1   do not check/install the headless GL packages
";

/// The workspace root (the folder above xtask/).
pub fn workspace_root() -> PathBuf {
    let manifest_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    manifest_dir.parent().unwrap_or(manifest_dir).to_path_buf()
}

/// Runs set-up with pip, dpkg/apt and this process's environment, and
/// prints what it found.
pub fn setup(root: &Path) -> anyhow::Result<Report> {
    let start = Instant::now();
    let fetcher = PipFetcher::default();
    let setup = Setup {
        layout: Layout::new(root),
        env: SetupEnv::from_process(),
        fetcher: &fetcher,
        system: &Debian,
        python: fetcher.python.clone(),
    };
    let report = setup.run()?;
    let describe = |o: &Outcome| match o {
        Outcome::InPlace => "in place, verified".to_string(),
        Outcome::Installed => "installed and verified".to_string(),
        Outcome::UserProvided(_) => "your own copy, checked".to_string(),
    };
    eprintln!(
        "setup: MuJoCo {MUJOCO_VERSION}: {} ({})",
        describe(&report.mujoco),
        report.mujoco_lib_dir.display()
    );
    eprintln!(
        "setup: DMC models (dm_control {DM_CONTROL_VERSION}): {} ({})",
        describe(&report.models),
        report.models_dir.display()
    );
    let gl = match &report.gl {
        GlOutcome::InPlace => "installed".to_string(),
        GlOutcome::Installed(p) => format!("installed now ({})", p.join(" ")),
        GlOutcome::Unchecked => "not checked (no dpkg)".to_string(),
        GlOutcome::Skipped => "not checked (RLATTE_SKIP_GL_CHECK)".to_string(),
    };
    eprintln!("setup: headless GL packages: {gl}");
    eprintln!("setup: done in {:.2} s", start.elapsed().as_secs_f64());
    Ok(report)
}

/// The `cargo` to run: `$CARGO` (set by cargo for `cargo run`), else
/// `cargo` on PATH.
fn cargo() -> OsString {
    std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into())
}

/// Whether the rpath in `.cargo/config.toml` (`$ORIGIN/../../.mujoco/lib`)
/// can find the library for binaries cargo builds; if not, children get
/// `LD_LIBRARY_PATH`.
fn needs_library_path(report: &Report, root: &Path, target_dir: Option<&Path>) -> bool {
    let user = matches!(report.mujoco, Outcome::UserProvided(_));
    let rustflags_override = std::env::var_os("RUSTFLAGS").is_some_and(|v| !v.is_empty());
    let target_elsewhere = target_dir.is_some_and(|t| t.parent() != Some(root));
    user || rustflags_override || target_elsewhere
}

/// A command with `LD_LIBRARY_PATH` prefixed by `lib_dir` when needed.
fn with_library_path(mut cmd: Command, needed: bool, lib_dir: &Path) -> Command {
    if needed {
        let mut paths = vec![lib_dir.to_path_buf()];
        if let Some(old) = std::env::var_os("LD_LIBRARY_PATH") {
            paths.extend(std::env::split_paths(&old));
        }
        if let Ok(joined) = std::env::join_paths(paths) {
            cmd.env("LD_LIBRARY_PATH", joined);
        }
    }
    cmd
}

/// Runs `cmd`, returning its exit status.
fn status(mut cmd: Command, what: &str) -> anyhow::Result<ExitStatus> {
    cmd.status().with_context(|| format!("cannot start {what}"))
}

/// The exit code to forward for a child's status (128 + signal if killed).
pub fn exit_code(status: ExitStatus) -> i32 {
    if let Some(code) = status.code() {
        return code;
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return 128 + sig;
        }
    }
    1
}

/// `cargo xtask test [args]`: set-up, then `cargo test --workspace [args]`.
pub fn test(root: &Path, args: &[OsString]) -> anyhow::Result<i32> {
    let report = setup(root)?;
    let target = target_directory(root).ok();
    let needed = needs_library_path(&report, root, target.as_deref());
    let mut cmd = Command::new(cargo());
    cmd.current_dir(root)
        .args(["test", "--workspace"])
        .args(args);
    let cmd = with_library_path(cmd, needed, &report.mujoco_lib_dir);
    Ok(exit_code(status(cmd, "cargo test")?))
}

/// `cargo xtask <command> [args]`: set-up, build `rlatte` in release mode,
/// run `rlatte <command> [args]`.
pub fn rlatte(root: &Path, command: &OsString, args: &[OsString]) -> anyhow::Result<i32> {
    let report = setup(root)?;
    let mut build = Command::new(cargo());
    build
        .current_dir(root)
        .args(["build", "--release", "-p", "rlatte-cli", "--bin", "rlatte"]);
    let built = status(build, "cargo build")?;
    if !built.success() {
        bail!("`cargo build --release -p rlatte-cli` failed (see above)");
    }
    let target = target_directory(root)?;
    let binary = target.join("release").join("rlatte");
    if !binary.is_file() {
        bail!("the build finished but {} does not exist", binary.display());
    }
    let needed = needs_library_path(&report, root, Some(&target));
    let mut cmd = Command::new(&binary);
    if command == "help-rlatte" {
        cmd.arg("--help");
    } else {
        cmd.arg(command);
    }
    cmd.args(args);
    let cmd = with_library_path(cmd, needed, &report.mujoco_lib_dir);
    Ok(exit_code(status(cmd, &binary.display().to_string())?))
}

/// The workspace's target directory, from `cargo metadata` (honours
/// `CARGO_TARGET_DIR` and `build.target-dir`).
pub fn target_directory(root: &Path) -> anyhow::Result<PathBuf> {
    let output = Command::new(cargo())
        .current_dir(root)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .output()
        .context("cannot run cargo metadata")?;
    if !output.status.success() {
        bail!(
            "cargo metadata failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let json = String::from_utf8_lossy(&output.stdout);
    json_string_field(&json, "target_directory")
        .map(PathBuf::from)
        .context("cargo metadata printed no target_directory")
}

/// The value of the first `"key":"..."` string field in `json` (enough for
/// cargo metadata's top-level `target_directory`; handles escapes).
pub fn json_string_field(json: &str, key: &str) -> Option<String> {
    let pattern = format!("\"{key}\":\"");
    let start = json.find(&pattern)? + pattern.len();
    let mut out = String::new();
    let mut chars = json[start..].chars();
    while let Some(c) = chars.next() {
        match c {
            '"' => return Some(out),
            '\\' => match chars.next()? {
                'n' => out.push('\n'),
                't' => out.push('\t'),
                'u' => {
                    let hex: String = chars.by_ref().take(4).collect();
                    out.push(char::from_u32(u32::from_str_radix(&hex, 16).ok()?)?);
                }
                other => out.push(other),
            },
            c => out.push(c),
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_field_is_read_with_escapes() {
        let json = r#"{"packages":[],"target_directory":"/a b/\"q\"\\t\u00e9","x":1}"#;
        assert_eq!(
            json_string_field(json, "target_directory").as_deref(),
            Some("/a b/\"q\"\\t\u{e9}")
        );
        assert_eq!(json_string_field(json, "missing"), None);
    }

    #[test]
    fn the_workspace_root_holds_the_workspace_manifest() {
        let root = workspace_root();
        let text = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
        assert!(text.contains("[workspace]"));
    }
}
