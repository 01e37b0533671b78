//! The OS interface of the real-time control thread: clocks, absolute sleeps, and the one-time
//! real-time setup of the thread (SCHED_FIFO, `mlockall`, timer slack, CPU affinity, stack
//! prefaulting).
//!
//! Why a dedicated thread and `clock_nanosleep` instead of an async timer: tokio's timer wheel
//! has 1 ms resolution (and a wakeup also waits for a free worker thread), which is too coarse and
//! too jittery for a controller whose period is a few milliseconds. The control loop therefore runs
//! on its own OS thread and sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, …)`,
//! which is backed by high-resolution timers. It sleeps *until* an absolute deadline rather than
//! *for* "period − elapsed": the time spent computing and the wakeup latency then never
//! accumulate, so the period does not drift (the grid itself is kept by
//! `deadline::Schedule`).
//!
//! The per-tick functions ([`monotonic_now_ns`], [`sleep_until_ns`], [`realtime_now_unix_ns`])
//! make no allocation, take no lock and do not log. The setup functions are called once, at the
//! start of the control thread, and report each refusal as an [`RtError`] that says what was
//! refused and the usual fix; [`RtOptions::apply_to_current_thread`] applies a whole configuration
//! and the caller turns a failure into a startup error.
//!
//! All setup functions act on the *calling thread* (scheduling policy, affinity and timer slack
//! are per-thread on Linux and inherited by threads it spawns later), except [`lock_memory`],
//! which locks the whole process.

use std::ffi::CStr;
use std::fmt;
use std::mem::MaybeUninit;

use serde::{Deserialize, Serialize};

use crate::core::config::Validator;

const NS_PER_SEC: u64 = 1_000_000_000;

/// Reads `clock` as nanoseconds (negative times, before the clock's epoch, read as 0).
fn clock_now_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = MaybeUninit::<libc::timespec>::uninit();
    // SAFETY: `ts` points to writable memory for one `timespec`, which clock_gettime fills.
    let rc = unsafe { libc::clock_gettime(clock, ts.as_mut_ptr()) };
    // Only EINVAL (unknown clock) or EFAULT (bad pointer) can fail, neither possible here.
    assert_eq!(rc, 0, "clock_gettime({clock}) failed");
    // SAFETY: clock_gettime succeeded, so it initialised `ts`.
    let ts = unsafe { ts.assume_init() };
    let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
    secs.saturating_mul(NS_PER_SEC).saturating_add(nanos)
}

/// Return the allocator's free memory to the system (glibc's `malloc_trim(0)`: the top of
/// each heap and the free pages inside them); nothing elsewhere. Off the real-time thread.
pub fn give_free_memory_back() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim has no preconditions; it takes the allocator's own locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Raise this process's soft limit of open files to its hard limit (at most 65536): the
/// HTTP endpoint and the control socket may hold up to 1024 connections each
/// (`http.max_connections`, `control_socket.max_connections`), beyond the soft limit of 1024
/// systemd and most shells start a process with. The daemons use no `select(2)`, for which
/// the soft limit stays 1024 by convention. The limit now.
pub fn raise_open_files_limit() -> u64 {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes the struct it is given.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } != 0 {
        return 0;
    }
    let want = r.rlim_max.min(65536);
    if r.rlim_cur < want {
        let raised = libc::rlimit { rlim_cur: want, rlim_max: r.rlim_max };
        // SAFETY: setrlimit reads the struct it is given.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            return want;
        }
    }
    r.rlim_cur
}

/// Nanoseconds on `CLOCK_MONOTONIC`: the clock of all deadlines (never jumps, unaffected by NTP
/// steps or `date -s`). The origin is arbitrary (boot on Linux); compare, don't display.
pub fn monotonic_now_ns() -> u64 {
    clock_now_ns(libc::CLOCK_MONOTONIC)
}

