//! Row kernel for the depth map's resampler (native-size output): `acc += w · src` over
//! contiguous rows. The same scalar loop is compiled twice — for the baseline target and
//! with AVX2+FMA enabled — and the wide version is chosen at run time when the CPU has it
//! (the crate is built for generic x86-64, which would otherwise stop at SSE2). Results are identical to the last bit only
//! within one dispatch choice; the choice is fixed per machine, so output stays
//! deterministic on it.

#[inline(always)]
fn axpy_f32_body(acc: &mut [f32], src: &[f32], w: f32) {
    for (a, &p) in acc.iter_mut().zip(src) {
        *a += w * p;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn axpy_f32_avx2(acc: &mut [f32], src: &[f32], w: f32) {
    axpy_f32_body(acc, src, w)
}

#[inline]
fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `acc[i] += w · src[i]` for f32 sources.
#[inline]
pub fn axpy_f32(acc: &mut [f32], src: &[f32], w: f32) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above).
        return unsafe { axpy_f32_avx2(acc, src, w) };
    }
    axpy_f32_body(acc, src, w)
}

/// Whether the AVX2+FMA versions are in use on this machine.
pub fn uses_avx2() -> bool {
    wide()
}
