//! Set-up with fake wheels: first install, the no-op second run, and the
//! failure paths (corrupt or partial archive, wrong checksum, changed file,
//! wrong version, re-download that differs) keeping the previous good state.
//! Wheels are built here with python3's zipfile, which set-up also uses.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use xtask::error::{Result, SetupError};
use xtask::fetch::Fetcher;
use xtask::gl::{GlOutcome, SystemPackages};
use xtask::hash;
use xtask::layout::{Layout, WheelSpec, REQUIRED_MODELS};
use xtask::manifest::Manifest;
use xtask::setup::{Outcome, Setup, SetupEnv};

const LIB_BYTES: &[u8] = b"\x7fELF pretend libmujoco 3.17.0";

/// Builds a wheel at `out` holding `files` plus a METADATA (`name`,
/// `version`) and a RECORD with the true sha256 of each file, unless
/// `record_override` replaces one file's digest.
fn build_wheel(
    out: &Path,
    name: &str,
    dist: &str,
    version: &str,
    files: &[(String, Vec<u8>)],
    record_override: Option<(&str, &str)>,
) {
    let staging = tempfile::tempdir().unwrap();
    let dist_info = format!("{dist}-{version}.dist-info");
    let mut record = String::new();
    let mut all: Vec<(String, Vec<u8>)> = files.to_vec();
    all.push((
        format!("{dist_info}/METADATA"),
        format!("Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n\nA fake.\n")
            .into_bytes(),
    ));
    for (path, bytes) in &all {
        let mut digest = hash::base64_urlsafe_nopad(&sha2_raw(bytes));
        if let Some((p, d)) = record_override {
            if p == path {
                digest = d.to_string();
            }
        }
        record.push_str(&format!("{path},sha256={digest},{}\n", bytes.len()));
    }
    record.push_str(&format!("{dist_info}/RECORD,,\n"));
    all.push((format!("{dist_info}/RECORD"), record.into_bytes()));
    for (path, bytes) in &all {
        let p = staging.path().join(path);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    let script = "import os,sys,zipfile\n\
        out,src=sys.argv[1],sys.argv[2]\n\
        with zipfile.ZipFile(out,'w',zipfile.ZIP_DEFLATED) as z:\n\
        \x20   for d,_,fs in os.walk(src):\n\
        \x20       for f in sorted(fs):\n\
        \x20           p=os.path.join(d,f); z.write(p, os.path.relpath(p,src))\n";
    let status = Command::new("python3")
        .args(["-c", script])
        .arg(out)
        .arg(staging.path())
        .status()
        .unwrap();
    assert!(status.success());
}

fn sha2_raw(bytes: &[u8]) -> [u8; 32] {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b");
    std::fs::write(&p, bytes).unwrap();
    hash::sha256_file_raw(&p).unwrap()
}

fn model_files(tag: &str) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = REQUIRED_MODELS
        .iter()
        .map(|m| {
            (
                format!("dm_control/suite/{m}"),
                format!("<mujoco model=\"{m}\" tag=\"{tag}\"/>").into_bytes(),
            )
        })
        .collect();
    files.push(("dm_control/suite/acrobot.xml".into(), b"<mujoco/>".to_vec()));
    // Not models: must not be extracted.
    files.push(("dm_control/suite/cartpole.py".into(), b"# python".to_vec()));
    files.push(("dm_control/suite/deep/nested.xml".into(), b"<x/>".to_vec()));
    files
}

/// Good fake wheels for both projects, in their own folder.
struct Wheels {
    _dir: tempfile::TempDir,
    mujoco: PathBuf,
    dmc: PathBuf,
}

fn good_wheels() -> Wheels {
    let dir = tempfile::tempdir().unwrap();
    let mujoco = dir.path().join("mujoco-3.17.0-py3-none-any.whl");
    build_wheel(
        &mujoco,
        "mujoco",
        "mujoco",
        "3.17.0",
        &[
            ("mujoco/libmujoco.so.3.17.0".into(), LIB_BYTES.to_vec()),
            ("mujoco/__init__.py".into(), b"# not extracted".to_vec()),
        ],
        None,
    );
    let dmc = dir.path().join("dm_control-1.0.50-py3-none-any.whl");
    build_wheel(
        &dmc,
        "dm-control",
        "dm_control",
        "1.0.50",
        &model_files("a"),
        None,
    );
    Wheels {
        _dir: dir,
        mujoco,
        dmc,
    }
}