/// CPU time the calling thread has used, ns (`CLOCK_THREAD_CPUTIME_ID`: a system call, not
/// the vDSO; for snapshots, not for every tick).
pub fn thread_cpu_time_ns() -> u64 {
    clock_now_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// Nanoseconds since the Unix epoch on `CLOCK_REALTIME`: wall-clock time, which can jump. Only
/// for the protocol's informational send stamp, never for scheduling.
pub fn realtime_now_unix_ns() -> u64 {
    clock_now_ns(libc::CLOCK_REALTIME)
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (a [`monotonic_now_ns`] value), with
/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, …)`. Returns at once if the deadline has
/// passed; a signal interrupting the sleep (`EINTR`) just resumes it, towards the same absolute
/// deadline. Returns no earlier than the deadline; how much later is the wakeup latency.
pub fn sleep_until_ns(deadline_ns: u64) {
    if monotonic_now_ns() >= deadline_ns {
        return;
    }
    let deadline = libc::timespec {
        tv_sec: libc::time_t::try_from(deadline_ns / NS_PER_SEC).unwrap_or(libc::time_t::MAX),
        // < 1e9, fits any c_long.
        tv_nsec: (deadline_ns % NS_PER_SEC) as libc::c_long,
    };
    loop {
        // SAFETY: `deadline` is a valid timespec for the duration of the call; the remaining-time
        // pointer may be null (and is unused with TIMER_ABSTIME).
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &deadline,
                std::ptr::null_mut(),
            )
        };
        // clock_nanosleep returns the error number itself (it does not set errno). Besides EINTR,
        // only EINVAL/EFAULT exist, impossible with this clock and a normalised timespec.
        if rc != libc::EINTR {
            debug_assert_eq!(rc, 0, "clock_nanosleep failed");
            return;
        }
    }
}

/// Sleeps until `spin_ns` before `deadline_ns`, then busy-waits on `CLOCK_MONOTONIC` until
/// the deadline itself (`spin_ns` = 0: [`sleep_until_ns`] alone). A wakeup latency shorter
/// than `spin_ns` is then hidden; the price is the spin, about `spin_ns` of CPU per call.
/// Returns false when the early wakeup came at or after the deadline (the spin window was
/// shorter than the wakeup latency), true otherwise. Returns no earlier than the deadline.
pub fn sleep_until_ns_spinning(deadline_ns: u64, spin_ns: u64) -> bool {
    if spin_ns == 0 {
        sleep_until_ns(deadline_ns);
        return true;
    }
    sleep_until_ns(deadline_ns.saturating_sub(spin_ns));
    if monotonic_now_ns() >= deadline_ns {
        return false;
    }
    while monotonic_now_ns() < deadline_ns {
        std::hint::spin_loop();
    }
    true
}

/// The PM QoS device of the CPUs' wake-up latency limit.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

/// Asks the kernel to keep every CPU's idle-state exit latency at or below `us` µs (PM QoS,
/// [`CPU_DMA_LATENCY`]), for as long as the returned file stays open: the request ends when
/// it is closed, also when the process dies. 0 keeps idle CPUs out of every idle state with an
/// exit latency (a VM's idle vCPUs then poll instead of halting, so the host sees them busy:
/// docs/PERFORMANCE.md). It is
/// machine-wide, as cyclictest's own default. The request is the 32-bit binary value the
/// device takes.
pub fn hold_cpu_dma_latency(us: u32) -> Result<std::fs::File, RtError> {
    use std::io::Write;
    let errno = |e: std::io::Error| RtError::CpuDmaLatency {
        us,
        errno: Errno(e.raw_os_error().unwrap_or(libc::EIO)),
    };
    let value =
        i32::try_from(us).map_err(|_| RtError::CpuDmaLatency { us, errno: Errno(libc::EINVAL) })?;
    let mut f = std::fs::OpenOptions::new().write(true).open(CPU_DMA_LATENCY).map_err(errno)?;
    f.write_all(&value.to_ne_bytes()).map_err(errno)?;
    Ok(f)
}

/// An OS error number. Displays as the `strerror` text followed by the symbolic name, e.g.
/// `Operation not permitted (EPERM)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Errno(pub i32);

impl Errno {
    /// The calling thread's current `errno`.
    fn last() -> Self {
        Self(std::io::Error::last_os_error().raw_os_error().unwrap_or(0))
    }

    /// The symbolic name (`"EPERM"`) of the common error numbers, `None` for others.
    pub const fn name(self) -> Option<&'static str> {
        Some(match self.0 {
            libc::EPERM => "EPERM",
            libc::ENOENT => "ENOENT",
            libc::ESRCH => "ESRCH",
            libc::EINTR => "EINTR",
            libc::EIO => "EIO",
            libc::E2BIG => "E2BIG",
            libc::EAGAIN => "EAGAIN",
            libc::ENOMEM => "ENOMEM",
            libc::EACCES => "EACCES",
            libc::EFAULT => "EFAULT",
            libc::EBUSY => "EBUSY",
            libc::EINVAL => "EINVAL",
            libc::ENOSYS => "ENOSYS",
            libc::ENOTSUP => "ENOTSUP",
            _ => return None,
        })
    }

    /// The same error as a [`std::io::Error`].
    pub fn to_io_error(self) -> std::io::Error {
        std::io::Error::from_raw_os_error(self.0)
    }
}

impl fmt::Display for Errno {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut buf = [0u8; 128];
        // SAFETY: `buf` is valid for writes of `buf.len()` bytes; the XSI strerror_r (which libc
        // links on glibc and musl) writes a NUL-terminated message of at most that many bytes.
        let rc = unsafe { libc::strerror_r(self.0, buf.as_mut_ptr().cast(), buf.len()) };
        let text = match rc {
            0 => CStr::from_bytes_until_nul(&buf).ok().and_then(|s| s.to_str().ok()),
            _ => None,
        };
        f.write_str(text.unwrap_or("Unknown error"))?;
        match self.name() {
            Some(name) => write!(f, " ({name})"),
            None => write!(f, " (errno {})", self.0),
        }
    }
}

