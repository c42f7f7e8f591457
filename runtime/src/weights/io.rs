//! Safetensors files at f32, f16 (bf16 is read too) and int8. Int8 tensors are stored as two
//! ordinary safetensors entries, readable by any safetensors reader: `NAME.q8` (I8, the
//! weight's shape) and `NAME.scale` (F16, `[rows, cols / 32]`), the Q8_0 layout (one scale per
//! block of 32 values along each row).

use super::{Precision, Spec, Store, Stored};
use crate::error::{Result, RuntimeError};
use candle_core::quantized::{ggml_file::qtensor_from_ggml, GgmlDType, QTensor};
use candle_core::{DType, Device, Tensor};
use half::f16;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Bytes of one Q8_0 block: an f16 scale and 32 int8 values.
pub const Q8_BLOCK_BYTES: usize = 34;

/// Q8_0 quantisation of one row (length a multiple of 32): values and per-block scales.
pub fn quantize_row(row: &[f32], qs: &mut Vec<i8>, scales: &mut Vec<f16>) {
    for block in row.chunks_exact(32) {
        let amax = block.iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = amax / 127.0;
        let id = if d > 0.0 { 1.0 / d } else { 0.0 };
        scales.push(f16::from_f32(d));
        qs.extend(
            block
                .iter()
                .map(|v| (v * id).round().clamp(-127.0, 127.0) as i8),
        );
    }
}

/// Appends the f32 values of Q8_0 blocks (ggml layout) to `out`.
pub fn dequantize_row(blocks: &[u8], out: &mut Vec<f32>) {
    for b in blocks.chunks_exact(Q8_BLOCK_BYTES) {
        let d = f16::from_le_bytes([b[0], b[1]]).to_f32();
        out.extend(b[2..].iter().map(|&q| q as i8 as f32 * d));
    }
}

/// A tensor ready to be written.
pub enum Encoded {
    F32(Vec<usize>, Vec<u8>),
    F16(Vec<usize>, Vec<u8>),
    Q8 {
        shape: Vec<usize>,
        qs: Vec<u8>,
        scales: Vec<u8>,
    },
}

/// Encodes an f32 tensor for a file of the given precision.
pub fn encode(spec: &Spec, t: &Tensor, precision: Precision) -> Result<Encoded> {
    let shape = t.dims().to_vec();
    let data: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
    let f16_bytes = |d: &[f32]| {
        d.iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect::<Vec<u8>>()
    };
    Ok(match precision {
        Precision::F32 => Encoded::F32(shape, data.iter().flat_map(|v| v.to_le_bytes()).collect()),
        Precision::F16 => Encoded::F16(shape, f16_bytes(&data)),
        Precision::Int8 if spec.quantizable() => {
            let cols = shape[1];
            let mut qs = Vec::with_capacity(data.len());
            let mut scales = Vec::with_capacity(data.len() / 32);
            for row in data.chunks_exact(cols) {
                quantize_row(row, &mut qs, &mut scales);
            }
            Encoded::Q8 {
                shape,
                qs: qs.into_iter().map(|q| q as u8).collect(),
                scales: scales.iter().flat_map(|s| s.to_le_bytes()).collect(),
            }
        }
        Precision::Int8 => Encoded::F16(shape, f16_bytes(&data)),
    })
}

/// Serialises encoded tensors into safetensors bytes.
pub fn serialize(tensors: &[(String, Encoded)], precision: Precision) -> Result<Vec<u8>> {
    let mut views = Vec::with_capacity(tensors.len() * 2);
    let bad = |e: safetensors::SafeTensorError| RuntimeError::Invalid(format!("safetensors: {e}"));
    for (name, enc) in tensors {
        match enc {
            Encoded::F32(s, b) => views.push((
                name.clone(),
                TensorView::new(Dtype::F32, s.clone(), b).map_err(bad)?,
            )),
            Encoded::F16(s, b) => views.push((
                name.clone(),
                TensorView::new(Dtype::F16, s.clone(), b).map_err(bad)?,
            )),
            Encoded::Q8 { shape, qs, scales } => {
                views.push((
                    format!("{name}.q8"),
                    TensorView::new(Dtype::I8, shape.clone(), qs).map_err(bad)?,
                ));
                let sshape = vec![shape[0], shape[1] / 32];
                views.push((
                    format!("{name}.scale"),
                    TensorView::new(Dtype::F16, sshape, scales).map_err(bad)?,
                ));
            }
        }
    }
    // One metadata key: safetensors writes its metadata map in hash order, and a second key
    // would make identical weights give different bytes.
    let mut meta = std::collections::HashMap::new();
    meta.insert("precision".to_string(), precision.name().to_string());
    safetensors::serialize(views, Some(meta)).map_err(bad)
}

