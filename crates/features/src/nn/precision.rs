//! Choosing the network's precision: `--precision auto`, the default of every command that
//! runs the network (`ssp run`, `ssp demo`, `ssp extract`, `ssp hpatches`).
//!
//! Rule ([`select_precision`]), measured on this project's CPU (docs/RESULTS.md, "Precision"):
//! * CPU with bfloat16 units (AVX-512 BF16 or AMX-BF16): **bf16**. At 1241x376 the shipped
//!   network takes 122 ms in bf16 against 237 ms in f32, with 97–99 % of keypoints within 1 px
//!   of f32's and the same SLAM accuracy on the rendered KITTI sequence.
//! * any other CPU: **f32**. Without those units bf16 has no native arithmetic and nothing to
//!   gain (not measured: the machines of this project all have them).
//! * CUDA: **f16** (tensor cores on every CUDA GPU since Volta). Not measured: no GPU was
//!   available during development.
//! * int8, before both, where the CPU has 8-bit dot-product units (AMX-INT8 or AVX-512 VNNI)
//!   **and** the model's int8 scales carry a passing SLAM validation
//!   ([`crate::int8::SlamValidation`]: mean ATE within [`crate::int8::INT8_MAX_ATE_RATIO`] of
//!   bf16's on every validation sequence, no more frames lost). On this CPU the SuperPoint
//!   network takes 42 ms per 1241x376 image in int8 against 97 ms in bf16 (`ssp bench
//!   extract`, sp-v1). A model without
//!   validated scales (Magic Leap's sp-v1: lost on the demo sequence in int8) stays at bf16.
//!
//! The CPU probe is injectable ([`CpuFeatures`]) so that the rule is tested for CPUs other than
//! the one running the tests.

use crate::error::{FeatureError, Result};
use crate::nn::superpoint::{DeviceChoice, Precision};

/// The CPU's bfloat16 and 8-bit capabilities that decide the automatic precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuFeatures {
    /// AVX-512 BF16 (`avx512_bf16` in `/proc/cpuinfo`).
    pub avx512_bf16: bool,
    /// AMX with bfloat16 tiles (`amx_bf16`).
    pub amx_bf16: bool,
    /// AMX with 8-bit integer tiles (`amx_int8`).
    pub amx_int8: bool,
    /// AVX-512 VNNI, 8-bit dot products (`avx512_vnni`).
    pub avx512_vnni: bool,
}

impl CpuFeatures {
    /// The running CPU: AVX-512 BF16 from the CPUID probe of the standard library, AMX-BF16
    /// from the kernel's `/proc/cpuinfo` flags (the standard library's AMX probe is unstable).
    pub fn detect() -> Self {
        let from_kernel = std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| Self::from_cpuinfo(&s))
            .unwrap_or_default();
        Self {
            avx512_bf16: cpuid_avx512_bf16() || from_kernel.avx512_bf16,
            amx_bf16: from_kernel.amx_bf16,
            amx_int8: from_kernel.amx_int8,
            avx512_vnni: cpuid_avx512_vnni() || from_kernel.avx512_vnni,
        }
    }

    /// The capabilities named by the `flags` lines of a `/proc/cpuinfo` text.
    pub fn from_cpuinfo(text: &str) -> Self {
        let mut out = Self::default();
        for line in text.lines() {
            let Some((key, value)) = line.split_once(':') else {
                continue;
            };
            if key.trim() != "flags" {
                continue;
            }
            for flag in value.split_whitespace() {
                match flag {
                    "avx512_bf16" => out.avx512_bf16 = true,
                    "amx_bf16" => out.amx_bf16 = true,
                    "amx_int8" => out.amx_int8 = true,
                    "avx512_vnni" => out.avx512_vnni = true,
                    _ => {}
                }
            }
        }
        out
    }

    /// Whether the CPU computes bfloat16 natively.
    pub fn has_bf16(self) -> bool {
        self.avx512_bf16 || self.amx_bf16
    }

    /// Whether the CPU has 8-bit integer dot-product units (oneDNN's fast int8 kernels).
    pub fn has_int8(self) -> bool {
        self.amx_int8 || self.avx512_vnni
    }
}