/// A real-time setup step that the OS (or the arguments) refused.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The requested SCHED_FIFO priority is outside the range the kernel accepts.
    #[error(
        "SCHED_FIFO priority {priority} is out of range: the allowed range is {min}..={max} \
         (higher preempts lower)"
    )]
    FifoPriorityOutOfRange {
        /// The priority asked for.
        priority: i32,
        /// `sched_get_priority_min(SCHED_FIFO)`.
        min: i32,
        /// `sched_get_priority_max(SCHED_FIFO)`.
        max: i32,
    },
    /// `sched_get_priority_min/max(SCHED_FIFO)` failed: the kernel lacks real-time scheduling.
    #[error(
        "cannot query the SCHED_FIFO priority range: {errno}: this kernel does not support real-time scheduling"
    )]
    FifoPriorityRange {
        /// The error number.
        errno: Errno,
    },
    /// `pthread_setschedparam(SCHED_FIFO)` was refused for the calling thread.
    #[error("SCHED_FIFO priority {priority} refused: {errno}: {}", fifo_hint(*.errno))]
    Fifo {
        /// The priority asked for.
        priority: i32,
        /// The error number.
        errno: Errno,
    },
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` was refused.
    #[error(
        "mlockall(MCL_CURRENT | MCL_FUTURE) refused: {errno}: raise LimitMEMLOCK= / \
         RLIMIT_MEMLOCK (e.g. LimitMEMLOCK=infinity) or grant CAP_IPC_LOCK"
    )]
    LockMemory {
        /// The error number.
        errno: Errno,
    },
    /// The timer slack is 0 (which `PR_SET_TIMERSLACK` would take as "reset") or above ~4.3 s.
    #[error(
        "timer slack of {ns} ns is not valid: use 1..=4294967295 (1 for the smallest slack; 0 would \
         make PR_SET_TIMERSLACK reset it to the default, normally 50 us)"
    )]
    InvalidTimerSlack {
        /// The slack asked for, in ns.
        ns: u64,
    },
    /// `prctl(PR_SET_TIMERSLACK)` was refused.
    #[error(
        "prctl(PR_SET_TIMERSLACK, {ns}) refused: {errno}: the kernel rejected the timer slack value"
    )]
    TimerSlack {
        /// The slack asked for, in ns.
        ns: u64,
        /// The error number.
        errno: Errno,
    },
    /// The CPU affinity list is empty.
    #[error("CPU affinity list is empty: name at least one CPU, or leave the affinity unset")]
    EmptyCpuList,
    /// A CPU number in the affinity list does not exist on this machine.
    #[error(
        "CPU {cpu} does not exist: this machine has {configured} configured CPUs, numbered \
         0..={}", .configured.saturating_sub(1)
    )]
    CpuOutOfRange {
        /// The offending CPU number.
        cpu: usize,
        /// The number of CPUs that can be named (configured CPUs, at most `CPU_SETSIZE`).
        configured: usize,
    },
    /// `sysconf(_SC_NPROCESSORS_CONF)` failed, so CPU numbers cannot be checked.
    #[error("cannot count the configured CPUs (sysconf(_SC_NPROCESSORS_CONF)): {errno}")]
    CpuCount {
        /// The error number.
        errno: Errno,
    },
    /// `sched_setaffinity` was refused for the calling thread.
    #[error("sched_setaffinity to CPUs {cpus:?} refused: {errno}: {}", affinity_hint(*.errno))]
    Affinity {
        /// The CPUs asked for.
        cpus: Vec<usize>,
        /// The error number.
        errno: Errno,
    },
    /// The calling thread's stack bounds could not be read, so a prefault size cannot be checked.
    #[error("cannot read the stack bounds of the calling thread (pthread_getattr_np): {errno}")]
    StackBounds {
        /// The error number.
        errno: Errno,
    },
    /// `/dev/cpu_dma_latency` could not be opened or written.
    #[error(
        "cannot hold /dev/cpu_dma_latency at {us} us: {errno}: it needs write access to the \
         device (root, or a udev rule; under systemd PrivateDevices=no and \
         DeviceAllow=/dev/cpu_dma_latency rw)"
    )]
    CpuDmaLatency {
        /// The latency asked for, µs.
        us: u32,
        /// The error number.
        errno: Errno,
    },
    /// The stack prefault asked for more than the calling thread's stack has left.
    #[error(
        "cannot prefault {requested} bytes of stack: only about {available} bytes are left on \
         this thread's stack; spawn the control thread with a larger stack \
         (std::thread::Builder::stack_size) or prefault less"
    )]
    StackTooSmall {
        /// The bytes asked for.
        requested: usize,
        /// The bytes that can safely be touched below the current stack position.
        available: usize,
    },
}

fn fifo_hint(errno: Errno) -> &'static str {
    match errno.0 {
        libc::EPERM => {
            "run as root or grant CAP_SYS_NICE / LimitRTPRIO= (RLIMIT_RTPRIO); with cgroup v1 \
             RT group scheduling the service's cgroup also needs a cpu.rt_runtime_us budget"
        }
        libc::EINVAL => "the kernel rejected this policy and priority",
        _ => "the kernel refused real-time scheduling",
    }
}

fn affinity_hint(errno: Errno) -> &'static str {
    match errno.0 {
        libc::EINVAL => {
            "none of these CPUs is online and allowed to this process (check the service's cpuset, \
             e.g. AllowedCPUs= or taskset, and /sys/devices/system/cpu/online)"
        }
        libc::EPERM => "not permitted to change this thread's affinity (needs CAP_SYS_NICE)",
        _ => "the kernel refused the CPU affinity",
    }
}

/// The SCHED_FIFO priority range of this kernel (1..=99 on Linux).
fn fifo_priority_range() -> Result<(i32, i32), RtError> {
    // SAFETY: these calls take a policy constant and touch no memory.
    let (min, max) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if min < 0 || max < 0 {
        return Err(RtError::FifoPriorityRange { errno: Errno::last() });
    }
    Ok((min, max))
}

/// Switches the calling thread to `SCHED_FIFO` at `priority` (checked against
/// `sched_get_priority_min/max`, i.e. 1..=99 on Linux, before asking the kernel).
///
/// Needs root, `CAP_SYS_NICE`, or an `RLIMIT_RTPRIO` (`LimitRTPRIO=`) of at least `priority`.
/// A FIFO thread is only preempted by higher priorities; the kernel's RT throttling
/// (`sched_rt_runtime_us`, 95 % by default) keeps a runaway loop from locking up the machine.
pub fn set_fifo(priority: i32) -> Result<(), RtError> {
    let (min, max) = fifo_priority_range()?;
    if !(min..=max).contains(&priority) {
        return Err(RtError::FifoPriorityOutOfRange { priority, min, max });
    }
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: pthread_self() is always a valid handle to the calling thread, and `param` is a
    // valid sched_param that outlives the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    match rc {
        0 => Ok(()),
        // pthread functions return the error number instead of setting errno.
        rc => Err(RtError::Fifo { priority, errno: Errno(rc) }),
    }
}

/// Locks all current and future pages of the *process* in RAM (`mlockall(MCL_CURRENT |
/// MCL_FUTURE)`), so that no tick ever waits for a page to be faulted or swapped in.
///
/// Needs root, `CAP_IPC_LOCK`, or an `RLIMIT_MEMLOCK` (`LimitMEMLOCK=`) larger than the process.
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: mlockall takes flags only and touches no memory of ours.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc != 0 {
        return Err(RtError::LockMemory { errno: Errno::last() });
    }
    Ok(())
}