/// Hands out whatever file is configured per project, counting calls.
struct FakeFetcher {
    wheels: RefCell<BTreeMap<&'static str, PathBuf>>,
    calls: Cell<usize>,
}

impl FakeFetcher {
    fn new(w: &Wheels) -> Self {
        let mut wheels = BTreeMap::new();
        wheels.insert("mujoco", w.mujoco.clone());
        wheels.insert("dm-control", w.dmc.clone());
        FakeFetcher {
            wheels: RefCell::new(wheels),
            calls: Cell::new(0),
        }
    }

    fn set(&self, project: &'static str, wheel: PathBuf) {
        self.wheels.borrow_mut().insert(project, wheel);
    }
}

impl Fetcher for FakeFetcher {
    fn fetch(&self, wheel: &WheelSpec, dest: &Path) -> Result<PathBuf> {
        self.calls.set(self.calls.get() + 1);
        let src = self.wheels.borrow()[wheel.project].clone();
        let out = dest.join(src.file_name().unwrap());
        std::fs::copy(&src, &out).unwrap();
        Ok(out)
    }
}

struct AllInstalled;

impl SystemPackages for AllInstalled {
    fn missing(&self, _: &[&str]) -> Option<Vec<String>> {
        Some(vec![])
    }
    fn can_install(&self) -> bool {
        false
    }
    fn install(&self, _: &[String]) -> Result<()> {
        panic!("nothing to install");
    }
}

fn setup<'a>(root: &Path, fetcher: &'a FakeFetcher, env: SetupEnv) -> Setup<'a> {
    Setup {
        layout: Layout::new(root),
        env,
        fetcher,
        system: &AllInstalled,
        python: "python3".into(),
    }
}

/// Every file under `dir` (relative path -> bytes), symlinks as "-> target".
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            let rel = p.strip_prefix(base).unwrap().to_string_lossy().into_owned();
            let ft = e.file_type().unwrap();
            if ft.is_symlink() {
                let t = std::fs::read_link(&p).unwrap();
                out.insert(rel, format!("-> {}", t.display()).into_bytes());
            } else if ft.is_dir() {
                walk(base, &p, out);
            } else {
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn installed_once() -> (tempfile::TempDir, Wheels, FakeFetcher) {
    let root = tempfile::tempdir().unwrap();
    let wheels = good_wheels();
    let fetcher = FakeFetcher::new(&wheels);
    let report = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap();
    assert_eq!(report.mujoco, Outcome::Installed);
    assert_eq!(report.models, Outcome::Installed);
    assert_eq!(fetcher.calls.get(), 2);
    (root, wheels, fetcher)
}

#[test]
fn first_run_installs_the_layout_and_records_checksums() {
    let (root, _w, _f) = installed_once();
    let base = root.path().join(".mujoco");
    let snap = snapshot(&base);
    assert_eq!(snap["lib/libmujoco.so.3.17.0"], LIB_BYTES);
    assert_eq!(snap["lib/libmujoco.so"], b"-> libmujoco.so.3.17.0");
    assert!(snap["dmc/suite/cartpole.xml"].starts_with(b"<mujoco model=\"cartpole.xml\""));
    assert!(snap.contains_key("dmc/suite/common/visual.xml"));
    assert!(snap.contains_key("dmc/suite/acrobot.xml"));
    assert!(!snap.contains_key("dmc/suite/cartpole.py"));
    assert!(!snap.contains_key("dmc/suite/deep/nested.xml"));
    assert!(
        !snap.keys().any(|k| k.contains(".tmp-")),
        "{:?}",
        snap.keys()
    );
    let manifest = Manifest::load(&base.join("manifest")).unwrap();
    let mj = &manifest.components["mujoco"];
    assert_eq!(mj.version, "3.17.0");
    assert_eq!(mj.wheel, "mujoco-3.17.0-py3-none-any.whl");
    assert_eq!(
        mj.files["lib/libmujoco.so.3.17.0"],
        hash::sha256_hex(LIB_BYTES)
    );
    let dmc = &manifest.components["dm-control"];
    assert_eq!(dmc.version, "1.0.50");
    assert_eq!(dmc.files.len(), REQUIRED_MODELS.len() + 1);
}

#[test]
fn second_run_is_a_no_op_that_does_not_fetch_or_write() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    let before = snapshot(&base);
    let mtime = |p: &str| std::fs::metadata(base.join(p)).unwrap().modified().unwrap();
    let (m1, l1) = (mtime("manifest"), mtime("lib/libmujoco.so.3.17.0"));
    let report = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap();
    assert_eq!(report.mujoco, Outcome::InPlace);
    assert_eq!(report.models, Outcome::InPlace);
    assert_eq!(report.gl, GlOutcome::InPlace);
    assert_eq!(fetcher.calls.get(), 2, "the second run must not fetch");
    assert_eq!(snapshot(&base), before);
    assert_eq!(
        (mtime("manifest"), mtime("lib/libmujoco.so.3.17.0")),
        (m1, l1)
    );
}

