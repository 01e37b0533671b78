//! Cost of the flight recorder on the real-time thread: the daemon's loop (`RtLoop::run`) on a
//! virtual clock and socket for 1000 ticks at 1 kHz with a signed sample every tick, with the
//! recorder's real-time end attached and without; the difference over 1000 is its cost per
//! tick (one datagram event and one poll event pushed per tick). Also the bare push of one
//! event into the queue.
//!
//! Run: `cargo bench --bench recorder`.

use std::hint::black_box;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use cstrctl::core::protocol::Key;
use cstrctl::runtime::controller::virtual_rt::VirtualClock;
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup, build_loop};
use cstrctl::runtime::recorder::{self, EventKind, RecEvent};

const TICKS: u64 = 1000;

type Loop = cstrctl::runtime::controller::rt_loop::RtLoop<
    VirtualClock,
    cstrctl::runtime::controller::virtual_rt::VirtualSocket,
>;

fn setup(record: bool) -> (Loop, Option<recorder::RecorderRx>) {
    let key = Key::new(b"a 32-byte key for the tests here").unwrap();
    let cfg = ControllerConfig::default();
    let (clock, mut socket) = VirtualClock::with_socket(0);
    socket.deliver_sample_stream(&clock, cfg.plant, Some(&key), TICKS + 10);
    let controller = ControllerSetup::new("c.json", cfg.clone()).unwrap();
    let core = controller.core(Some(key.clone()), 0);
    let (mut l, ends) = build_loop(&controller, clock, socket, Some(key), core);
    std::mem::forget(ends);
    l.socket.stop_after(TICKS, l.stop.clone());
    let rx = record.then(|| {
        let (tx, rx) = recorder::queue(4 * TICKS as usize);
        l.recorder = Some(tx);
        rx
    });
    (l, rx)
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("rt_loop_1000_ticks");
    // Alternating, same process: off, on, off, on.
    for (name, record) in [
        ("recorder_off", false),
        ("recorder_on", true),
        ("recorder_off_again", false),
        ("recorder_on_again", true),
    ] {
        g.bench_function(name, |b| {
            b.iter_batched(
                || setup(record),
                |(l, rx)| {
                    let exit = l.run();
                    black_box((exit.snapshot.ticks, rx.map(|r| r.len())))
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
    let (mut tx, mut rx) = recorder::queue(1024);
    let mut ev = RecEvent::new(EventKind::Poll, 0);
    ev.set_bytes(&[7u8; 72]);
    c.bench_function("recorder_push_one_event", |b| {
        b.iter(|| {
            tx.push(black_box(ev));
            black_box(rx.pop());
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
