//! The instruction-set level the fast CPU kernels run at: detected once, and
//! optionally capped by the environment variable `RLATTE_CPU_ISA` (read once)
//! and by [`set_cpu_isa_cap`] (at any time, for tests and A/B runs).
//!
//! Every run-time feature check of `rlatte-nn` lives here: the kernels ask
//! [`cpu_isa`] (or one of the `has_*` helpers) instead of calling
//! `is_x86_feature_detected!` themselves, so one cap moves all of them.
//!
//! The levels are ordered: [`CpuIsa::Portable`] < [`CpuIsa::Avx2`] <
//! [`CpuIsa::Avx512`] < [`CpuIsa::Amx`]. A cap is a ceiling, never a
//! promotion: `RLATTE_CPU_ISA=amx` on an AVX2-only CPU runs AVX2.
//!
//! `RLATTE_CPU_ISA` takes `portable`, `avx2`, `avx512` or `amx` (any case,
//! surrounding white space ignored; unset or empty: no cap). Any other value
//! is not an error that stops the program (a library must not panic or
//! print): the kernels then run at the detected level, as if the variable
//! were unset, and [`cpu_isa_env_cap`] returns the error so that a binary can
//! report it and refuse to start.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

use crate::NnError;

/// The name of the environment variable that caps the instruction set.
pub const CPU_ISA_ENV: &str = "RLATTE_CPU_ISA";

/// An instruction-set level of the fast CPU kernels, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum CpuIsa {
    /// No AVX2+FMA: portable code (what the compiler's baseline vectorises)
    /// and the `gemm` crate's own choice; no direct convolutions.
    Portable,
    /// AVX2 and FMA: 8-lane `ymm` kernels (AMD Zen, Intel client CPUs).
    Avx2,
    /// AVX-512F: 16-lane `zmm` kernels.
    Avx512,
    /// AVX-512 plus AMX-BF16 tiles granted by the OS: the bf16 convolutions
    /// ([`super::ConvPrecision::Bf16`]) may run on the tiles.
    Amx,
}

impl CpuIsa {
    /// Every level, lowest first.
    pub const ALL: [CpuIsa; 4] = [CpuIsa::Portable, CpuIsa::Avx2, CpuIsa::Avx512, CpuIsa::Amx];

    /// The lower-case name, as `RLATTE_CPU_ISA` takes it.
    pub fn as_str(self) -> &'static str {
        match self {
            CpuIsa::Portable => "portable",
            CpuIsa::Avx2 => "avx2",
            CpuIsa::Avx512 => "avx512",
            CpuIsa::Amx => "amx",
        }
    }

    fn to_u8(self) -> u8 {
        self as u8 + 1
    }

    fn from_u8(v: u8) -> Option<CpuIsa> {
        CpuIsa::ALL.get(usize::from(v).checked_sub(1)?).copied()
    }
}

impl std::fmt::Display for CpuIsa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for CpuIsa {
    type Err = NnError;

    /// `portable`, `avx2`, `avx512` or `amx` (any case, trimmed).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        CpuIsa::ALL
            .into_iter()
            .find(|l| l.as_str().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                NnError::config(
                    "RLATTE_CPU_ISA",
                    format!("unknown instruction set `{s}`; use portable, avx2, avx512 or amx"),
                )
            })
    }
}

/// What this CPU reports, read once.
#[derive(Debug, Clone, Copy, Default)]
struct Features {
    avx2_fma: bool,
    avx512f: bool,
    avx512bw: bool,
    /// CPUID AMX-TILE + AMX-BF16 and AVX-512BW/BF16 (the tile permission is
    /// asked for separately, only when the cap allows AMX).
    amx_cpuid: bool,
}

fn features() -> Features {
    static F: OnceLock<Features> = OnceLock::new();
    *F.get_or_init(detect_features)
}

#[cfg(target_arch = "x86_64")]
fn detect_features() -> Features {
    use std::arch::is_x86_feature_detected as has;
    let avx2_fma = has!("avx2") && has!("fma");
    let avx512f = avx2_fma && has!("avx512f");
    let avx512bw = avx512f && has!("avx512bw");
    let amx_cpuid = avx512bw && has!("avx512bf16") && amx_cpuid_bits();
    Features {
        avx2_fma,
        avx512f,
        avx512bw,
        amx_cpuid,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect_features() -> Features {
    Features::default()
}

/// CPUID leaf 7: AMX-BF16 (EDX bit 22) and AMX-TILE (EDX bit 24).
#[cfg(target_arch = "x86_64")]
fn amx_cpuid_bits() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    // leaf 7 is read only when the maximum basic leaf (leaf 0, EAX) covers it
    if __cpuid(0).eax < 7 {
        return false;
    }
    let edx = __cpuid_count(7, 0).edx;
    (edx >> 22) & 1 == 1 && (edx >> 24) & 1 == 1
}

/// The highest level this CPU supports, ignoring every cap. [`CpuIsa::Amx`]
/// means CPUID reports the tiles; whether the OS grants them is asked only
/// when the cap allows AMX (see [`cpu_isa`]).
pub fn detected_cpu_isa() -> CpuIsa {
    let f = features();
    if f.amx_cpuid {
        CpuIsa::Amx
    } else if f.avx512f {
        CpuIsa::Avx512
    } else if f.avx2_fma {
        CpuIsa::Avx2
    } else {
        CpuIsa::Portable
    }
}

/// The cap set by `RLATTE_CPU_ISA` (read once): `Ok(None)` when unset or
/// empty, the error for a value that names no level (the kernels then
/// ignore it and run as if it were unset).
pub fn cpu_isa_env_cap() -> crate::Result<Option<CpuIsa>> {
    // the raw value is kept for the error, which is built on every call
    static CAP: OnceLock<Result<Option<CpuIsa>, String>> = OnceLock::new();
    let cap = CAP.get_or_init(|| match std::env::var(CPU_ISA_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!("{v:?}")),
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => v.parse::<CpuIsa>().map(Some).map_err(|_| v),
    });
    cap.clone().map_err(|raw| {
        NnError::config(
            "RLATTE_CPU_ISA",
            format!("unknown instruction set `{raw}`; use portable, avx2, avx512 or amx"),
        )
    })
}