/// Sets the calling thread's timer slack (`prctl(PR_SET_TIMERSLACK)`), the amount by which the
/// kernel may delay its timer wakeups to batch them (50 µs by default). Accepts 1..=`u32::MAX` ns:
/// 1 ns is the minimum, and 0 is rejected because the kernel would take it as "reset to the
/// default".
///
/// The kernel ignores timer slack for real-time (SCHED_FIFO/RR) threads, so this matters when the
/// loop runs without [`set_fifo`] (no privileges, or by configuration).
pub fn set_timer_slack_ns(ns: u64) -> Result<(), RtError> {
    if !(1..=MAX_TIMER_SLACK_NS).contains(&ns) {
        return Err(RtError::InvalidTimerSlack { ns });
    }
    // ≤ u32::MAX (checked above), so this fits c_ulong on every target.
    let arg = ns as libc::c_ulong;
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and touches no memory; the unused
    // trailing arguments are passed as 0 as prctl(2) asks.
    let rc = unsafe {
        libc::prctl(
            libc::PR_SET_TIMERSLACK,
            arg,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
        )
    };
    if rc != 0 {
        return Err(RtError::TimerSlack { ns, errno: Errno::last() });
    }
    Ok(())
}

/// The largest timer slack accepted, so that it fits a 32-bit `unsigned long` (about 4.3 s).
const MAX_TIMER_SLACK_NS: u64 = u32::MAX as u64;

/// The number of CPU numbers that can be named: configured CPUs, capped at `CPU_SETSIZE`.
fn configured_cpus() -> Result<usize, RtError> {
    // SAFETY: sysconf reads a configuration value and touches no memory.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
    match usize::try_from(n) {
        Ok(n) if n > 0 => Ok(n.min(libc::CPU_SETSIZE as usize)),
        _ => Err(RtError::CpuCount { errno: Errno::last() }),
    }
}

/// Pins the calling thread to the CPUs in `cpus` (`sched_setaffinity`). Every number must be
/// below the number of configured CPUs (`sysconf(_SC_NPROCESSORS_CONF)`); the list must not be
/// empty. Threads the caller spawns afterwards inherit the affinity.
pub fn set_affinity(cpus: &[usize]) -> Result<(), RtError> {
    if cpus.is_empty() {
        return Err(RtError::EmptyCpuList);
    }
    let configured = configured_cpus()?;
    if let Some(&cpu) = cpus.iter().find(|&&cpu| cpu >= configured) {
        return Err(RtError::CpuOutOfRange { cpu, configured });
    }
    // SAFETY: cpu_set_t is a plain bit array, for which all-zero bytes is the valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &cpu in cpus {
        // SAFETY: `cpu < configured <= CPU_SETSIZE` (checked above), so the bit is inside `set`.
        unsafe { libc::CPU_SET(cpu, &mut set) };
    }
    // SAFETY: `set` is an initialised cpu_set_t and we pass its exact size; pid 0 is the calling
    // thread.
    let rc = unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) };
    if rc != 0 {
        return Err(RtError::Affinity { cpus: cpus.to_vec(), errno: Errno::last() });
    }
    Ok(())
}

/// Bytes kept free below the deepest prefaulted byte (guard page, signal frames, callees).
const STACK_MARGIN: usize = 64 * 1024;
/// Bytes touched per recursion level of [`touch_stack`].
const STACK_CHUNK: usize = 4096;

/// How many bytes the calling thread's stack has left below the current stack position.
fn stack_space_left() -> Result<usize, RtError> {
    let mut attr = MaybeUninit::<libc::pthread_attr_t>::uninit();
    // SAFETY: pthread_self() is the calling thread and `attr` is writable memory for one
    // pthread_attr_t, which pthread_getattr_np initialises on success.
    let rc = unsafe { libc::pthread_getattr_np(libc::pthread_self(), attr.as_mut_ptr()) };
    if rc != 0 {
        return Err(RtError::StackBounds { errno: Errno(rc) });
    }
    let mut low: *mut libc::c_void = std::ptr::null_mut();
    let mut size: libc::size_t = 0;
    // SAFETY: `attr` was initialised above; the out-pointers are valid for writes. The attribute
    // object is destroyed exactly once, after its last use.
    let rc = unsafe {
        let rc = libc::pthread_attr_getstack(attr.as_ptr(), &mut low, &mut size);
        libc::pthread_attr_destroy(attr.as_mut_ptr());
        rc
    };
    if rc != 0 {
        return Err(RtError::StackBounds { errno: Errno(rc) });
    }
    let marker = 0u8;
    let here = std::hint::black_box(&raw const marker).addr();
    Ok(here.saturating_sub(low.addr()))
}

/// Touches `bytes` of stack below the caller, one page-sized frame per recursion level, so that
/// the pages are mapped (and, after [`lock_memory`], locked) before the first tick needs them.
#[inline(never)]
fn touch_stack(bytes: usize) {
    let mut chunk = [0u8; STACK_CHUNK];
    // Passing the buffer to black_box makes the compiler materialise (write) it on the stack.
    std::hint::black_box(&mut chunk);
    if bytes > STACK_CHUNK {
        touch_stack(bytes - STACK_CHUNK);
    }
    // Using `chunk` after the call keeps this frame alive, so the frames stack up (no tail call).
    std::hint::black_box(&chunk);
}

