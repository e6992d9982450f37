//! Per-thread CPU settings for the inference thread.

/// Sets flush-to-zero and denormals-are-zero on the calling thread, so that denormal
/// intermediates never take a slow path and latency does not depend on the data: on x86-64
/// the MXCSR bits 15 (FTZ) and 6 (DAZ); on aarch64 FPCR bit 24 (FZ), which flushes denormal
/// inputs and outputs of the FP and NEON instructions alike. Returns whether the bits are
/// now set. No-op elsewhere. Never inlined: its inline assembly stays in one function
/// (rustc 1.95's LLVM crashed in its assembly printer when the block was inlined into the
/// worker pool's start-up).
#[inline(never)]
pub fn set_ftz_daz() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write the calling thread's SSE control register;
        // only the FTZ (bit 15) and DAZ (bit 6) flags are changed, which affect the
        // rounding of denormals, not memory safety.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
        }
        ftz_daz_enabled()
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: mrs/msr read and write the calling thread's floating-point control
        // register; only FZ (bit 24) is set, which affects the rounding of denormals, not
        // memory safety.
        unsafe {
            let mut fpcr: u64;
            std::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack));
            fpcr |= 1 << 24;
            std::arch::asm!("msr fpcr, {}", in(reg) fpcr, options(nomem, nostack));
        }
        ftz_daz_enabled()
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Whether FTZ and DAZ (aarch64: FZ) are set on the calling thread.
#[inline(never)]
pub fn ftz_daz_enabled() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr only stores the control register into `csr`.
        unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack)) };
        csr & ((1 << 15) | (1 << 6)) == (1 << 15) | (1 << 6)
    }
    #[cfg(target_arch = "aarch64")]
    {
        let fpcr: u64;
        // SAFETY: mrs only reads the floating-point control register.
        unsafe { std::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack)) };
        fpcr & (1 << 24) != 0
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Pins the calling thread to one CPU core.
pub fn pin_current_thread(core: usize) -> std::io::Result<()> {
    if core >= libc::CPU_SETSIZE as usize {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("core {core} out of range"),
        ));
    }
    // SAFETY: `set` is a plain bit set initialized by CPU_ZERO; sched_setaffinity reads
    // `size_of::<cpu_set_t>()` bytes from it for the calling thread (pid 0).
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(core, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Which build of a SIMD kernel runs (attention, linear layers, convolutions).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum KernelPath {
    Scalar,
    Avx2,
    Avx512,
    /// aarch64 Advanced SIMD (4 lanes, fused multiply-adds).
    Neon,
}

impl KernelPath {
    /// The widest path this CPU runs. AVX-512 can be ruled out for a whole process with the
    /// environment variable `NEXO_AVX512=0`, NEON with `NEXO_NEON=0` (read once), so that
    /// one binary can be measured both ways.
    pub fn detect() -> KernelPath {
        static WIDEST: std::sync::OnceLock<KernelPath> = std::sync::OnceLock::new();
        *WIDEST.get_or_init(|| {
            let off =
                |var: &str| matches!(std::env::var(var).as_deref(), Ok("0" | "off" | "false"));
            if uses_avx512() && !off("NEXO_AVX512") {
                KernelPath::Avx512
            } else if uses_avx2() {
                KernelPath::Avx2
            } else if uses_neon() && !off("NEXO_NEON") {
                KernelPath::Neon
            } else {
                KernelPath::Scalar
            }
        })
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        match self {
            KernelPath::Scalar => true,
            KernelPath::Avx2 => uses_avx2(),
            KernelPath::Avx512 => uses_avx512(),
            KernelPath::Neon => uses_neon(),
        }
    }

    /// Every path, narrowest first: what tests and benches filter with [`Self::supported`].
    /// (A function, not an associated constant: cbindgen would export the type for one.)
    pub fn all() -> [KernelPath; 4] {
        [
            KernelPath::Scalar,
            KernelPath::Avx2,
            KernelPath::Avx512,
            KernelPath::Neon,
        ]
    }

    /// The name the runtime reports (`kernel_path`).
    pub fn name(self) -> &'static str {
        match self {
            KernelPath::Scalar => "scalar",
            KernelPath::Avx2 => "avx2",
            KernelPath::Avx512 => "avx512",
            KernelPath::Neon => "neon",
        }
    }
}

/// Whether the NEON kernels run on this machine (Advanced SIMD is part of every aarch64
/// Linux target, so this is `true` there and `false` elsewhere).
#[inline]
pub fn uses_neon() -> bool {
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("neon")
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}

/// Whether the aarch64 dot-product instructions (`sdot`/`udot`, FEAT_DotProd) are present.
#[inline]
pub fn uses_dotprod() -> bool {
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("dotprod")
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}

/// Whether the AVX-512 kernels can run on this machine (AVX-512F besides AVX2+FMA).
#[inline]
pub fn uses_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        uses_avx2() && std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this machine has AVX-512 VNNI (`vpdpbusd`).
#[inline]
pub fn uses_avx512_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this machine has AVX-512 BF16 (`vdpbf16ps`, `vcvtne2ps2bf16`).
#[inline]
pub fn uses_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2+FMA kernels run on this machine.
#[inline]
pub fn uses_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The cores this process may run on (its affinity mask), ascending.
pub fn allowed_cores() -> Vec<usize> {
    // SAFETY: `set` is a plain bit set filled by sched_getaffinity for the calling thread
    // (pid 0) with `size_of::<cpu_set_t>()` bytes; CPU_ISSET only reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            let n = std::thread::available_parallelism().map_or(1, |n| n.get());
            return (0..n).collect();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// CPU time consumed by the calling thread, nanoseconds (CLOCK_THREAD_CPUTIME_ID).
pub fn thread_cpu_ns() -> u64 {
    clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// The CPU-time clock of another thread of this process (`pthread_getcpuclockid`), read
/// with [`clock_ns`]; `None` when the system has none.
pub fn thread_cpu_clock(thread: libc::pthread_t) -> Option<libc::clockid_t> {
    let mut id: libc::clockid_t = 0;
    // SAFETY: `thread` is a live thread of this process (the caller keeps its handle);
    // `id` is a valid out-pointer.
    let rc = unsafe { libc::pthread_getcpuclockid(thread, &mut id) };
    (rc == 0).then_some(id)
}

/// Reads a clock, nanoseconds (0 if it cannot be read).
pub fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; an invalid clock id makes the call fail, not UB.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