/// The programmatic cap of [`set_cpu_isa_cap`]: 0 = none.
static RUNTIME_CAP: AtomicU8 = AtomicU8::new(0);

/// Cap the instruction set of every kernel call from now on, process-wide
/// (`None`: no cap beyond `RLATTE_CPU_ISA`). The lower of this and the
/// environment's cap applies. A convolution op keeps the level it was built
/// with for its backward. For tests that run the lower-level kernels on a
/// CPU that has higher ones, and for A/B comparisons of speed.
pub fn set_cpu_isa_cap(cap: Option<CpuIsa>) {
    RUNTIME_CAP.store(cap.map_or(0, CpuIsa::to_u8), Ordering::Relaxed);
}

/// The cap set by [`set_cpu_isa_cap`], if any.
pub fn cpu_isa_cap() -> Option<CpuIsa> {
    CpuIsa::from_u8(RUNTIME_CAP.load(Ordering::Relaxed))
}

/// The detected level lowered to the caps (no tile permission asked).
fn capped() -> CpuIsa {
    let mut level = detected_cpu_isa();
    if let Ok(Some(cap)) = cpu_isa_env_cap() {
        level = level.min(cap);
    }
    if let Some(cap) = cpu_isa_cap() {
        level = level.min(cap);
    }
    level
}

/// The level the kernels run at now: the detected level, lowered to the
/// caps of `RLATTE_CPU_ISA` (ignored when invalid, see [`cpu_isa_env_cap`])
/// and [`set_cpu_isa_cap`]. [`CpuIsa::Amx`] only where the OS also granted
/// the tile state (asked for once, the first time this or a bf16
/// convolution needs to know).
pub fn cpu_isa() -> CpuIsa {
    match capped() {
        CpuIsa::Amx if !amx_granted() => CpuIsa::Avx512,
        level => level,
    }
}

/// The vector level of the fp32 kernels now: [`cpu_isa`] without AMX (so
/// without asking the OS for the tiles), at most [`CpuIsa::Avx512`].
pub(crate) fn vector_isa() -> CpuIsa {
    capped().min(CpuIsa::Avx512)
}

/// Whether the bf16 kernels may use the AMX tiles now (CPU, caps, and the
/// OS's permission).
pub(crate) fn amx_allowed() -> bool {
    cpu_isa() == CpuIsa::Amx
}

/// Whether Linux granted this process the AMX tile-data state (asked once).
fn amx_granted() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    #[cfg(target_arch = "x86_64")]
    {
        *OK.get_or_init(super::amx::request_tile_permission)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        *OK.get_or_init(|| false)
    }
}

/// Whether AVX-512BW (byte lanes) may be used at `level`: the level is at
/// least [`CpuIsa::Avx512`] and the CPU has BW.
pub(crate) fn has_avx512bw(level: CpuIsa) -> bool {
    level >= CpuIsa::Avx512 && features().avx512bw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_errors() {
        for l in CpuIsa::ALL {
            assert_eq!(l.as_str().parse::<CpuIsa>().unwrap(), l);
            assert_eq!(l.to_string().to_uppercase().parse::<CpuIsa>().unwrap(), l);
            assert_eq!(CpuIsa::from_u8(l.to_u8()), Some(l));
        }
        assert_eq!(" avx2\n".parse::<CpuIsa>().unwrap(), CpuIsa::Avx2);
        let e = "avx-2".parse::<CpuIsa>().unwrap_err().to_string();
        assert!(e.contains("RLATTE_CPU_ISA") && e.contains("avx-2"), "{e}");
        assert!("".parse::<CpuIsa>().is_err());
        assert_eq!(CpuIsa::from_u8(0), None);
        assert!(CpuIsa::Portable < CpuIsa::Avx2 && CpuIsa::Avx2 < CpuIsa::Avx512);
        assert!(CpuIsa::Avx512 < CpuIsa::Amx);
    }

    #[test]
    fn level_never_exceeds_detection() {
        // (the runtime cap is exercised by the integration tests, which own
        // their process; here only what does not change global state)
        assert!(cpu_isa() <= detected_cpu_isa());
        let f = features();
        assert!(!f.avx512f || f.avx2_fma, "AVX-512 level implies AVX2+FMA");
        assert!(has_avx512bw(CpuIsa::Avx512) == f.avx512bw);
        assert!(!has_avx512bw(CpuIsa::Avx2));
    }
}