/// A Q8_0 tensor from its int8 values and little-endian f16 block scales (the file layout).
fn q8_stored(qs: &[u8], scales: &[u8], shape: &[usize]) -> Result<Stored> {
    let blocks = shape[0] * shape[1] / 32;
    let mut packed = Vec::with_capacity(blocks * Q8_BLOCK_BYTES);
    for b in 0..blocks {
        packed.extend_from_slice(&scales[2 * b..2 * b + 2]);
        packed.extend_from_slice(&qs[32 * b..32 * b + 32]);
    }
    let q = qtensor_from_ggml(GgmlDType::Q8_0, &packed, shape.to_vec(), &Device::Cpu)?;
    Ok(Stored::Q8(Arc::new(q)))
}

/// A copy of a Q8_0 tensor on `device`.
pub fn q8_on(q: &QTensor, device: &Device) -> Result<QTensor> {
    Ok(qtensor_from_ggml(
        GgmlDType::Q8_0,
        &q.data()?,
        q.shape().dims().to_vec(),
        device,
    )?)
}

/// A CPU Q8_0 tensor as f32 on the CPU, dequantised on rayon's pool: the same values as
/// candle's `QTensor::dequantize` (each value times its block's scale), which runs on one
/// thread.
pub fn q8_to_f32(q: &QTensor) -> candle_core::Result<Tensor> {
    use rayon::prelude::*;
    if q.dtype() != GgmlDType::Q8_0 {
        return q.dequantize(&Device::Cpu);
    }
    let data = q.data()?;
    let mut out = vec![0f32; q.shape().elem_count()];
    // 64 blocks a task: big enough to amortise the task, small enough to balance.
    out.par_chunks_mut(32 * 64)
        .zip(data.par_chunks(Q8_BLOCK_BYTES * 64))
        .for_each(|(dst, src)| {
            for (d, b) in dst
                .chunks_exact_mut(32)
                .zip(src.chunks_exact(Q8_BLOCK_BYTES))
            {
                let scale = f16::from_le_bytes([b[0], b[1]]).to_f32();
                for (v, &x) in d.iter_mut().zip(&b[2..]) {
                    *v = (x as i8) as f32 * scale;
                }
            }
        });
    Tensor::from_vec(out, q.shape().clone(), &Device::Cpu)
}

/// A Q8_0 `[rows, cols]` tensor widened to `[rows, width]` with zero blocks at the end of every
/// row (a zero scale and zero values): exact, the extra columns multiply zeros.
pub fn q8_pad_cols(q: &QTensor, width: usize) -> Result<QTensor> {
    let (rows, cols) = q.shape().dims2()?;
    debug_assert!(width >= cols && width.is_multiple_of(32) && cols % 32 == 0);
    let data = q.data()?;
    let row_bytes = cols / 32 * Q8_BLOCK_BYTES;
    let pad_bytes = (width - cols) / 32 * Q8_BLOCK_BYTES;
    let mut packed = Vec::with_capacity(rows * (row_bytes + pad_bytes));
    for row in data.chunks_exact(row_bytes) {
        packed.extend_from_slice(row);
        packed.resize(packed.len() + pad_bytes, 0);
    }
    Ok(qtensor_from_ggml(
        GgmlDType::Q8_0,
        &packed,
        vec![rows, width],
        &Device::Cpu,
    )?)
}

