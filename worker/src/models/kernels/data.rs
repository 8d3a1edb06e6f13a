//! Access to a CPU tensor's f32 data from inside a custom op, and new tensors from
//! buffers: the only places the kernels touch candle's storage.

use super::*;

pub(super) fn cpu_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input only")))?;
    Ok(&data[start..end])
}

/// Runs `f` on the contiguous f32 data of a CPU tensor.
pub(super) fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("fused kernels run on the CPU only");
    };
    Ok(f(cpu_f32(cpu, layout, "kernel")?))
}

/// Runs `f` on the f32 data of several contiguous CPU tensors at once.
pub(super) fn with_all_data<R, const N: usize>(
    ts: [&Tensor; N],
    f: impl FnOnce([&[f32]; N]) -> R,
) -> Result<R> {
    let held: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut data: [&[f32]; N] = [&[]; N];
    for (d, (storage, layout)) in data.iter_mut().zip(&held) {
        let Storage::Cpu(cpu) = &**storage else {
            candle_core::bail!("fused kernels run on the CPU only");
        };
        *d = cpu_f32(cpu, layout, "kernel")?;
    }
    Ok(f(data))
}

pub(super) fn tensor(v: Vec<f32>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())
}

/// Whether the fused kernels apply: f32 on the CPU.
pub fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Rows handed to one rayon task by the row-wise kernels.
pub(super) fn rows_per_task(width: usize) -> usize {
    (16384 / width.max(1)).max(1)
}

pub(super) fn cpu_f32_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous tensors only")))?;
    Ok(&mut data[start..end])
}
