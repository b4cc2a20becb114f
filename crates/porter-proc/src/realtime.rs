//! Real-time scheduling from `[realtime.<process>]` (porter_config::ProcessRealtime): policy and
//! priority (sched_setscheduler), CPU affinity (sched_setaffinity), locked memory (mlockall).
//!
//! Each refusal is a warning and the process runs on: a development machine, a container or a
//! unit without `LimitRTPRIO=` must still run the stack, only without the latency guarantee.
//! The log line says what the process actually got, read back from the kernel.

use porter_config::{ProcessRealtime, SchedPolicy};

/// `[realtime.<process>]` of `cfg` applied ([`apply`]); `None` for a process without a
/// table. A process calls it once, after its start-up (configuration, core, iceoryx2 ports,
/// solver set-up) and just before its loop: start-up work at a real-time priority would
/// starve the loops of lower-priority processes already running on the same CPU. Measured on
/// the vcan rig (one emulated core): control's 59 ms start-up at FIFO 70 kept the watchdog
/// (FIFO 60) from publishing its safety state past the state's deadline, and canio latched a
/// quick stop (`safety-state-stale`) that nothing resets at start-up.
pub fn enter(process: &str, cfg: &porter_config::Config) -> Option<Granted> {
    cfg.realtime.of(process).map(|rt| apply(process, rt))
}

/// What the kernel granted, read back after applying.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Granted {
    pub policy: SchedPolicy,
    pub priority: u32,
    /// The CPUs this process may run on now.
    pub cpus: Vec<u32>,
    pub memory_locked: bool,
    /// The kernel is PREEMPT_RT (`/sys/kernel/realtime` = 1).
    pub preempt_rt: bool,
    /// One entry per setting the kernel refused, with the reason.
    pub refused: Vec<String>,
}

/// Applies `want` to the calling process (all its threads created later inherit it) and logs
/// the result: info when everything was granted, a warning per refusal.
pub fn apply(process: &str, want: &ProcessRealtime) -> Granted {
    let mut refused = Vec::new();
    let preempt_rt = std::fs::read_to_string("/sys/kernel/realtime").is_ok_and(|s| s.trim() == "1");
    if !want.cpus.is_empty() {
        // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET stays in bounds (< 1024,
        // validated by porter-config).
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &cpu in &want.cpus {
                libc::CPU_SET(cpu as usize, &mut set);
            }
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if r != 0 {
            refused.push(format!(
                "CPU affinity {:?}: {}",
                want.cpus,
                std::io::Error::last_os_error()
            ));
        }
    }
    if want.lock_memory {
        // SAFETY: plain syscall.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            refused.push(format!(
                "mlockall: {} (raise RLIMIT_MEMLOCK: LimitMEMLOCK=infinity in the unit)",
                std::io::Error::last_os_error()
            ));
        }
    }
    let policy = match want.policy {
        SchedPolicy::Other => libc::SCHED_OTHER,
        SchedPolicy::Fifo => libc::SCHED_FIFO,
        SchedPolicy::Rr => libc::SCHED_RR,
    };
    let param = libc::sched_param {
        sched_priority: want.priority as i32,
    };
    // SAFETY: plain syscall with a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, policy, &param) } != 0 {
        refused.push(format!(
            "{:?} priority {}: {} (needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {}: LimitRTPRIO= in the unit)",
            want.policy,
            want.priority,
            std::io::Error::last_os_error(),
            want.priority
        ));
    }
    let granted = Granted {
        policy: current_policy(),
        priority: current_priority(),
        cpus: current_cpus(),
        memory_locked: want.lock_memory && !refused.iter().any(|r| r.starts_with("mlockall")),
        preempt_rt,
        refused,
    };
    log(process, want, &granted);
    granted
}

fn log(process: &str, want: &ProcessRealtime, got: &Granted) {
    for r in &got.refused {
        tracing::warn!(process, refused = %r, "real-time setting refused; running without it");
    }
    let wants_rt = want.policy != SchedPolicy::Other;
    if wants_rt && !got.preempt_rt {
        tracing::warn!(
            process,
            "not a PREEMPT_RT kernel: real-time priorities apply, but latencies are not bounded"
        );
    }
    tracing::info!(
        process,
        policy = ?got.policy,
        priority = got.priority,
        cpus = ?got.cpus,
        memory_locked = got.memory_locked,
        preempt_rt = got.preempt_rt,
        "scheduling"
    );
}

fn current_policy() -> SchedPolicy {
    // SAFETY: plain syscall.
    match unsafe { libc::sched_getscheduler(0) } & !libc::SCHED_RESET_ON_FORK {
        libc::SCHED_FIFO => SchedPolicy::Fifo,
        libc::SCHED_RR => SchedPolicy::Rr,
        _ => SchedPolicy::Other,
    }
}

fn current_priority() -> u32 {
    let mut p = libc::sched_param { sched_priority: 0 };
    // SAFETY: writes one sched_param.
    unsafe { libc::sched_getparam(0, &mut p) };
    p.sched_priority.max(0) as u32
}

fn current_cpus() -> Vec<u32> {
    // SAFETY: a zeroed cpu_set_t filled by the kernel; CPU_ISSET in bounds.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..1024u32)
            .filter(|&c| libc::CPU_ISSET(c as usize, &set))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SCHED_OTHER with affinity to a CPU we already have is always granted and read back.
    #[test]
    fn a_normal_policy_and_a_held_cpu_are_granted() {
        let cpu = current_cpus()[0];
        let g = apply(
            "test",
            &ProcessRealtime {
                policy: SchedPolicy::Other,
                priority: 0,
                cpus: vec![cpu],
                lock_memory: false,
            },
        );
        assert_eq!(g.refused, Vec::<String>::new());
        assert_eq!(
            (g.policy, g.priority, g.cpus),
            (SchedPolicy::Other, 0, vec![cpu])
        );
    }

    /// An impossible affinity is refused with the reason, not a panic, and the rest applies.
    #[test]
    fn a_refusal_is_reported_and_the_process_runs_on() {
        let before = current_cpus();
        let g = apply(
            "test",
            &ProcessRealtime {
                policy: SchedPolicy::Other,
                priority: 0,
                cpus: vec![1023],
                lock_memory: false,
            },
        );
        assert_eq!(g.refused.len(), 1, "{:?}", g.refused);
        assert!(
            g.refused[0].contains("CPU affinity [1023]"),
            "{:?}",
            g.refused
        );
        assert_eq!(g.cpus, before, "the affinity is unchanged");
        assert_eq!(g.policy, SchedPolicy::Other);
    }
}
