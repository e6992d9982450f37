//! Low-level CPU control and kernels (the only place besides the allocator, FFI and IPC
//! where `unsafe` appears).

pub mod anchor_prior;
pub mod attention;
pub mod cpu;
pub mod linear;
pub mod pointwise;
pub mod rows;
pub mod unfold;
pub mod workers;