#[cfg(target_arch = "x86_64")]
fn cpuid_avx512_bf16() -> bool {
    std::arch::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpuid_avx512_bf16() -> bool {
    false
}

#[cfg(target_arch = "x86_64")]
fn cpuid_avx512_vnni() -> bool {
    std::arch::is_x86_feature_detected!("avx512vnni")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpuid_avx512_vnni() -> bool {
    false
}

/// What the user asked for: `auto` or one precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PrecisionChoice {
    /// The fastest accurate precision for the device ([`select_precision`]).
    #[default]
    Auto,
    /// This precision.
    Fixed(Precision),
}

impl PrecisionChoice {
    /// Parses `auto` or a precision name ([`Precision::parse`]).
    pub fn parse(s: &str) -> Result<Self> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        Precision::parse(s)
            .map(Self::Fixed)
            .map_err(|_| FeatureError::InvalidConfig {
                name: "precision",
                value: s.into(),
                reason: "expected auto, f32, bf16, f16 or int8".into(),
            })
    }
}

/// The precision a run uses and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SelectedPrecision {
    /// The precision.
    pub precision: Precision,
    /// Whether it was chosen by `auto`.
    pub auto: bool,
    /// One line saying why (printed at start, written to `stats.json`).
    pub reason: String,
}

/// Whether the model at hand has int8 scales validated for SLAM, for [`select_precision`].
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Int8Readiness {
    /// Validated scales (the file's name, for the reason line).
    Validated(String),
    /// No scales, or scales without a passing validation (why, for the reason line).
    #[default]
    NotValidated,
}