/// Writes to the next `bytes` of the calling thread's stack so that later ticks don't take page
/// faults on it. Call it on the control thread, after [`lock_memory`], with a size covering the
/// deepest stack use of a tick (a few hundred KiB is typical). Fails, without touching anything,
/// if the thread's stack does not have `bytes` plus a safety margin left.
pub fn prefault_stack(bytes: usize) -> Result<(), RtError> {
    let available = stack_space_left()?.saturating_sub(STACK_MARGIN);
    // Each STACK_CHUNK frame also holds a return address and saved registers.
    let needed = bytes.saturating_add(bytes / 16);
    if needed > available {
        return Err(RtError::StackTooSmall { requested: bytes, available });
    }
    touch_stack(bytes);
    Ok(())
}

/// The real-time setup requested for the control thread (each field `None`/`false` = leave as is).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtOptions {
    /// Run the thread under SCHED_FIFO at this priority (1..=99).
    pub fifo_priority: Option<i32>,
    /// Lock the whole process in RAM (`mlockall(MCL_CURRENT | MCL_FUTURE)`).
    pub lock_memory: bool,
    /// Set the thread's timer slack to this many ns (1..=`u32::MAX`).
    pub timer_slack_ns: Option<u64>,
    /// Pin the thread to these CPUs.
    pub cpu_affinity: Option<Vec<usize>>,
}

/// What [`RtOptions::apply_to_current_thread`] applied, for the startup log (`Display` gives a
/// one-line summary).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AppliedRt {
    /// The CPUs the thread was pinned to.
    pub cpu_affinity: Option<Vec<usize>>,
    /// The timer slack set, in ns.
    pub timer_slack_ns: Option<u64>,
    /// Whether the process memory was locked.
    pub memory_locked: bool,
    /// The SCHED_FIFO priority set.
    pub fifo_priority: Option<i32>,
}

impl RtOptions {
    /// Applies the requested options to the calling thread (and, for `lock_memory`, the process),
    /// stopping at the first failure. The order is: CPU affinity (so everything after happens on
    /// the chosen CPUs), timer slack, memory locking (which can take a while to fault the process
    /// in, so it is done before the thread can monopolise a CPU), and SCHED_FIFO last. Options
    /// applied before a failure stay applied; the caller is expected to abort startup.
    pub fn apply_to_current_thread(&self) -> Result<AppliedRt, RtError> {
        let mut applied = AppliedRt::default();
        if let Some(cpus) = &self.cpu_affinity {
            set_affinity(cpus)?;
            applied.cpu_affinity = Some(cpus.clone());
        }
        if let Some(ns) = self.timer_slack_ns {
            set_timer_slack_ns(ns)?;
            applied.timer_slack_ns = Some(ns);
        }
        if self.lock_memory {
            lock_memory()?;
            applied.memory_locked = true;
        }
        if let Some(priority) = self.fifo_priority {
            set_fifo(priority)?;
            applied.fifo_priority = Some(priority);
        }
        Ok(applied)
    }
}

impl fmt::Display for AppliedRt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut sep = "";
        if let Some(cpus) = &self.cpu_affinity {
            write!(f, "cpu_affinity={cpus:?}")?;
            sep = " ";
        }
        if let Some(ns) = self.timer_slack_ns {
            write!(f, "{sep}timer_slack={ns}ns")?;
            sep = " ";
        }
        if self.memory_locked {
            write!(f, "{sep}mlockall")?;
            sep = " ";
        }
        if let Some(priority) = self.fifo_priority {
            write!(f, "{sep}SCHED_FIFO={priority}")?;
            sep = " ";
        }
        if sep.is_empty() {
            f.write_str("none (default scheduling)")?;
        }
        Ok(())
    }
}

/// Real-time options of the loop thread (config `rt`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtSpec {
    /// SCHED_FIFO priority 1..=99; null: the default policy.
    pub fifo_priority: Option<i32>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub lock_memory: bool,
    /// Timer slack of the loop thread, ns (1 = tightest); null: the default 50 µs.
    pub timer_slack_ns: Option<u64>,
    /// CPUs to pin the loop thread to; null: any.
    pub cpu_affinity: Option<Vec<usize>>,
    /// Stack touched before the loop starts, KiB (no page faults later).
    pub prefault_stack_kib: usize,
    /// Wake this long before each tick's start and busy-wait the rest on the clock, µs (0:
    /// sleep the whole way). Hides the OS's wakeup latency up to this much, at the cost of
    /// about this much CPU per tick. The controller's loop only.
    pub spin_us: u64,
    /// Hold `/dev/cpu_dma_latency` at this many µs while running (0: idle CPUs poll instead
    /// of sleeping; machine-wide); null: leave power management alone.
    pub cpu_dma_latency_us: Option<u32>,
}

impl Default for RtSpec {
    fn default() -> Self {
        RtSpec {
            fifo_priority: None,
            lock_memory: false,
            timer_slack_ns: Some(1),
            cpu_affinity: None,
            prefault_stack_kib: 256,
            spin_us: 0,
            cpu_dma_latency_us: None,
        }
    }
}

/// The most CPUs `rt.cpu_affinity` may name, and the bound of their numbers (glibc's
/// `CPU_SETSIZE`, the set `sched_setaffinity` is given).
pub const MAX_CPUS: usize = 1024;

