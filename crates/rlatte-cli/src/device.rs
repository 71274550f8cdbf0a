//! `--device`: the one place a command's compute device is chosen. Parsed
//! once from the flag (`cpu`, `cuda`, `cuda:N`) into a [`DeviceChoice`],
//! opened into a candle `Device` by [`DeviceChoice::open`]; every command
//! that builds networks (train, eval, attention, collect, bc, and the
//! children and Slurm cells of sweep and ablate) takes it. CUDA needs a
//! build with the `cuda` feature (`cargo build --release -p rlatte-cli
//! --features cuda`, with the CUDA toolkit installed); without it `cuda` is a
//! clear error. The CPU kernels of rlatte-nn run on the CPU device only;
//! other devices run candle's own ops.

use anyhow::Result;
use candle_core::Device;

/// Which device a command computes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The CPU (rlatte-nn's kernels).
    #[default]
    Cpu,
    /// CUDA device N (builds with the `cuda` feature only).
    Cuda(usize),
}

impl std::str::FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("unknown device `{s}`: use cpu, cuda or cuda:N");
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => {
                    n.parse().map(Self::Cuda).map_err(|_| bad())
                }
                _ => Err(bad()),
            },
        }
    }
}

impl std::fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// Open the device.
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => open_cuda(n),
        }
    }
}

#[cfg(feature = "cuda")]
fn open_cuda(n: usize) -> Result<Device> {
    use anyhow::Context;
    Device::new_cuda(n).with_context(|| format!("cannot open CUDA device {n}"))
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(n: usize) -> Result<Device> {
    anyhow::bail!(
        "--device cuda:{n}: this rlatte was built without CUDA; rebuild it with \
         `cargo build --release -p rlatte-cli --features cuda` (needs the CUDA toolkit)"
    )
}

/// The `--device` flag, flattened into each command that builds networks.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct DeviceArg {
    /// Compute device: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, value_name = "DEVICE", default_value = "cpu")]
    pub device: DeviceChoice,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_cpu_and_cuda_and_refuses_the_rest() {
        assert_eq!("cpu".parse::<DeviceChoice>(), Ok(DeviceChoice::Cpu));
        assert_eq!("cuda".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(3)));
        for bad in [
            "",
            "gpu",
            "cuda:",
            "cuda:-1",
            "cuda:x",
            "CPU",
            "cuda:99999999999999999999",
        ] {
            let e = bad.parse::<DeviceChoice>().unwrap_err();
            assert!(e.contains("use cpu, cuda or cuda:N"), "{bad}: {e}");
        }
        for d in [DeviceChoice::Cpu, DeviceChoice::Cuda(2)] {
            assert_eq!(d.to_string().parse::<DeviceChoice>(), Ok(d));
        }
    }

    #[test]
    fn cpu_opens_and_cuda_without_the_feature_says_how_to_get_it() {
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
        let r = DeviceChoice::Cuda(0).open();
        if cfg!(feature = "cuda") {
            // a CUDA build opens the GPU where there is one, and says so where not
            match r {
                Ok(d) => assert!(d.is_cuda()),
                Err(e) => assert!(e.to_string().contains("cannot open CUDA device 0"), "{e}"),
            }
        } else {
            let e = r.unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