/// Resolves a [`PrecisionChoice`] for a device, a CPU and the model's int8 readiness (see the
/// module doc for the rule).
pub fn select_precision(
    choice: PrecisionChoice,
    device: DeviceChoice,
    cpu: CpuFeatures,
    int8: &Int8Readiness,
) -> SelectedPrecision {
    match (choice, device, int8) {
        (PrecisionChoice::Fixed(p), _, _) => SelectedPrecision {
            precision: p,
            auto: false,
            reason: format!("{} (asked for)", p.name()),
        },
        (PrecisionChoice::Auto, DeviceChoice::Cpu, Int8Readiness::Validated(file))
            if cpu.has_int8() =>
        {
            SelectedPrecision {
                precision: Precision::Int8,
                auto: true,
                reason: format!(
                    "int8 (auto: the CPU has {} and the model's int8 scales {file} are \
                     validated in SLAM)",
                    if cpu.amx_int8 {
                        "AMX-INT8"
                    } else {
                        "AVX-512 VNNI"
                    }
                ),
            }
        }
        (PrecisionChoice::Auto, DeviceChoice::Cuda(_), _) => SelectedPrecision {
            precision: Precision::F16,
            auto: true,
            reason: "f16 (auto: CUDA tensor cores)".into(),
        },
        (PrecisionChoice::Auto, DeviceChoice::Cpu, _) if cpu.has_bf16() => SelectedPrecision {
            precision: Precision::Bf16,
            auto: true,
            reason: format!(
                "bf16 (auto: the CPU has {})",
                match (cpu.amx_bf16, cpu.avx512_bf16) {
                    (true, true) => "AMX-BF16 and AVX-512 BF16",
                    (true, false) => "AMX-BF16",
                    _ => "AVX-512 BF16",
                }
            ),
        },
        (PrecisionChoice::Auto, DeviceChoice::Cpu, _) => SelectedPrecision {
            precision: Precision::F32,
            auto: true,
            reason: "f32 (auto: the CPU has no bfloat16 units)".into(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAPPHIRE_RAPIDS: &str = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16 \
                                   amx_bf16 amx_tile amx_int8\n\nprocessor\t: 1\nflags\t\t: fpu\n";
    const SKYLAKE: &str = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n";

    #[test]
    fn the_cpuinfo_flags_are_read() {
        let spr = CpuFeatures::from_cpuinfo(SAPPHIRE_RAPIDS);
        assert!(spr.avx512_bf16 && spr.amx_bf16);
        assert!(spr.amx_int8 && !spr.avx512_vnni && spr.has_int8());
        let skx = CpuFeatures::from_cpuinfo(SKYLAKE);
        assert_eq!(skx, CpuFeatures::default());
        assert!(!skx.has_int8());
        assert!(!skx.has_bf16());
    }

    #[test]
    fn auto_picks_bf16_only_where_the_cpu_has_bf16_units() {
        let cpu = DeviceChoice::Cpu;
        let none = Int8Readiness::NotValidated;
        let spr = CpuFeatures::from_cpuinfo(SAPPHIRE_RAPIDS);
        let s = select_precision(PrecisionChoice::Auto, cpu, spr, &none);
        assert_eq!(s.precision, Precision::Bf16);
        assert!(s.auto && s.reason.contains("AMX-BF16"), "{}", s.reason);
        let only_avx = CpuFeatures {
            avx512_bf16: true,
            ..CpuFeatures::default()
        };
        assert_eq!(
            select_precision(PrecisionChoice::Auto, cpu, only_avx, &none).precision,
            Precision::Bf16
        );
        let old = CpuFeatures::from_cpuinfo(SKYLAKE);
        let s = select_precision(PrecisionChoice::Auto, cpu, old, &none);
        assert_eq!(s.precision, Precision::F32);
        assert!(s.reason.contains("no bfloat16"), "{}", s.reason);
        assert_eq!(
            select_precision(PrecisionChoice::Auto, DeviceChoice::Cuda(0), old, &none).precision,
            Precision::F16
        );
    }

    #[test]
    fn a_fixed_precision_is_kept_and_bad_names_are_refused() {
        let spr = CpuFeatures::from_cpuinfo(SAPPHIRE_RAPIDS);
        let f32 = PrecisionChoice::parse("f32").unwrap();
        let s = select_precision(f32, DeviceChoice::Cpu, spr, &Int8Readiness::default());
        assert_eq!((s.precision, s.auto), (Precision::F32, false));
        assert_eq!(
            PrecisionChoice::parse("auto").unwrap(),
            PrecisionChoice::Auto
        );
        let e = PrecisionChoice::parse("fp8").unwrap_err().to_string();
        assert!(e.contains("fp8") && e.contains("auto"), "{e}");
    }

    #[test]
    fn auto_picks_int8_only_with_int8_units_and_validated_scales() {
        let cpu = DeviceChoice::Cpu;
        let spr = CpuFeatures::from_cpuinfo(SAPPHIRE_RAPIDS);
        let ok = Int8Readiness::Validated("int8.scales.json".into());
        let s = select_precision(PrecisionChoice::Auto, cpu, spr, &ok);
        assert_eq!(s.precision, Precision::Int8);
        assert!(s.auto && s.reason.contains("AMX-INT8") && s.reason.contains("int8.scales.json"));
        // Validated scales without int8 units, or int8 units without validated scales: bf16.
        let bf16_only = CpuFeatures {
            amx_bf16: true,
            ..CpuFeatures::default()
        };
        let s = select_precision(PrecisionChoice::Auto, cpu, bf16_only, &ok);
        assert_eq!(s.precision, Precision::Bf16);
        let s = select_precision(
            PrecisionChoice::Auto,
            cpu,
            spr,
            &Int8Readiness::NotValidated,
        );
        assert_eq!(s.precision, Precision::Bf16);
        assert!(s.reason.contains("AMX-BF16"), "{}", s.reason);
        // VNNI alone counts; a CPU with VNNI and no bf16 units gets int8 or f32.
        let vnni = CpuFeatures {
            avx512_vnni: true,
            ..CpuFeatures::default()
        };
        let s = select_precision(PrecisionChoice::Auto, cpu, vnni, &ok);
        assert!(
            s.precision == Precision::Int8 && s.reason.contains("VNNI"),
            "{}",
            s.reason
        );
        let s = select_precision(
            PrecisionChoice::Auto,
            cpu,
            vnni,
            &Int8Readiness::NotValidated,
        );
        assert_eq!(s.precision, Precision::F32);
        // CUDA ignores the CPU's int8.
        let s = select_precision(PrecisionChoice::Auto, DeviceChoice::Cuda(0), spr, &ok);
        assert_eq!(s.precision, Precision::F16);
    }
}