#[test]
fn corrupt_archive_is_a_clear_error_and_keeps_the_previous_state() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    // A model went missing, so set-up must fetch the models wheel again; the
    // download is garbage.
    std::fs::remove_file(base.join("dmc/suite/walker.xml")).unwrap();
    let before = snapshot(&base);
    let junk_dir = tempfile::tempdir().unwrap();
    let junk = junk_dir.path().join("dm_control-1.0.50-py3-none-any.whl");
    std::fs::write(&junk, b"this is not a zip archive at all").unwrap();
    fetcher.set("dm-control", junk);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::CorruptArchive { .. }), "{err:?}");
    let text = err.to_string();
    assert!(text.contains("corrupt or partial"), "{text}");
    assert!(text.contains("What to do"), "{text}");
    assert_eq!(fetcher.calls.get(), 3);
    assert_eq!(
        snapshot(&base),
        before,
        "the previous state must be kept exactly"
    );
}

#[test]
fn partial_download_is_reported_as_corrupt_not_as_a_changed_wheel() {
    let (root, w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    std::fs::remove_file(base.join("lib/libmujoco.so.3.17.0")).unwrap();
    let before = snapshot(&base);
    let bytes = std::fs::read(&w.mujoco).unwrap();
    let cut_dir = tempfile::tempdir().unwrap();
    let cut = cut_dir.path().join("mujoco-3.17.0-py3-none-any.whl");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    fetcher.set("mujoco", cut);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::CorruptArchive { .. }), "{err:?}");
    assert_eq!(snapshot(&base), before);
}

#[test]
fn corrupt_archive_on_a_hand_made_layout_leaves_it_untouched() {
    let root = tempfile::tempdir().unwrap();
    let base = root.path().join(".mujoco");
    std::fs::create_dir_all(base.join("lib")).unwrap();
    std::fs::write(base.join("lib/libmujoco.so.3.17.0"), b"hand made").unwrap();
    let before = snapshot(&base);
    let wheels = good_wheels();
    let fetcher = FakeFetcher::new(&wheels);
    let junk_dir = tempfile::tempdir().unwrap();
    let junk = junk_dir.path().join("mujoco-3.17.0-py3-none-any.whl");
    std::fs::write(&junk, b"PK\x03\x04 truncated").unwrap();
    fetcher.set("mujoco", junk);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::CorruptArchive { .. }), "{err:?}");
    assert_eq!(snapshot(&base), before);
}

#[test]
fn wrong_checksum_in_the_manifest_is_a_clear_error_and_nothing_is_touched() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    let manifest = base.join("manifest");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let real = hash::sha256_hex(LIB_BYTES);
    std::fs::write(&manifest, text.replace(&real, &"0".repeat(64))).unwrap();
    let before = snapshot(&base);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    match &err {
        SetupError::Checksum {
            path,
            expected,
            actual,
            ..
        } => {
            assert!(path.ends_with("lib/libmujoco.so.3.17.0"));
            assert_eq!(expected, &"0".repeat(64));
            assert_eq!(actual, &real);
        }
        other => panic!("expected a checksum error, got {other:?}"),
    }
    assert!(err.to_string().contains("wrong checksum"), "{err}");
    assert_eq!(fetcher.calls.get(), 2, "a checksum error must not fetch");
    assert_eq!(snapshot(&base), before);
}