impl RtSpec {
    /// Check every field (named `rt.…`).
    pub fn validate(&self, v: &mut Validator) {
        if let Some(pr) = self.fifo_priority {
            v.int_range("rt.fifo_priority", pr.max(0) as u64, 1, 99);
        }
        if let Some(ns) = self.timer_slack_ns {
            v.int_range("rt.timer_slack_ns", ns, 1, u64::from(u32::MAX));
        }
        if let Some(cpus) = &self.cpu_affinity {
            // The length first: nothing proportional to a huge list is done before it is
            // refused.
            let allowed = format!(
                "null or a non-empty list of at most {MAX_CPUS} distinct CPU numbers below {MAX_CPUS}"
            );
            if cpus.is_empty() {
                v.fail("rt.cpu_affinity", "[]", allowed);
            } else if cpus.len() > MAX_CPUS {
                v.fail("rt.cpu_affinity", format!("a list of {} CPUs", cpus.len()), allowed);
            } else if let Some(c) = cpus.iter().find(|&&c| c >= MAX_CPUS) {
                v.fail("rt.cpu_affinity", format!("CPU {c}"), allowed);
            } else {
                let mut seen = [false; MAX_CPUS];
                if let Some(c) = cpus.iter().find(|&&c| std::mem::replace(&mut seen[c], true)) {
                    v.fail("rt.cpu_affinity", format!("CPU {c} twice"), allowed);
                }
            }
        }
        v.int_range("rt.prefault_stack_kib", self.prefault_stack_kib as u64, 0, 8192);
        if let Some(us) = self.cpu_dma_latency_us {
            v.int_range("rt.cpu_dma_latency_us", u64::from(us), 0, 1_000_000);
        }
    }

    /// The thread settings, for `RtOptions::apply_to_current_thread` on the thread to run.
    pub fn options(&self) -> RtOptions {
        RtOptions {
            fifo_priority: self.fifo_priority,
            lock_memory: self.lock_memory,
            timer_slack_ns: self.timer_slack_ns,
            cpu_affinity: self.cpu_affinity.clone(),
        }
    }

    /// Start holding `cpu_dma_latency_us`, if set: keep the file for as long as it should
    /// hold (the request ends when it is closed).
    pub fn hold_cpu_dma_latency(&self) -> Result<Option<std::fs::File>, RtError> {
        self.cpu_dma_latency_us.map(hold_cpu_dma_latency).transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Runs `f` on a fresh thread, so per-thread settings don't leak into the test harness.
    fn on_own_thread<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        std::thread::spawn(f).join().expect("test thread panicked")
    }

