//! The per-sample path allocates nothing: filter step, control law, codec and deadline
//! bookkeeping, counted with a global allocator that counts.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use cstrctl::config::FilterSpec;
use cstrctl::estimator::Estimator;
use cstrctl::filter::FilterForm;
use cstrctl::integrate::IntegratorConfig;
use cstrctl::model::cstr::CstrPhysical;
use nalgebra::Vector2;

struct Counting;

thread_local! {
    // Per thread: the test harness allocates on its own threads meanwhile.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    ALLOCS.with(|c| c.set(c.get() + 1));
}

fn allocs() -> u64 {
    ALLOCS.with(Cell::get)
}

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn filter_and_control_steps_do_not_allocate() {
    let model = CstrPhysical::default().groups();
    let law = cstrctl::config::ControlSpec::default().law(&model);
    let merson = IntegratorConfig::Merson { atol: 1e-8, rtol: 1e-6, max_steps: 1000 };
    for (estimate, form, integrator) in [
        (vec![], FilterForm::Continuous, IntegratorConfig::Rk4 { substeps: 1 }),
        (vec!["k".to_string()], FilterForm::Continuous, merson),
        (vec!["k".into(), "theta".into(), "e0".into()], FilterForm::ContinuousDiscrete, merson),
    ] {
        let spec = FilterSpec { estimate, form, integrator, ..FilterSpec::default() };
        let mut est = Estimator::new(&spec, model, Vector2::zeros(), 0.1).unwrap();
        let mut u = 1.0;
        let mut step = |k: u64, est: &mut Estimator| {
            let t = k as f64 * 0.1;
            let y = -0.05 * (-t / 50.0).exp() + 0.01 * ((k * 7919 % 101) as f64 / 50.0 - 1.0);
            if est.handle_sample(t, u, y).is_err() {
                est.reset_keep_estimate(t);
            }
            let e = est.estimate();
            let (_, uu) = law.compute(&est.control_model(), &Vector2::new(e.x[0], e.x[1]));
            u = uu[0];
        };
        for k in 0..10 {
            step(k, &mut est);
        }
        let before = allocs();
        for k in 10..2000 {
            step(k, &mut est);
        }
        let n = allocs() - before;
        assert_eq!(n, 0, "{} allocations in 1990 steps (n = {})", n, est.dimension());
    }
}

#[test]
fn codec_and_deadline_bookkeeping_do_not_allocate() {
    use cstrctl::deadline::{DeadlineTracker, Schedule, TickTiming};
    use cstrctl::protocol::{self, Command, Mode, Sample};
    let key = protocol::Key::new(b"0123456789abcdef0123456789abcdef").unwrap();
    let mut buf = [0u8; protocol::MAX_DATAGRAM];
    let mut sched = Schedule::new(1_000_000, 1_000_000);
    let mut tracker = DeadlineTracker::new(1_000_000, None);
    let before = allocs();
    for k in 0..1000u64 {
        let s =
            Sample { seq: k, plant_time_s: k as f64 * 0.1, temperature_k: 460.0, sent_unix_ns: k };
        let n = protocol::encode_sample(&s, Some(&key), &mut buf);
        assert_eq!(protocol::decode_sample(&buf[..n], Some(&key)), Ok(s));
        let c = Command { seq: k, reply_to: k, u_cal_cm2_s_k: 5e-4, mode: Mode::Normal };
        let n = protocol::encode_command(&c, None, &mut buf);
        assert_eq!(protocol::decode_command(&buf[..n], None), Ok(c));
        let start = sched.next_deadline();
        tracker.record(&TickTiming {
            scheduled_ns: start,
            woke_ns: start + 10_000,
            sent_ns: start + 20_000,
            finished_ns: start + 30_000,
        });
        let skipped = sched.advance(start + 30_000);
        tracker.record_skipped(skipped);
    }
    assert_eq!(allocs() - before, 0);
}