#[test]
fn a_changed_model_file_is_a_checksum_error() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    std::fs::write(base.join("dmc/suite/common/skybox.xml"), b"edited").unwrap();
    let before = snapshot(&base);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(
        matches!(err, SetupError::Checksum { ref path, .. } if path.ends_with("common/skybox.xml")),
        "{err:?}"
    );
    assert_eq!(snapshot(&base), before);
}

#[test]
fn a_missing_file_is_restored_from_the_same_wheel() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    let before = snapshot(&base);
    std::fs::remove_file(base.join("lib/libmujoco.so.3.17.0")).unwrap();
    std::fs::remove_file(base.join("lib/libmujoco.so")).unwrap();
    let report = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap();
    assert_eq!(report.mujoco, Outcome::Installed);
    assert_eq!(report.models, Outcome::InPlace);
    assert_eq!(fetcher.calls.get(), 3);
    assert_eq!(snapshot(&base), before);
}

#[test]
fn a_redownload_that_differs_from_the_first_is_refused() {
    let (root, _w, fetcher) = installed_once();
    let base = root.path().join(".mujoco");
    std::fs::remove_file(base.join("dmc/suite/hopper.xml")).unwrap();
    let before = snapshot(&base);
    let other_dir = tempfile::tempdir().unwrap();
    let other = other_dir.path().join("dm_control-1.0.50-py3-none-any.whl");
    build_wheel(
        &other,
        "dm-control",
        "dm_control",
        "1.0.50",
        &model_files("b"),
        None,
    );
    fetcher.set("dm-control", other);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::WheelChanged { .. }), "{err:?}");
    assert_eq!(snapshot(&base), before);
}

#[test]
fn wrong_version_or_a_member_that_fails_its_record_installs_nothing() {
    let root = tempfile::tempdir().unwrap();
    let wheels = good_wheels();
    let fetcher = FakeFetcher::new(&wheels);
    let dir = tempfile::tempdir().unwrap();
    // A wheel laid out as 3.17.0 whose METADATA says 3.16.0.
    let bad_version = dir.path().join("v").join("mujoco-3.17.0-py3-none-any.whl");
    std::fs::create_dir_all(bad_version.parent().unwrap()).unwrap();
    build_wheel_with_metadata_version(&bad_version, "3.16.0");
    fetcher.set("mujoco", bad_version);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::WheelContents { .. }), "{err:?}");
    assert!(err.to_string().contains("3.16.0"), "{err}");
    assert!(snapshot(&root.path().join(".mujoco")).is_empty());

    let bad_record = dir.path().join("r").join("mujoco-3.17.0-py3-none-any.whl");
    std::fs::create_dir_all(bad_record.parent().unwrap()).unwrap();
    build_wheel(
        &bad_record,
        "mujoco",
        "mujoco",
        "3.17.0",
        &[("mujoco/libmujoco.so.3.17.0".into(), LIB_BYTES.to_vec())],
        Some(("mujoco/libmujoco.so.3.17.0", "AAAA")),
    );
    fetcher.set("mujoco", bad_record);
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::WheelContents { .. }), "{err:?}");
    assert!(err.to_string().contains("RECORD"), "{err}");
    assert!(snapshot(&root.path().join(".mujoco")).is_empty());
}

