//! Background work that must not delay a vehicle: threads at the scheduler's idle
//! priority. On a replica whose cores are busy with batches, such a thread runs in the
//! gaps (Linux still gives it a small share, so it is late rather than starved).

use std::io;

/// Puts the calling thread at the idle priority (`SCHED_IDLE`; Linux only).
pub fn background() -> io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: `param` is a valid `sched_param` for the call's duration; pid 0 is the
        // calling thread, whose policy is all this changes.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
        if rc != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        // `nice` is per process elsewhere: the whole server would go with it
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            "an idle priority per thread is Linux's",
        ))
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    #[test]
    fn a_background_thread_runs_at_idle_priority_and_others_do_not() {
        let policy = || {
            // SAFETY: reads the calling thread's policy.
            unsafe { libc::sched_getscheduler(0) }
        };
        let before = policy();
        let inside = std::thread::spawn(move || {
            super::background().expect("lowering one's own priority is always allowed");
            policy()
        })
        .join()
        .expect("the thread");
        assert_eq!(inside, libc::SCHED_IDLE);
        // the thread's alone: the caller keeps its own
        assert_eq!(policy(), before);
        assert_ne!(before, libc::SCHED_IDLE);
    }
}
