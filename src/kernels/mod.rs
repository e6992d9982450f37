//! Low-level CPU control and kernels (the only place besides the allocator, FFI and IPC
//! where `unsafe` appears).

/// Expands `$tile::<R>(args)` for the runtime row count `$rows` among the listed values
/// (the register-tile kernels are generic over their row count).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! with_rows {
    ($rows:expr, $tile:ident, $args:tt, [$($r:literal),*]) => {
        match $rows {
            $($r => $tile::<$r> $args,)*
            _ => {}
        }
    };
    // A tile with one more const parameter after the row count.
    ($rows:expr, $tile:ident :: <_, $c:tt>, $args:tt, [$($r:literal),*]) => {
        match $rows {
            $($r => $tile::<$r, $c> $args,)*
            _ => {}
        }
    };
}

pub mod anchor_bias;
pub mod anchor_prior;
pub mod attention;
pub mod conv_int8;
pub mod cpu;
pub mod deconv;
pub mod depth_to_space;
pub mod depthwise;
pub mod elementwise;
pub mod expf;
pub mod layer_norm;
pub mod lens_project;
pub mod linear;
pub mod linear_int8;
pub mod map_chain;
pub mod plane_deconv;
pub mod pointwise;
pub mod resample;
pub mod tent_sample;
pub mod unfold;
pub mod workers;

/// An f32 tensor of `shape` whose elements are unspecified until written, for an operator
/// that writes every element of its output before the tensor leaves it (what tract's own
/// ops do): it saves zeroing megabytes per call on one thread. Every caller in nexo's ops
/// writes the whole output (their tests compare it element by element).
pub fn output_for_overwrite(
    shape: &[usize],
) -> tract_onnx::prelude::TractResult<tract_onnx::prelude::Tensor> {
    // SAFETY: f32 has no invalid bit patterns, the memory comes from the allocator (the
    // prefaulted pool in the frame loop), and the callers overwrite every element before
    // anything reads the tensor.
    unsafe { tract_onnx::prelude::Tensor::uninitialized::<f32>(shape) }
}
