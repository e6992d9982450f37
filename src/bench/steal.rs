//! The hypervisor's share of this machine's CPUs over a run: `/proc/stat`'s steal time, the
//! ticks a virtual CPU was ready to run while the host ran something else. On a shared VM it
//! moves a 2-thread figure more than any change to nexo does (docs/performance.md, lever 5c),
//! so the bench records it beside the figures it may have moved.

/// The machine's CPU ticks since boot, summed over its CPUs (`/proc/stat`'s `cpu` line).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuTicks {
    /// user, nice, system, idle, iowait, irq, softirq and steal: every tick of the CPUs.
    pub total: u64,
    pub steal: u64,
}

/// Reads the ticks now; `None` where `/proc/stat` is absent or reads otherwise (not Linux,
/// a kernel without steal accounting).
pub fn read() -> Option<CpuTicks> {
    parse(&std::fs::read_to_string("/proc/stat").ok()?)
}

fn parse(stat: &str) -> Option<CpuTicks> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    let fields: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .take(8)
        .map(|f| f.parse().ok())
        .collect::<Option<_>>()?;
    if fields.len() < 8 {
        return None;
    }
    Some(CpuTicks {
        total: fields.iter().sum(),
        steal: fields[7],
    })
}

/// The share of all CPU ticks between `a` and `b` that the host took (0 .. 1); `None` when
/// no tick passed or the counters went backwards.
pub fn fraction(a: CpuTicks, b: CpuTicks) -> Option<f64> {
    let total = b.total.checked_sub(a.total)?;
    let steal = b.steal.checked_sub(a.steal)?;
    (total > 0).then(|| steal as f64 / total as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_line_gives_all_ticks_and_the_stolen_ones() {
        let stat = "cpu  100 5 50 800 10 1 2 32 0 0\ncpu0 50 2 25 400 5 0 1 16 0 0\nintr 1\n";
        let t = parse(stat).unwrap();
        assert_eq!(
            t,
            CpuTicks {
                total: 1000,
                steal: 32
            }
        );
        let later = CpuTicks {
            total: 1400,
            steal: 72,
        };
        assert_eq!(fraction(t, later), Some(0.1));
        assert_eq!(fraction(later, t), None);
        assert_eq!(fraction(t, t), None);
        // A kernel whose line stops before the steal field is not read as zero steal.
        assert_eq!(parse("cpu  100 5 50 800 10 1 2\n"), None);
        assert_eq!(parse("intr 1\n"), None);
    }
}