/// A dense tensor from little-endian bytes; bf16 becomes f32 (bf16 arithmetic is slow on CPUs).
fn dense_stored(bytes: &[u8], dtype: DType, shape: &[usize]) -> Result<Stored> {
    let t = Tensor::from_raw_buffer(bytes, dtype, shape, &Device::Cpu)?;
    Ok(Stored::Dense(if dtype == DType::BF16 {
        t.to_dtype(DType::F32)?
    } else {
        t
    }))
}

/// What `deserialize` makes of an encoded tensor, without the bytes of a whole file in between.
pub fn stored(enc: &Encoded) -> Result<Stored> {
    match enc {
        Encoded::F32(shape, b) => dense_stored(b, DType::F32, shape),
        Encoded::F16(shape, b) => dense_stored(b, DType::F16, shape),
        Encoded::Q8 { shape, qs, scales } => q8_stored(qs, scales, shape),
    }
}

/// Parses safetensors bytes into a store; `file` names the source in errors.
pub fn deserialize(file: &str, bytes: &[u8], upcast: bool) -> Result<Store> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| RuntimeError::File {
        path: file.to_string(),
        message: format!("not a valid safetensors file (truncated or corrupt?): {e}"),
    })?;
    let terr = |tensor: &str, message: String| RuntimeError::Tensor {
        file: file.to_string(),
        tensor: tensor.to_string(),
        message,
    };
    let mut tensors = BTreeMap::new();
    let names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    for name in &names {
        if name.ends_with(".scale")
            && names
                .iter()
                .any(|n| n == &format!("{}.q8", name.trim_end_matches(".scale")))
        {
            continue;
        }
        let view = st.tensor(name).map_err(|e| terr(name, e.to_string()))?;
        let shape = view.shape().to_vec();
        if let Some(base) = name.strip_suffix(".q8") {
            if view.dtype() != Dtype::I8 || shape.len() != 2 || shape[1] % 32 != 0 {
                return Err(terr(name, format!("int8 weight must be I8 [rows, cols] with cols a multiple of 32, got {:?} {shape:?}", view.dtype())));
            }
            let sname = format!("{base}.scale");
            let scale = st
                .tensor(&sname)
                .map_err(|_| terr(name, format!("int8 weight without its `{sname}`")))?;
            if scale.dtype() != Dtype::F16 || scale.shape() != [shape[0], shape[1] / 32] {
                return Err(terr(
                    &sname,
                    format!(
                        "expected F16 {:?}, got {:?} {:?}",
                        [shape[0], shape[1] / 32],
                        scale.dtype(),
                        scale.shape()
                    ),
                ));
            }
            tensors.insert(
                base.to_string(),
                q8_stored(view.data(), scale.data(), &shape)?,
            );
            continue;
        }
        let dtype = match view.dtype() {
            Dtype::F32 => DType::F32,
            Dtype::F16 => DType::F16,
            Dtype::BF16 => DType::BF16,
            other => {
                return Err(terr(
                    name,
                    format!("dtype {other:?} is not supported (F32, F16, BF16 or int8 pairs)"),
                ))
            }
        };
        tensors.insert(name.clone(), dense_stored(view.data(), dtype, &shape)?);
    }
    Ok(Store::File {
        file: file.to_string(),
        tensors,
        upcast,
    })
}

/// The precision a file was written at, from its metadata (files from elsewhere: by dtype).
pub fn file_precision(bytes: &[u8]) -> Option<Precision> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata()
        .as_ref()
        .and_then(|m| m.get("precision"))
        .and_then(|p| p.parse().ok())
}

/// All tensors of a store as f32 (int8 dequantised), by name.
pub fn dense_tensors(store: &Store) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    match store {
        Store::File { tensors, .. } => {
            for (n, s) in tensors {
                let t = match s {
                    Stored::Dense(t) => t.to_dtype(DType::F32)?,
                    Stored::Q8(q) => q.dequantize(&Device::Cpu)?,
                };
                out.insert(n.clone(), t);
            }
        }
        Store::Vars(_) => {
            for (n, v) in store.variables() {
                out.insert(n, v.as_tensor().clone());
            }
        }
    }
    Ok(out)
}