    fn current_timer_slack() -> i32 {
        let none = 0 as libc::c_ulong;
        // SAFETY: PR_GET_TIMERSLACK takes no pointer arguments.
        unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, none, none, none, none) }
    }

    #[test]
    fn monotonic_now_is_non_decreasing() {
        let mut last = monotonic_now_ns();
        assert!(last > 0);
        for _ in 0..100_000 {
            let now = monotonic_now_ns();
            assert!(now >= last, "{now} < {last}");
            last = now;
        }
    }

    #[test]
    fn realtime_now_is_a_plausible_unix_time() {
        let t = realtime_now_unix_ns();
        assert!(t > 1_600_000_000 * NS_PER_SEC, "{t}"); // after 2020-09
    }

    #[test]
    fn sleep_until_a_past_deadline_returns() {
        let now = monotonic_now_ns();
        sleep_until_ns(0);
        sleep_until_ns(now);
        sleep_until_ns(now.saturating_sub(NS_PER_SEC));
    }

    #[test]
    fn sleep_until_returns_no_earlier_than_the_deadline() {
        for _ in 0..3 {
            let deadline = monotonic_now_ns() + 2_000_000;
            sleep_until_ns(deadline);
            let woke = monotonic_now_ns();
            assert!(woke >= deadline, "woke {} ns early", deadline - woke);
        }
    }

    static SIGNALS: AtomicUsize = AtomicUsize::new(0);

    #[test]
    fn thread_cpu_time_grows_with_work_and_not_with_sleep() {
        on_own_thread(|| {
            let t0 = thread_cpu_time_ns();
            sleep_until_ns(monotonic_now_ns() + 20_000_000);
            let slept = thread_cpu_time_ns() - t0;
            // A 20 ms sleep costs microseconds of CPU; a spin costs the CPU it is given, which
            // on a loaded machine may be a small part of its wall time: spin 20 ms at a time
            // until 5 ms of CPU have been counted (a clock that does not count stops at 10 s).
            let give_up = monotonic_now_ns() + 10_000_000_000;
            let mut spun = 0;
            while spun <= 5_000_000 && monotonic_now_ns() < give_up {
                sleep_until_ns_spinning(monotonic_now_ns() + 20_000_000, 20_000_000);
                spun = thread_cpu_time_ns() - t0 - slept;
            }
            assert!(slept < 5_000_000, "sleep used {slept} ns of CPU");
            assert!(spun > 5_000_000, "10 s of spinning used only {spun} ns of CPU");
        });
    }

    /// The current machine-wide limit: reading the device gives it as a 32-bit value.
    fn current_cpu_dma_latency() -> Option<i32> {
        use std::io::Read;
        let mut b = [0u8; 4];
        std::fs::File::open(CPU_DMA_LATENCY).ok()?.read_exact(&mut b).ok()?;
        Some(i32::from_ne_bytes(b))
    }

    #[test]
    fn a_held_cpu_dma_latency_is_in_force_until_the_file_is_closed() {
        if unsafe { libc::geteuid() } != 0 || current_cpu_dma_latency().is_none() {
            eprintln!("skipped: needs root and {CPU_DMA_LATENCY}");
            return;
        }
        let held = hold_cpu_dma_latency(7).unwrap();
        // The limit in force is the smallest request held (another process may hold less).
        assert!(current_cpu_dma_latency().unwrap() <= 7);
        drop(held);
        let f = hold_cpu_dma_latency(0).unwrap();
        assert_eq!(current_cpu_dma_latency(), Some(0));
        drop(f);
    }

    #[test]
    fn a_cpu_dma_latency_the_device_cannot_take_is_refused_by_value() {
        let e = hold_cpu_dma_latency(u32::MAX).unwrap_err().to_string();
        assert!(e.contains("4294967295 us") && e.contains("EINVAL"), "{e}");
    }

    #[test]
    fn sleep_spinning_returns_no_earlier_than_the_deadline() {
        for spin_ns in [0, 1, 200_000, 10_000_000] {
            let deadline = monotonic_now_ns() + 2_000_000;
            sleep_until_ns_spinning(deadline, spin_ns);
            assert!(monotonic_now_ns() >= deadline, "spin {spin_ns} ns");
        }
    }

    #[test]
    fn sleep_spinning_reports_a_deadline_already_passed_as_an_overrun() {
        // The early wakeup of a past deadline is itself past it: the spin could hide nothing.
        assert!(!sleep_until_ns_spinning(monotonic_now_ns().saturating_sub(1), 1_000));
        // Without a spin window there is nothing to overrun.
        assert!(sleep_until_ns_spinning(monotonic_now_ns().saturating_sub(1), 0));
    }

    extern "C" fn count_signal(_: libc::c_int) {
        SIGNALS.fetch_add(1, Ordering::Relaxed);
    }

    #[test]
    fn sleep_until_resumes_after_eintr() {
        // A handler without SA_RESTART makes clock_nanosleep return EINTR on each signal.
        // SAFETY: an all-zero sigaction is valid (empty mask, no flags); the handler only touches
        // an atomic, which is async-signal-safe; SIGUSR2 is not used by anything else in the tests.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = count_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            assert_eq!(libc::sigaction(libc::SIGUSR2, &action, std::ptr::null_mut()), 0);
        }
        // Long enough that a loaded host cannot let the sleep end before the first signal.
        let deadline = monotonic_now_ns() + 1_000_000_000;
        let sleeper = std::thread::spawn(move || {
            sleep_until_ns(deadline);
            monotonic_now_ns()
        });
        let thread = std::os::unix::thread::JoinHandleExt::as_pthread_t(&sleeper);
        for _ in 0..1000 {
            if sleeper.is_finished() {
                break;
            }
            // SAFETY: the thread is joinable (not yet joined), so its pthread_t is still valid.
            unsafe { libc::pthread_kill(thread, libc::SIGUSR2) };
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let woke = sleeper.join().unwrap();
        assert!(SIGNALS.load(Ordering::Relaxed) > 0, "no signal was delivered");
        assert!(woke >= deadline, "woke {} ns early after a signal", deadline - woke);
    }

    #[test]
    fn timer_slack_of_one_ns_is_applied() {
        let slack = on_own_thread(|| {
            set_timer_slack_ns(1).unwrap();
            current_timer_slack()
        });
        assert_eq!(slack, 1);
    }

    #[test]
    fn timer_slack_of_zero_or_too_large_is_rejected() {
        let err = set_timer_slack_ns(0).unwrap_err();
        assert!(matches!(err, RtError::InvalidTimerSlack { ns: 0 }));
        assert!(err.to_string().contains("use 1..=4294967295"), "{err}");
        let err = set_timer_slack_ns(1 << 32).unwrap_err();
        assert!(matches!(err, RtError::InvalidTimerSlack { ns: 4_294_967_296 }), "{err:?}");
    }

    #[test]
    fn affinity_to_cpu_zero_is_applied() {
        let only_cpu0 = on_own_thread(|| {
            set_affinity(&[0]).unwrap();
            // SAFETY: all-zero is a valid empty cpu_set_t; sched_getaffinity fills it for the
            // calling thread (pid 0) and CPU_ISSET/CPU_COUNT read it in bounds.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                assert_eq!(libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set), 0);
                libc::CPU_ISSET(0, &set) && libc::CPU_COUNT(&set) == 1
            }
        });
        assert!(only_cpu0);
    }

    #[test]
    fn affinity_to_a_missing_cpu_names_it() {
        let err = set_affinity(&[0, 100_000]).unwrap_err();
        assert!(matches!(err, RtError::CpuOutOfRange { cpu: 100_000, .. }), "{err:?}");
        let msg = err.to_string();
        assert!(msg.contains("CPU 100000 does not exist"), "{msg}");
        assert!(msg.contains("configured CPUs, numbered 0..="), "{msg}");
        assert!(matches!(set_affinity(&[]), Err(RtError::EmptyCpuList)));
    }

    #[test]
    fn fifo_priorities_outside_1_to_99_are_rejected() {
        for priority in [0, 100, -1, i32::MAX] {
            let err = set_fifo(priority).unwrap_err();
            assert!(
                matches!(err, RtError::FifoPriorityOutOfRange { min: 1, max: 99, .. }),
                "{err:?}"
            );
            let msg = err.to_string();
            assert!(msg.contains(&format!("priority {priority} ")), "{msg}");
            assert!(msg.contains("1..=99"), "{msg}");
        }
    }

    #[test]
    fn fifo_is_applied_on_a_spawned_thread() {
        let result = on_own_thread(|| {
            set_fifo(1)?;
            let mut policy = 0;
            let mut param = libc::sched_param { sched_priority: 0 };
            // SAFETY: the out-pointers are valid for writes; pthread_self() is this thread.
            let rc = unsafe {
                libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param)
            };
            assert_eq!(rc, 0);
            Ok::<_, RtError>((policy, param.sched_priority))
        });
        match result {
            Ok((policy, priority)) => assert_eq!((policy, priority), (libc::SCHED_FIFO, 1)),
            Err(RtError::Fifo { errno: Errno(libc::EPERM), .. }) => {
                eprintln!("skipped: SCHED_FIFO not permitted here (not root?)");
            }
            Err(e) => panic!("{e}"),
        }
    }

    #[test]
    fn lock_memory_in_a_child_process() {
        // mlockall is process-wide: try it in a forked child so the test process stays unlocked.
        // SAFETY: the child only calls lock_memory (a syscall; no allocation or lock on either
        // path) and _exit, which are safe after fork in a multi-threaded process.
        let pid = unsafe { libc::fork() };
        assert!(pid >= 0, "fork failed");
        if pid == 0 {
            let code = match lock_memory() {
                Ok(()) => 0,
                Err(RtError::LockMemory { errno }) => errno.0.clamp(1, 125),
                Err(_) => 126,
            };
            // SAFETY: ends the child without running the parent's atexit handlers or destructors.
            unsafe { libc::_exit(code) };
        }
        let mut status = 0;
        // SAFETY: `status` is valid for writes; `pid` is our child.
        assert_eq!(unsafe { libc::waitpid(pid, &mut status, 0) }, pid);
        assert!(libc::WIFEXITED(status), "child died: {status:#x}");
        match libc::WEXITSTATUS(status) {
            0 => {}
            e @ (libc::EPERM | libc::ENOMEM) => {
                eprintln!("skipped: mlockall refused here: {}", Errno(e));
            }
            e => panic!("mlockall failed unexpectedly: {}", Errno(e)),
        }
    }

    #[test]
    fn prefault_stack_touches_or_refuses() {
        // Test threads get a 2 MiB stack by default; use an explicit size to be independent of it.
        let (small, huge) = std::thread::Builder::new()
            .stack_size(4 * 1024 * 1024)
            .spawn(|| (prefault_stack(1024 * 1024), prefault_stack(1 << 40)))
            .unwrap()
            .join()
            .unwrap();
        small.unwrap();
        let err = huge.unwrap_err();
        assert!(matches!(err, RtError::StackTooSmall { requested, .. } if requested == 1 << 40));
        assert!(err.to_string().contains("stack_size"), "{err}");
        prefault_stack(0).unwrap();
    }

    #[test]
    fn default_options_apply_nothing() {
        let applied = RtOptions::default().apply_to_current_thread().unwrap();
        assert_eq!(applied, AppliedRt::default());
        assert_eq!(applied.to_string(), "none (default scheduling)");
    }

    #[test]
    fn options_are_applied_and_recorded() {
        let (applied, slack) = on_own_thread(|| {
            let options = RtOptions {
                fifo_priority: None,
                lock_memory: false,
                timer_slack_ns: Some(1),
                cpu_affinity: Some(vec![0]),
            };
            (options.apply_to_current_thread(), current_timer_slack())
        });
        let applied = applied.unwrap();
        assert_eq!(slack, 1);
        assert_eq!(
            applied,
            AppliedRt {
                cpu_affinity: Some(vec![0]),
                timer_slack_ns: Some(1),
                memory_locked: false,
                fifo_priority: None
            }
        );
        assert_eq!(applied.to_string(), "cpu_affinity=[0] timer_slack=1ns");
        let all = AppliedRt {
            cpu_affinity: Some(vec![1]),
            timer_slack_ns: Some(1),
            memory_locked: true,
            fifo_priority: Some(80),
        };
        assert_eq!(all.to_string(), "cpu_affinity=[1] timer_slack=1ns mlockall SCHED_FIFO=80");
    }

    #[test]
    fn options_stop_at_the_first_failure() {
        let (result, slack) = on_own_thread(|| {
            let options = RtOptions {
                fifo_priority: Some(0),
                lock_memory: false,
                timer_slack_ns: Some(0),
                cpu_affinity: Some(vec![99_999]),
            };
            (options.apply_to_current_thread(), current_timer_slack())
        });
        assert!(matches!(result, Err(RtError::CpuOutOfRange { cpu: 99_999, .. })), "{result:?}");
        assert_ne!(slack, 0, "timer slack must not have been touched");
    }

    #[test]
    fn error_messages_say_what_was_refused_and_the_fix() {
        let eperm = Errno(libc::EPERM);
        assert_eq!(eperm.to_string(), "Operation not permitted (EPERM)");
        assert_eq!(eperm.to_io_error().raw_os_error(), Some(libc::EPERM));
        assert_eq!(Errno(4095).name(), None);
        assert!(Errno(4095).to_string().ends_with("(errno 4095)"), "{}", Errno(4095));

        let fifo = RtError::Fifo { priority: 80, errno: eperm };
        assert!(
            fifo.to_string().starts_with(
                "SCHED_FIFO priority 80 refused: Operation not permitted (EPERM): run as root or \
                 grant CAP_SYS_NICE / LimitRTPRIO="
            ),
            "{fifo}"
        );
        let mlock = RtError::LockMemory { errno: Errno(libc::ENOMEM) };
        assert_eq!(
            mlock.to_string(),
            "mlockall(MCL_CURRENT | MCL_FUTURE) refused: Cannot allocate memory (ENOMEM): raise \
             LimitMEMLOCK= / RLIMIT_MEMLOCK (e.g. LimitMEMLOCK=infinity) or grant CAP_IPC_LOCK"
        );
        let affinity = RtError::Affinity { cpus: vec![1, 3], errno: Errno(libc::EINVAL) };
        assert!(
            affinity.to_string().starts_with(
                "sched_setaffinity to CPUs [1, 3] refused: Invalid argument (EINVAL): none of"
            ),
            "{affinity}"
        );
        let range = RtError::CpuOutOfRange { cpu: 7, configured: 2 };
        assert_eq!(
            range.to_string(),
            "CPU 7 does not exist: this machine has 2 configured CPUs, numbered 0..=1"
        );
    }
}
