//! The engine's own candle operations, where candle 0.11's general ones cost too much on a
//! backbone tail (see each file): a depthwise convolution, a clamp (ONNX Clip and ReLU), a per-channel bias. Each
//! has a forward kernel and a backward pass of more such kernels; the tests check them
//! against candle's general operations and central finite differences.

pub mod bias;
pub mod clamp;
pub mod depthwise;

use candle_core::{CpuStorage, Error, Layout, Result, WithDType};

/// The values of a contiguous operand of the operation `op`.
fn contiguous<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [T]> {
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::msg(format!("{op}: operands must be contiguous")))?;
    Ok(&s.as_slice::<T>()?[start..end])
}

#[cfg(test)]
mod tests;
