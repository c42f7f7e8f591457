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

/// The matmul threads (`RAYON_NUM_THREADS`, which candle reads) for running `cfg`'s agent one
/// decision at a time on `cores` CPU cores: one for a decoder narrower than
/// [`crate::model::layers::NARROW_WIDTH`], else `cores`.
///
/// At such widths every matmul is too small to pay for waking a second thread: on a 2-core
/// AMD EPYC VM a `small` decision was about 1.4x faster on one thread than on two
/// (docs/BENCHMARKS.md, "How many matmul threads"). A wide model (nvila-2b) is compute-bound and uses
/// them all. Work that runs several episodes at once (training, evaluation) wants one thread
/// a matmul at any width: its parallelism is the episodes.
pub fn cpu_threads(cfg: &crate::ModelConfig, cores: usize) -> usize {
    let width = cfg.prm.llm.hidden_size.max(cfg.pgvla.llm.hidden_size);
    if width < crate::model::layers::NARROW_WIDTH {
        1
    } else {
        cores.max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn narrow_models_run_on_one_thread_and_wide_ones_on_every_core() {
        let small = crate::preset("small", 1000).unwrap();
        let wide = crate::preset("nvila-2b", 1000).unwrap();
        assert_eq!(cpu_threads(&small, 8), 1);
        assert_eq!(cpu_threads(&wide, 8), 8);
        assert_eq!(cpu_threads(&wide, 0), 1);
    }
}
