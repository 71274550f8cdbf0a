//! Headless OpenGL system packages (EGL on Mesa, OSMesa): checked with
//! `dpkg-query`, installed with `apt-get` when running as root. Behind the
//! [`SystemPackages`] trait so tests need neither dpkg nor root.

use std::process::Command;

use crate::error::{Result, SetupError};
use crate::fetch::tail;

/// The Debian packages headless rendering needs, plus the DejaVu font the
/// plot and attention pictures use for their labels.
pub const GL_PACKAGES: [&str; 5] = [
    "libegl1",
    "libegl-mesa0",
    "libgl1-mesa-dri",
    "libosmesa6",
    "fonts-dejavu-core",
];

/// Queries and installs system packages.
pub trait SystemPackages {
    /// The packages of `names` that are not installed, or `None` when this
    /// system cannot tell (no dpkg).
    fn missing(&self, names: &[&str]) -> Option<Vec<String>>;
    /// Whether we may install packages (running as root).
    fn can_install(&self) -> bool;
    /// Installs `names` (apt-get update, then apt-get install -y).
    fn install(&self, names: &[String]) -> Result<()>;
}

/// The real system: dpkg-query and apt-get.
#[derive(Debug, Default, Clone, Copy)]
pub struct Debian;

impl SystemPackages for Debian {
    fn missing(&self, names: &[&str]) -> Option<Vec<String>> {
        let output = Command::new("dpkg-query")
            .args(["-W", "-f=${Package} ${db:Status-Abbrev}\n"])
            .args(names)
            .output()
            .ok()?;
        // dpkg-query exits 1 when some package is unknown, but still lists
        // the known ones on stdout.
        Some(missing_from_dpkg(
            names,
            &String::from_utf8_lossy(&output.stdout),
        ))
    }

    fn can_install(&self) -> bool {
        effective_uid() == Some(0)
    }

    fn install(&self, names: &[String]) -> Result<()> {
        eprintln!("setup: installing {} with apt-get ...", names.join(" "));
        let run = |args: &[&str]| -> Result<()> {
            let output = Command::new("apt-get")
                .args(args)
                .env("DEBIAN_FRONTEND", "noninteractive")
                .output()
                .map_err(|e| SetupError::GlInstall {
                    packages: names.to_vec(),
                    detail: format!("cannot start apt-get: {e}"),
                })?;
            if output.status.success() {
                Ok(())
            } else {
                Err(SetupError::GlInstall {
                    packages: names.to_vec(),
                    detail: tail(&String::from_utf8_lossy(&output.stderr), 10),
                })
            }
        };
        run(&["update"])?;
        let mut install = vec!["install", "-y", "--no-install-recommends"];
        install.extend(names.iter().map(String::as_str));
        run(&install)
    }
}

/// The packages of `names` not shown as installed (`ii`) in dpkg-query's
/// `${Package} ${db:Status-Abbrev}` lines.
pub fn missing_from_dpkg(names: &[&str], stdout: &str) -> Vec<String> {
    let installed: Vec<&str> = stdout
        .lines()
        .filter_map(|l| {
            let mut words = l.split_whitespace();
            let package = words.next()?;
            let status = words.next()?;
            status
                .starts_with("ii")
                .then(|| package.split(':').next().unwrap_or(package))
        })
        .collect();
    names
        .iter()
        .filter(|n| !installed.contains(n))
        .map(|n| n.to_string())
        .collect()
}

/// The effective user id, from `/proc/self/status` (Linux).
fn effective_uid() -> Option<u32> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("Uid:"))?;
    line.split_whitespace().nth(2)?.parse().ok()
}

/// Makes sure the headless GL packages are there: nothing to do when
/// installed; installs them as root; otherwise fails naming them and the
/// command. Without dpkg it warns and goes on.
pub fn ensure_gl(system: &dyn SystemPackages) -> Result<GlOutcome> {
    let Some(missing) = system.missing(&GL_PACKAGES) else {
        eprintln!(
            "setup: warning: dpkg-query is not available, so the headless OpenGL libraries \
             (EGL, OSMesa) cannot be checked; make sure they are installed."
        );
        return Ok(GlOutcome::Unchecked);
    };
    if missing.is_empty() {
        return Ok(GlOutcome::InPlace);
    }
    if !system.can_install() {
        return Err(SetupError::GlMissing { packages: missing });
    }
    system.install(&missing)?;
    let still = system.missing(&GL_PACKAGES).unwrap_or_default();
    if !still.is_empty() {
        return Err(SetupError::GlInstall {
            packages: still,
            detail: "apt-get finished but the packages are still not installed".into(),
        });
    }
    Ok(GlOutcome::Installed(missing))
}

/// What [`ensure_gl`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GlOutcome {
    /// All packages were already installed.
    InPlace,
    /// These packages were installed now.
    Installed(Vec<String>),
    /// No dpkg: not checked.
    Unchecked,
    /// Skipped on request (`RLATTE_SKIP_GL_CHECK=1`).
    Skipped,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dpkg_output_is_parsed_with_arch_suffixes_and_removed_packages() {
        let out = "libegl1:amd64 ii \nlibegl-mesa0 rc \nlibosmesa6 ii \n";
        assert_eq!(
            missing_from_dpkg(&GL_PACKAGES, out),
            vec![
                "libegl-mesa0".to_string(),
                "libgl1-mesa-dri".to_string(),
                "fonts-dejavu-core".to_string()
            ]
        );
        assert!(missing_from_dpkg(&["libosmesa6"], out).is_empty());
    }

    struct Fake {
        missing: Vec<String>,
        root: bool,
    }

    impl SystemPackages for Fake {
        fn missing(&self, _: &[&str]) -> Option<Vec<String>> {
            Some(self.missing.clone())
        }
        fn can_install(&self) -> bool {
            self.root
        }
        fn install(&self, _: &[String]) -> Result<()> {
            panic!("must not install");
        }
    }

    #[test]
    fn missing_packages_without_root_name_the_packages_and_the_command() {
        let fake = Fake {
            missing: vec!["libosmesa6".into()],
            root: false,
        };
        let err = ensure_gl(&fake).unwrap_err().to_string();
        assert!(err.contains("libosmesa6"), "{err}");
        assert!(err.contains("apt-get install -y libosmesa6"), "{err}");
    }

    #[test]
    fn nothing_missing_does_nothing() {
        let fake = Fake {
            missing: vec![],
            root: true,
        };
        assert_eq!(ensure_gl(&fake).unwrap(), GlOutcome::InPlace);
    }
}
