//! Where the models run: `cpu` (the default), `cuda[:N]` or `metal[:N]`, as the CLI's,
//! server's and bench's `--device` name them. CUDA and Metal need a build with the `cuda` or
//! `metal` feature (candle's backends); without it, naming one is an error that says so.
//!
//! What runs on the device: the weights, the KV caches and every pass of inference. What
//! stays on the CPU: frame preprocessing, the Q8_0 token-embedding lookup (its rows are
//! dequantised on the CPU, then uploaded) and training (the trainer's fused kernels are CPU
//! code; on another device they fall back to candle's composed ops).

use crate::error::{Result, RuntimeError};
pub use candle_core::Device;

/// Parses a device name: `cpu`, `cuda`, `cuda:N`, `metal` or `metal:N`.
pub fn parse(name: &str) -> Result<Device> {
    let bad = |message: String| RuntimeError::Device {
        name: name.to_string(),
        message,
    };
    let (kind, ordinal) = match name.split_once(':') {
        Some((k, n)) => {
            let n: usize = n
                .parse()
                .map_err(|_| bad(format!("`{n}` is not a device number")))?;
            (k, n)
        }
        None => (name, 0),
    };
    match kind {
        "cpu" if ordinal == 0 && !name.contains(':') => Ok(Device::Cpu),
        "cpu" => Err(bad("the CPU takes no device number".into())),
        "cuda" if !candle_core::utils::cuda_is_available() => Err(bad(
            "this build has no CUDA support: rebuild with `--features cuda` (needs the CUDA toolkit)"
                .into(),
        )),
        "cuda" => Device::new_cuda(ordinal).map_err(|e| bad(e.to_string())),
        "metal" if !candle_core::utils::metal_is_available() => Err(bad(
            "this build has no Metal support: rebuild with `--features metal` (macOS)".into(),
        )),
        "metal" => Device::new_metal(ordinal).map_err(|e| bad(e.to_string())),
        other => Err(bad(format!(
            "unknown device kind `{other}` (expected cpu, cuda[:N] or metal[:N])"
        ))),
    }
}

/// The name [`parse`] reads back (`cpu`, `cuda:N`, `metal:N`).
pub fn name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}