/// A mujoco wheel laid out as 3.17.0 whose METADATA claims `version`.
fn build_wheel_with_metadata_version(out: &Path, version: &str) {
    let staging = tempfile::tempdir().unwrap();
    let lib = staging.path().join("mujoco/libmujoco.so.3.17.0");
    std::fs::create_dir_all(lib.parent().unwrap()).unwrap();
    std::fs::write(&lib, LIB_BYTES).unwrap();
    let di = staging.path().join("mujoco-3.17.0.dist-info");
    std::fs::create_dir_all(&di).unwrap();
    std::fs::write(
        di.join("METADATA"),
        format!("Name: mujoco\nVersion: {version}\n\n"),
    )
    .unwrap();
    let digest = hash::base64_urlsafe_nopad(&sha2_raw(LIB_BYTES));
    std::fs::write(
        di.join("RECORD"),
        format!(
            "mujoco/libmujoco.so.3.17.0,sha256={digest},{}\n",
            LIB_BYTES.len()
        ),
    )
    .unwrap();
    let script = "import os,sys,zipfile\n\
        out,src=sys.argv[1],sys.argv[2]\n\
        with zipfile.ZipFile(out,'w',zipfile.ZIP_DEFLATED) as z:\n\
        \x20   for d,_,fs in os.walk(src):\n\
        \x20       for f in fs:\n\
        \x20           p=os.path.join(d,f); z.write(p, os.path.relpath(p,src))\n";
    let ok = Command::new("python3")
        .args(["-c", script])
        .arg(out)
        .arg(staging.path())
        .status()
        .unwrap()
        .success();
    assert!(ok);
}

#[test]
fn a_corrupt_manifest_is_a_clear_error() {
    let (root, _w, fetcher) = installed_once();
    let manifest = root.path().join(".mujoco/manifest");
    std::fs::write(&manifest, "garbage\n").unwrap();
    let err = setup(root.path(), &fetcher, SetupEnv::default())
        .run()
        .unwrap_err();
    assert!(matches!(err, SetupError::Manifest { .. }), "{err:?}");
    assert!(err.to_string().contains("delete"), "{err}");
}

#[test]
fn own_mujoco_and_models_are_checked_and_never_fetched() {
    let root = tempfile::tempdir().unwrap();
    let own = tempfile::tempdir().unwrap();
    let lib = own.path().join("lib");
    std::fs::create_dir_all(&lib).unwrap();
    std::fs::write(lib.join("libmujoco.so.3.17.0"), LIB_BYTES).unwrap();
    std::os::unix::fs::symlink("libmujoco.so.3.17.0", lib.join("libmujoco.so")).unwrap();
    let models = own.path().join("suite");
    for m in REQUIRED_MODELS {
        let p = models.join(m);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"<mujoco/>").unwrap();
    }
    let wheels = good_wheels();
    let fetcher = FakeFetcher::new(&wheels);
    let env = SetupEnv {
        mujoco_dir: Some(lib.clone()),
        models_dir: Some(models.clone()),
        skip_gl: false,
    };
    let report = setup(root.path(), &fetcher, env.clone()).run().unwrap();
    assert_eq!(report.mujoco, Outcome::UserProvided(lib.clone()));
    assert_eq!(report.models, Outcome::UserProvided(models.clone()));
    assert_eq!(fetcher.calls.get(), 0);
    assert!(!root.path().join(".mujoco/manifest").exists());

    std::fs::remove_file(models.join("hopper.xml")).unwrap();
    let err = setup(root.path(), &fetcher, env.clone()).run().unwrap_err();
    assert!(matches!(err, SetupError::UserModels { .. }), "{err:?}");
    assert!(err.to_string().contains("hopper.xml"), "{err}");

    std::fs::remove_file(lib.join("libmujoco.so")).unwrap();
    let err = setup(root.path(), &fetcher, env).run().unwrap_err();
    assert!(matches!(err, SetupError::UserMujoco { .. }), "{err:?}");
    assert!(err.to_string().contains("libmujoco.so"), "{err}");
}

#[test]
fn the_project_local_paths_from_cargo_config_mean_local_set_up() {
    let root = tempfile::tempdir().unwrap();
    let layout = Layout::new(root.path());
    let wheels = good_wheels();
    let fetcher = FakeFetcher::new(&wheels);
    // What cargo's [env] passes: the project-local folders, absolute.
    let env = SetupEnv {
        mujoco_dir: Some(layout.lib_dir()),
        models_dir: Some(layout.models_dir()),
        skip_gl: true,
    };
    let report = setup(root.path(), &fetcher, env).run().unwrap();
    assert_eq!(report.mujoco, Outcome::Installed);
    assert_eq!(report.models, Outcome::Installed);
    assert_eq!(report.gl, GlOutcome::Skipped);
}
