//! Scheduling of the lab's threads: the control loop first.
//!
//! The loop's thread asks for `SCHED_FIFO` at [`LOOP_PRIORITY`]; the workers that run
//! networks beside it (slip, policy) for `SCHED_FIFO` at [`WORKER_PRIORITY`], below the loop
//! and above every ordinary thread (the API, the map hub, a browser on the same machine), so
//! that a busy machine delays them, not the loop. Where the OS refuses (no `CAP_SYS_NICE`, an
//! `RLIMIT_RTPRIO` of 0, another OS) the thread keeps its normal priority and the log says so:
//! the lab still runs, with the loop's timing then at the mercy of the machine's load.

use thread_priority::{
    NormalThreadSchedulePolicy, RealtimeThreadSchedulePolicy, ThreadPriority,
    ThreadPriorityOsValue, ThreadPriorityValue, ThreadSchedulePolicy,
    set_thread_priority_and_policy, thread_native_id,
};

/// Real-time priority of the control loop's thread (`SCHED_FIFO`, 1..99 on Linux).
pub const LOOP_PRIORITY: u8 = 60;
/// Real-time priority of the inference workers (slip, policy): below the loop.
pub const WORKER_PRIORITY: u8 = 30;

/// What a thread runs as, for the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThreadRole {
    /// The control loop.
    ControlLoop,
    /// A worker beside the loop, named for the log (`slip`, `policy`).
    Worker(&'static str),
}

impl ThreadRole {
    fn priority(self) -> u8 {
        match self {
            ThreadRole::ControlLoop => LOOP_PRIORITY,
            ThreadRole::Worker(_) => WORKER_PRIORITY,
        }
    }

    fn describe(self) -> String {
        match self {
            ThreadRole::ControlLoop => "control loop".to_owned(),
            ThreadRole::Worker(name) => format!("{name} worker"),
        }
    }
}

/// A normal-priority thread's stretches holding a lock the loop also takes, run at
/// [`WORKER_PRIORITY`] (a priority ceiling): `SCHED_FIFO` threads of one priority do not
/// preempt each other, so no worker can stop the thread while it holds the lock and leave the
/// loop waiting for as long as the worker runs. Quiet, and once the OS refuses real-time
/// priority (logged once) it stops asking.
#[derive(Debug, Default)]
pub struct LockCeiling {
    refused: bool,
    raised: bool,
}

impl LockCeiling {
    /// Raises the calling thread to the ceiling.
    pub fn raise(&mut self) {
        if self.refused {
            return;
        }
        match set_fifo(WORKER_PRIORITY) {
            Ok(()) => self.raised = true,
            Err(reason) => {
                self.refused = true;
                tracing::warn!(
                    "capture thread: the OS refused real-time priority while it holds the sim \
                     world's lock ({reason}); a busy worker can then delay the loop"
                );
            }
        }
    }

    /// Back to normal priority, if raised.
    pub fn lower(&mut self) {
        if !self.raised {
            return;
        }
        self.raised = false;
        let normal = set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Os(ThreadPriorityOsValue::default()),
            ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other),
        );
        if let Err(error) = normal {
            self.refused = true;
            tracing::warn!("capture thread: cannot return to normal priority ({error})");
        }
    }
}

fn set_fifo(priority: u8) -> Result<(), String> {
    ThreadPriorityValue::try_from(priority)
        .map_err(|reason| reason.to_string())
        .and_then(|value| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|error| error.to_string())
        })
}

/// Puts the calling thread on `SCHED_FIFO` at its role's priority. Answers whether it took;
/// logs either way (a refusal as a warning naming the reason).
pub fn use_realtime_priority(role: ThreadRole) -> bool {
    let priority = role.priority();
    match set_fifo(priority) {
        Ok(()) => {
            tracing::info!(
                "{} thread: real-time priority (SCHED_FIFO {priority})",
                role.describe()
            );
            true
        }
        Err(reason) => {
            tracing::warn!(
                "{} thread: the OS refused real-time priority ({reason}); it runs at normal \
                 priority, so other load on this machine can delay it",
                role.describe()
            );
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ceiling_raises_the_thread_to_the_workers_level_and_back() {
        std::thread::spawn(|| {
            let policy = || thread_priority::thread_schedule_policy().expect("policy");
            let normal = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other);
            assert_eq!(policy(), normal);
            let mut ceiling = LockCeiling::default();
            ceiling.raise();
            if ceiling.refused {
                // No CAP_SYS_NICE / RLIMIT_RTPRIO here: the thread stays as it was.
                assert_eq!(policy(), normal);
            } else {
                assert_eq!(
                    policy(),
                    ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo)
                );
            }
            ceiling.lower();
            assert_eq!(policy(), normal);
            assert!(!ceiling.raised);
        })
        .join()
        .expect("the test thread");
    }
}
