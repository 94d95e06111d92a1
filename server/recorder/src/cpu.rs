//! CPU time of the calling thread and of the process (`clock_gettime`, nanosecond
//! resolution; `/proc/.../schedstat` only advances at scheduler ticks).

use nix::sys::time::TimeValLike;
use nix::time::ClockId;

fn clock_ns(clock: ClockId) -> Option<u64> {
    clock.now().ok().map(|t| t.num_nanoseconds().max(0) as u64)
}

/// CPU time consumed by the calling thread so far, nanoseconds.
pub fn thread_cpu_ns() -> Option<u64> {
    clock_ns(ClockId::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time consumed by the whole process so far, nanoseconds.
pub fn process_cpu_ns() -> Option<u64> {
    clock_ns(ClockId::CLOCK_PROCESS_CPUTIME_ID)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_cpu_time_counts_work_not_sleep() {
        let before = thread_cpu_ns().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(50));
        let slept = thread_cpu_ns().unwrap() - before;
        let mut x = 0u64;
        for i in 0..20_000_000u64 {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(i));
        }
        std::hint::black_box(x);
        let worked = thread_cpu_ns().unwrap() - before - slept;
        assert!(slept < 20_000_000, "sleeping used {slept} ns");
        assert!(worked > 1_000_000, "20 M multiply-adds used {worked} ns");
        assert!(process_cpu_ns().unwrap() >= worked);
    }
}
