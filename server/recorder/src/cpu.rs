//! CPU time of the calling thread, from Linux's `/proc/thread-self` (no unsafe code).

/// CPU time consumed by the calling thread so far, nanoseconds; `None` off Linux.
///
/// `schedstat` gives nanoseconds; `stat` (user + system clock ticks, assumed 100 Hz)
/// is the fallback on kernels without schedstats.
pub fn thread_cpu_ns() -> Option<u64> {
    if let Ok(text) = std::fs::read_to_string("/proc/thread-self/schedstat")
        && let Some(ns) = text.split_whitespace().next().and_then(|v| v.parse().ok())
    {
        return Some(ns);
    }
    ticks_ns(&std::fs::read_to_string("/proc/thread-self/stat").ok()?)
}

/// CPU time consumed by the whole process so far, nanoseconds; `None` off Linux.
pub fn process_cpu_ns() -> Option<u64> {
    ticks_ns(&std::fs::read_to_string("/proc/self/stat").ok()?)
}

fn ticks_ns(stat: &str) -> Option<u64> {
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: u64 = fields.get(11)?.parse().ok()?;
    let stime: u64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) * 10_000_000)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_cpu_time_grows_with_work() {
        let before = thread_cpu_ns().unwrap();
        let mut x = 0u64;
        for i in 0..50_000_000u64 {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(i));
        }
        std::hint::black_box(x);
        let after = thread_cpu_ns().unwrap();
        assert!(after > before, "{before} -> {after}");
        assert!(process_cpu_ns().unwrap() > 0 || after - before < 20_000_000);
    }
}
