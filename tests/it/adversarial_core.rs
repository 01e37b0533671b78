//! Adversarial datagrams to the controller core, in process and fast (issue #5, "Bad input"
//! and "Faults"): whatever arrives, each datagram is used once or refused with one reason, the
//! filter never sees a refused one, and the command stays within its bounds. Nothing here
//! opens a socket or reads a clock.

use std::net::SocketAddr;

use cstrctl::core::config::P0Spec;
use cstrctl::core::control::ControlMode;
use cstrctl::core::controller::ControllerCore;
use cstrctl::core::plant::{PlantCore, PlantSettings};
use cstrctl::core::protocol::{
    self, Command, CommandLimits, Key, MAX_DATAGRAM, Mode, Reject, Sample,
};
use cstrctl::core::time::{MonoNs, UnixNs};
use cstrctl::runtime::controller::{ControllerConfig, ControllerSetup};
use proptest::prelude::*;

use crate::support::{core_filter_specs, key, key_bytes, model};
use proptest::test_runner::TestCaseError;

const PLANT: ([u8; 4], u16) = ([127, 0, 0, 1], 9101);

/// A core built from a controller config the way `controller::run` builds it.
fn core_of(cfg: &ControllerConfig, key: Option<Key>) -> ControllerCore {
    let cfg = ControllerConfig { plant: PLANT.into(), ..cfg.clone() };
    ControllerSetup::new("test", cfg).unwrap().core(key, 0)
}

fn sample_bytes(seq: u64, t: f64, temp: f64, key: Option<&Key>) -> Vec<u8> {
    sample_bytes_at(seq, t, temp, seq.wrapping_add(1_000_000_000), key)
}

/// A sample stamped `sent_unix_ns` (a restarted plant's clock reads later than before).
fn sample_bytes_at(seq: u64, t: f64, temp: f64, sent_unix_ns: u64, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns };
    let n = protocol::encode_sample(&s, key, &mut b);
    b[..n].to_vec()
}

fn command_bytes(u: f64, key: Option<&Key>) -> Vec<u8> {
    let mut b = [0u8; MAX_DATAGRAM];
    let c = Command { seq: 3, reply_to: 1, u_cal_cm2_s_k: u, mode: Mode::Normal };
    let n = protocol::encode_command(&c, key, &mut b);
    b[..n].to_vec()
}

/// A 40-byte body, flagged and tagged with the test key (HMAC-SHA256 over bytes 0..40,
/// computed here with the hmac crate, independently of `protocol`), so that a field check
/// behind the tag is reached.
fn seal(body: &[u8]) -> Vec<u8> {
    use hmac::{Hmac, Mac};
    let mut b = body[..40].to_vec();
    b[6] |= 1;
    let mut m = <Hmac<sha2::Sha256> as Mac>::new_from_slice(&key_bytes()).unwrap();
    m.update(&b);
    b.extend_from_slice(&m.finalize().into_bytes());
    b
}

fn counts(c: &ControllerCore) -> [u64; Reject::COUNT] {
    let mut a = [0; Reject::COUNT];
    for r in Reject::ALL {
        a[r.index()] = c.counters().rejected.get(r);
    }
    a
}

/// Feeds one datagram and checks the accounting: a rejection adds exactly one to its own
/// reason's counter and nothing anywhere else; an acceptance adds one to `samples_ok` only.
fn feed_checked(
    c: &mut ControllerCore,
    buf: &[u8],
    src: SocketAddr,
    now: u64,
) -> Result<Result<(), Reject>, TestCaseError> {
    let before = counts(c);
    let ok_before = c.counters().samples_ok;
    let r = c.handle_datagram(buf, src, now);
    let after = counts(c);
    for reason in Reject::ALL {
        let want = before[reason.index()] + u64::from(r == Err(reason));
        prop_assert_eq!(after[reason.index()], want, "{:?} after {:?}", reason, r);
    }
    prop_assert_eq!(c.counters().samples_ok, ok_before + u64::from(r.is_ok()));
    Ok(r)
}

/// Every reason the core can return, each reached in a fixed sequence with the reason
/// expected, and counted once per rejection. (P(0) is small here so that the innovation gate
/// bites from the second sample on; with the paper's P(0) = 2 it takes a few hundred.)
#[test]
fn every_reason_the_core_returns_is_counted_once_per_rejection() {
    let mut cfg = ControllerConfig::default();
    assert!(cfg.innovation_gate.enabled, "the gate is on by default");
    cfg.filter.p0 = P0Spec::All(1e-4);
    let k = key();
    let other = ([127, 0, 0, 1], 9999).into();
    let mut seen = std::collections::BTreeMap::<&str, u64>::new();
    for keyed in [false, true] {
        let mut c = core_of(&cfg, keyed.then(|| k.clone()));
        let kk = keyed.then_some(&k);
        let good = |seq: u64| sample_bytes(seq, seq as f64 * 0.1, 460.91, kk);
        let with = |seq: u64, f: &dyn Fn(&mut Vec<u8>)| {
            let mut b = good(seq);
            f(&mut b);
            b
        };
        let mut cases: Vec<(Vec<u8>, SocketAddr, Result<(), Reject>)> = vec![
            (good(100), PLANT.into(), Ok(())),
            (good(101), other, Err(Reject::Source)),
            (with(101, &|b| b.truncate(39)), PLANT.into(), Err(Reject::Length)),
            (with(101, &|b| b.resize(73, 0)), PLANT.into(), Err(Reject::Length)),
            (Vec::new(), PLANT.into(), Err(Reject::Length)),
            (with(101, &|b| b[0] = b'X'), PLANT.into(), Err(Reject::Magic)),
            (with(101, &|b| b[4] = 3), PLANT.into(), Err(Reject::Version)),
            (with(101, &|b| b[5] = 3), PLANT.into(), Err(Reject::Kind)),
            (with(101, &|b| b[7] = 0x80), PLANT.into(), Err(Reject::Flags)),
            // The tag flag disagrees with the length: truncated tag, trailing junk.
            (with(101, &|b| b[6] ^= 1), PLANT.into(), Err(Reject::Length)),
            (sample_bytes(101, 10.1, f64::NAN, kk), PLANT.into(), Err(Reject::NonFinite)),
            (sample_bytes(101, f64::INFINITY, 460.0, kk), PLANT.into(), Err(Reject::NonFinite)),
            (command_bytes(f64::NAN, kk), PLANT.into(), Err(Reject::NonFinite)),
            (sample_bytes(101, -1.0, 460.0, kk), PLANT.into(), Err(Reject::OutOfRange)),
            (command_bytes(-1e-3, kk), PLANT.into(), Err(Reject::OutOfRange)),
            (command_bytes(1e-3, kk), PLANT.into(), Err(Reject::WrongKind)),
            (sample_bytes(101, 10.1, 5000.0, kk), PLANT.into(), Err(Reject::Implausible)),
            (sample_bytes(101, 10.1, -3.0, kk), PLANT.into(), Err(Reject::Implausible)),
            (sample_bytes(u64::MAX, 10.1, 1e300, kk), PLANT.into(), Err(Reject::Implausible)),
            (good(100), PLANT.into(), Err(Reject::Replay)),
            (good(102), PLANT.into(), Ok(())),
            (good(101), PLANT.into(), Err(Reject::Stale)),
            (good(101), PLANT.into(), Err(Reject::Replay)),
            (good(20), PLANT.into(), Err(Reject::Replay)),
            (good(103), PLANT.into(), Ok(())),
            // An early sample again, posing as a restarted plant: its stamp is older than the
            // newest accepted (issue 22).
            (good(3), PLANT.into(), Err(Reject::OldSession)),
            // Further ahead than any plant runs in the time since the last sample.
            (sample_bytes(104, 10.3 + 1e5, 460.91, kk), PLANT.into(), Err(Reject::Implausible)),
            (sample_bytes(104, 10.3, 460.91, kk), PLANT.into(), Err(Reject::Stale)),
        ];
        // Reserved and mode are command fields; behind a key they are reached only with a
        // valid tag, so build them with the encoder and patch before sealing.
        let mut cmd = command_bytes(1e-3, None);
        cmd[35] = 1;
        let mut bad_mode = command_bytes(1e-3, None);
        bad_mode[32] = 7;
        if keyed {
            cases.push((
                sample_bytes(104, 10.4, 460.91, None),
                PLANT.into(),
                Err(Reject::TagMissing),
            ));
            let mut forged = good(104);
            forged[71] ^= 0x40;
            cases.push((forged, PLANT.into(), Err(Reject::TagInvalid)));
            let other_key = Key::new(b"not the key").unwrap();
            cases.push((
                sample_bytes(104, 10.4, 460.91, Some(&other_key)),
                PLANT.into(),
                Err(Reject::TagInvalid),
            ));
            // A body changed after tagging (a plausible temperature, a newer seq).
            let mut changed = good(104);
            changed[24..32].copy_from_slice(&450.0f64.to_le_bytes());
            cases.push((changed, PLANT.into(), Err(Reject::TagInvalid)));
            // Tagged like the real thing, but with a reserved byte / bad mode: the tag
            // verifies, then the field check refuses.
            cases.push((seal(&cmd), PLANT.into(), Err(Reject::Reserved)));
            cases.push((seal(&bad_mode), PLANT.into(), Err(Reject::Mode)));
            // The test's own HMAC agrees with the protocol's: a body sealed here is authentic.
            cases.push((seal(&sample_bytes(105, 10.5, 460.91, None)), PLANT.into(), Ok(())));
        } else {
            let mut tagged = good(104);
            tagged[6] = 1;
            tagged.extend_from_slice(&[0xAB; 32]);
            cases.push((tagged, PLANT.into(), Err(Reject::TagUnexpected)));
            cases.push((cmd, PLANT.into(), Err(Reject::Reserved)));
            cases.push((bad_mode, PLANT.into(), Err(Reject::Mode)));
            cases.push((good(105), PLANT.into(), Ok(())));
        }
        // Plausible, well-formed, in sequence, but 300 K off the estimate.
        cases.push((sample_bytes(106, 10.6, 760.0, kk), PLANT.into(), Err(Reject::Innovation)));
        cases.push((good(107), PLANT.into(), Ok(())));
        let mut errors = 0;
        for (i, (buf, src, want)) in cases.iter().enumerate() {
            let got = feed_checked(&mut c, buf, *src, 1_000 + i as u64).unwrap();
            assert_eq!(got, *want, "keyed {keyed}, case {i}");
            if let Err(r) = got {
                *seen.entry(r.as_str()).or_default() += 1;
                errors += 1;
            }
        }
        assert_eq!(c.counters().rejected.total(), errors);
        assert_eq!(c.counters().sessions, 1, "no rejected datagram started a session");
    }
    // `old_version` needs a core set to version 2: tests/it/protocol_v2.rs.
    let mut all: Vec<&str> =
        Reject::ALL.iter().filter(|r| **r != Reject::OldVersion).map(|r| r.as_str()).collect();
    all.sort_unstable();
    let got: Vec<&str> = seen.keys().copied().collect();
    assert_eq!(got, all, "every reason reached");
}

/// One adversarial thing happening to the core.
#[derive(Debug, Clone)]
enum Op {
    /// The next sample (seq + 1), `dt` plant seconds on, at `temp`.
    Next { dt: f64, temp: f64 },
    /// A sample `back` seqs before the next one (duplicate, reordered or replayed).
    Old { back: u64, dt: f64 },
    /// A restarted plant: seq and plant time from 0.
    Restart,
    /// The next sample with one byte overwritten.
    Poke { at: usize, val: u8 },
    /// The next sample cut or padded to `len` bytes.
    Resize { len: usize },
    /// A sample at an arbitrary time, seq and temperature.
    Wild { seq: u64, t: f64, temp: f64, stamp: u64 },
    /// A command (wrong kind, or malformed).
    Cmd { u: f64, mode: u8, reserved: u8 },
    /// The next sample from another address.
    Foreign,
    /// Random bytes.
    Bytes(Vec<u8>),
    /// A tick: the command of this tick.
    Poll { dt_ns: u64, misses: u64, unix: u64 },
}

fn temperature() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => 455.0..467.0,
        2 => any::<f64>(),
        1 => 0.0..6000.0,
        1 => proptest::sample::select(vec![
            f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, f64::MIN, f64::MIN_POSITIVE,
            -0.0, 0.0, 200.0, 800.0, 199.99, 800.01, 5000.0, 1e300, -273.15,
        ]),
    ]
}

fn plant_time() -> impl Strategy<Value = f64> {
    prop_oneof![
        2 => 0.0..1e4,
        1 => any::<f64>(),
        1 => proptest::sample::select(vec![
            0.0, -0.0, 1e-300, 59.9, 60.1, 1e9, 1e16, 1e300, f64::MAX, -1.0, f64::NAN,
            f64::INFINITY,
        ]),
    ]
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        6 => (prop_oneof![4 => Just(0.1), 1 => 0.0..2.0, 1 => 0.0..100.0], temperature())
            .prop_map(|(dt, temp)| Op::Next { dt, temp }),
        2 => (0u64..80, -1.0..1.0).prop_map(|(back, dt)| Op::Old { back, dt }),
        1 => Just(Op::Restart),
        1 => (0usize..40, any::<u8>()).prop_map(|(at, val)| Op::Poke { at, val }),
        1 => (0usize..80).prop_map(|len| Op::Resize { len }),
        2 => (prop_oneof![any::<u64>(), 0u64..200], plant_time(), temperature(), any::<u64>())
            .prop_map(|(seq, t, temp, stamp)| Op::Wild { seq, t, temp, stamp }),
        1 => (prop_oneof![any::<f64>(), 0.0..2e-3], 0u8..4, prop_oneof![Just(0u8), any::<u8>()])
            .prop_map(|(u, mode, reserved)| Op::Cmd { u, mode, reserved }),
        1 => Just(Op::Foreign),
        1 => proptest::collection::vec(any::<u8>(), 0..90).prop_map(Op::Bytes),
        6 => (prop_oneof![0u64..2_000_000, 0u64..2_000_000_000], 0u64..20, any::<u64>())
            .prop_map(|(dt_ns, misses, unix)| Op::Poll { dt_ns, misses, unix }),
    ]
}

fn controller_configs() -> impl Strategy<Value = (ControllerConfig, bool)> {
    let modes = prop_oneof![Just(ControlMode::Filtered), Just(ControlMode::Unfiltered)];
    let plaus = prop_oneof![Just((200.0, 800.0)), Just((0.0, 5000.0))];
    let filter = proptest::sample::select(core_filter_specs());
    (modes, plaus, filter, any::<bool>(), any::<bool>()).prop_map(
        |(mode, (lo, hi), filter, keyed, gated)| {
            let mut c = ControllerConfig { mode, filter, ..ControllerConfig::default() };
            c.innovation_gate.enabled = gated;
            c.plausibility.temperature_min_k = lo;
            c.plausibility.temperature_max_k = hi;
            (c, keyed)
        },
    )
}

fn estimate_is_sane(c: &ControllerCore) -> Result<(), TestCaseError> {
    let e = c.estimate();
    let n = 2 + e.n_params;
    prop_assert!(e.x.iter().all(|v| v.is_finite()), "{:?}", e);
    prop_assert!(e.params[..e.n_params].iter().all(|v| v.is_finite()), "{:?}", e);
    prop_assert!(e.p_diag[..n].iter().all(|v| v.is_finite() && *v > 0.0), "{:?}", e);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Whatever arrives, every rejection is counted exactly once under its own reason, the
    /// estimate stays finite with a positive diagonal of P, and every command is a finite U
    /// the plant accepts: in normal mode one of the law's three values, in fail-safe mode the
    /// fail-safe U. No NaN is ever sent.
    #[test]
    fn prop_the_core_counts_every_rejection_and_never_commands_a_bad_u(
        (cfg, keyed) in controller_configs(),
        ops in proptest::collection::vec(op(), 1..160),
    ) {
        let k = key();
        let kk = keyed.then_some(&k);
        let mut c = core_of(&cfg, keyed.then(|| k.clone()));
        let (lower, upper) = (cfg.control.u_lower_cal_cm2_s_k, cfg.control.u_upper_cal_cm2_s_k);
        let u_d = cfg.physical.design_u_cal_cm2_s_k;
        let fail_safe = cfg.fail_safe_u();
        let limits = CommandLimits { u_min: lower, u_max: upper };
        let (mut seq, mut t, mut now) = (0u64, 0.0f64, 0u64);
        let mut errors = 0u64;
        for op in ops {
            now += 1000;
            let (buf, src): (Vec<u8>, SocketAddr) = match op {
                Op::Next { dt, temp } => (sample_bytes(seq, t + dt, temp, kk), PLANT.into()),
                Op::Old { back, dt } => {
                    (sample_bytes(seq.saturating_sub(back), (t + dt).max(0.0), 460.0, kk),
                     PLANT.into())
                }
                // Its clock later than every stamp of `Next` (1e9 + seq).
                Op::Restart => (sample_bytes_at(0, 0.0, 460.0, 1 << 62 | now, kk), PLANT.into()),
                Op::Poke { at, val } => {
                    let mut b = sample_bytes(seq, t + 0.1, 460.0, kk);
                    b[at] = val;
                    (b, PLANT.into())
                }
                Op::Resize { len } => {
                    let mut b = sample_bytes(seq, t + 0.1, 460.0, kk);
                    b.resize(len, 0);
                    (b, PLANT.into())
                }
                Op::Wild { seq, t, temp, stamp } => {
                    let mut b = [0u8; MAX_DATAGRAM];
                    let s = Sample { seq, plant_time_s: t, temperature_k: temp, sent_unix_ns: stamp };
                    let n = protocol::encode_sample(&s, kk, &mut b);
                    (b[..n].to_vec(), PLANT.into())
                }
                Op::Cmd { u, mode, reserved } => {
                    let mut b = command_bytes(u, None);
                    b[32] = mode;
                    b[39] = reserved;
                    (if keyed { seal(&b) } else { b }, PLANT.into())
                }
                Op::Foreign => {
                    (sample_bytes(seq, t + 0.1, 460.0, kk), ([127, 0, 0, 1], 4242).into())
                }
                Op::Bytes(b) => (b, PLANT.into()),
                Op::Poll { dt_ns, misses, unix } => {
                    now += dt_ns;
                    let cmd = c.poll_command(MonoNs(now), UnixNs(unix), misses);
                    let u = cmd.u_cal_cm2_s_k;
                    prop_assert!(u.is_finite(), "{:?}", cmd);
                    match cmd.mode {
                        Mode::Normal => prop_assert!(
                            u == lower || u == upper || u == u_d,
                            "normal U {} is none of {}, {}, {}", u, lower, upper, u_d
                        ),
                        Mode::FailSafe => prop_assert_eq!(u, fail_safe),
                    }
                    prop_assert_eq!(protocol::check_command(&cmd, &limits), Ok(()));
                    let mut out = [0u8; MAX_DATAGRAM];
                    let n = protocol::encode_command(&cmd, kk, &mut out);
                    prop_assert_eq!(protocol::decode_command(&out[..n], kk), Ok(cmd));
                    estimate_is_sane(&c)?;
                    continue;
                }
            };
            match feed_checked(&mut c, &buf, src, now)? {
                Ok(()) => {
                    let l = c.last_sample().unwrap();
                    seq = l.seq + 1;
                    t = l.plant_time_s;
                }
                Err(_) => errors += 1,
            }
            estimate_is_sane(&c)?;
        }
        prop_assert_eq!(c.counters().rejected.total(), errors);
        prop_assert_eq!(c.counters().rejected.iter().map(|(_, n)| n).sum::<u64>(), errors);
    }
}

/// One late copy of one of a session's first 16 samples: reordered by the network, or
/// replayed by anyone who saw it (it verifies under the key, which does not change within a
/// session). `SessionWindow::check` (src/core/session.rs) takes a sequence number below 16 after a
/// highest of at least 64 for a restarted plant and opens a new session, and its straggler
/// rule refuses what is far ahead of the new count: without more, that would be every genuine
/// sample from then on, and the controller would stay fail-safe until the plant restarted;
/// so the window follows the old stream again after a few stragglers. The genuine stream
/// must go on.
#[test]
fn a_late_copy_of_an_early_sample_does_not_lock_out_the_genuine_stream() {
    let k = key();
    let mut c = core_of(&ControllerConfig::default(), Some(k.clone()));
    let ms = 1_000_000;
    let mut early = None;
    for seq in 0..200u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        if seq == 3 {
            early = Some(b.clone());
        }
        c.handle_datagram(&b, PLANT.into(), seq * ms).unwrap();
    }
    let late = c.handle_datagram(&early.unwrap(), PLANT.into(), 200 * ms);
    let mut accepted = 0;
    for seq in 200..300u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        accepted += u64::from(c.handle_datagram(&b, PLANT.into(), (seq + 1) * ms).is_ok());
    }
    let cmd = c.poll_command(MonoNs(750 * ms), UnixNs(0), 0);
    assert!(
        accepted >= 90 && cmd.mode == Mode::Normal,
        "after the late copy ({late:?}, sessions {}), {accepted} of 100 genuine samples \
         accepted, {:?} refused as replay; mode {:?} ({})",
        c.counters().sessions,
        c.counters().rejected.get(Reject::Replay),
        cmd.mode,
        c.reasons().describe()
    );
}

/// The other side of the same rule: the plant really restarted, and then a few datagrams of
/// its old session arrive late (queued in the network or in a stalled controller's socket,
/// or replayed: they verify under a key that outlived the restart). Refusing them is right;
/// taking them for the live stream after a few refusals (an earlier fix of the test above)
/// made the controller follow the dead old session and refuse the restarted plant's samples as
/// `replay` until its count passed the old range, which after a long session is days. Now only
/// a run of `MAX_STRAGGLERS` counting up with nothing of the new session between them is
/// followed (src/core/session.rs).
#[test]
fn stragglers_of_the_old_session_do_not_lock_out_a_restarted_plant() {
    let k = key();
    let mut c = core_of(&ControllerConfig::default(), Some(k.clone()));
    let ms = 1_000_000;
    let mut now = 0;
    let mut old = Vec::new();
    for seq in 0..1000u64 {
        let b = sample_bytes(seq, seq as f64 * 0.1, 460.91, Some(&k));
        if seq >= 997 {
            old.push(b.clone());
        }
        now += ms;
        c.handle_datagram(&b, PLANT.into(), now).unwrap();
    }
    // The plant restarts: seq and plant time from 0, its clock on.
    for seq in 0..30u64 {
        now += ms;
        let b = sample_bytes_at(seq, seq as f64 * 0.1, 460.91, 2_000_000_000 + seq, Some(&k));
        c.handle_datagram(&b, PLANT.into(), now).unwrap();
    }
    let late: Vec<_> = old.iter().map(|b| c.handle_datagram(b, PLANT.into(), now)).collect();
    let mut accepted = 0;
    for seq in 30..130u64 {
        now += ms;
        let b = sample_bytes_at(seq, seq as f64 * 0.1, 460.91, 2_000_000_000 + seq, Some(&k));
        accepted += u64::from(c.handle_datagram(&b, PLANT.into(), now).is_ok());
    }
    assert!(
        accepted >= 90,
        "after the old session's stragglers ({late:?}), {accepted} of the restarted plant's \
         next 100 samples accepted; sessions {}",
        c.counters().sessions
    );
}

/// The law works in u = U/U^d, and (U*/U^d)·U^d can be one ulp above U* (U* = 1.125e-3 with
/// U^d = 5e-4 gives 1.1250000000000001e-3). A plant whose `u_max_cal_cm2_s_k` is the
/// controller's U*, as `scenario::configs_for` sets it, would then refuse every maximum-cooling
/// command as `implausible`, so `poll_command` clamps the command to the configured bounds.
/// Every bound from 5e-6 to 1e-2 in steps of 5e-6: the command is inside it and a plant with
/// that limit applies it.
#[test]
fn the_commanded_u_never_exceeds_the_configured_bounds() {
    let m = model();
    let ctrl: SocketAddr = ([127, 0, 0, 1], 9100).into();
    let mut offenders = Vec::new();
    for i in 1..=2000 {
        // 5e-6 … 1e-2 in steps of 5e-6, as an operator would write them.
        let upper: f64 = format!("{}e-6", 5 * i).parse().unwrap();
        let mut cfg = ControllerConfig::default();
        cfg.innovation_gate.enabled = false;
        cfg.control.u_upper_cal_cm2_s_k = upper;
        cfg.control.open_loop_u_cal_cm2_s_k = upper.min(5e-4);
        // Below U^d (5e-4) no set point can be held and the daemon's setup refuses the config
        // (`operator.setpoint_k`); the core's clamp is what is tested here, on every bound.
        cfg.plant = PLANT.into();
        let mut c = ControllerSetup::in_process("test", cfg).unwrap().core(None, 0);
        // Too hot: β < 0, maximum cooling (U*).
        for k in 0..30u64 {
            let b = sample_bytes(k, k as f64 * 0.1, 480.0, None);
            c.handle_datagram(&b, PLANT.into(), k * 1000).unwrap();
        }
        let cmd = c.poll_command(MonoNs(31_000), UnixNs(0), 0);
        assert_eq!(cmd.mode, Mode::Normal);
        let limits = CommandLimits { u_min: 0.0, u_max: upper };
        let mut p = PlantCore::new(
            PlantSettings {
                controller: ctrl,
                key: None,
                limits,
                command_timeout_ns: 1_000_000_000,
                fail_safe_u_cal_cm2_s_k: upper,
                initial_u_cal_cm2_s_k: 0.0,
                max_step_s: 0.025,
                version: Default::default(),
            },
            m,
            m.to_state(3.531e-7, 460.91),
            cstrctl::core::noise::Noise::new(
                cstrctl::core::noise::NoiseModel::default(),
                m.psi,
                350.0,
                1,
            ),
            0,
        );
        let mut b = [0u8; MAX_DATAGRAM];
        let n = protocol::encode_command(&cmd, None, &mut b);
        let applied = p.handle_datagram(&b[..n], ctrl, 1, 0.0);
        // Applied, and U* to within round-off (one ulp below is harmless, above is refused).
        let close = (p.u() - upper).abs() <= 1e-12 * upper;
        if protocol::check_command(&cmd, &limits).is_err() || applied.is_err() || !close {
            offenders.push((upper, cmd.u_cal_cm2_s_k, applied));
        }
    }
    assert!(
        offenders.is_empty(),
        "{} of 2000 bounds give a maximum-cooling command the plant does not apply, e.g. {:?}",
        offenders.len(),
        &offenders[..offenders.len().min(5)]
    );
}

// ---------------------------------------------------------------------------------------------
// Issue 22: replayed session starts, both directions, and the clock of a sample stream.

/// What the network does to an authenticated stream between plant and controller.
#[derive(Debug, Clone)]
enum SessionOp {
    /// The plant's next sample, `dt` plant seconds on.
    Live { dt: f64 },
    /// The plant restarts: seq and plant time from 0, its wall clock later than before.
    Restart,
    /// The `i`-th datagram captured so far, sent again (modulo how many there are).
    Replay(usize),
    /// The controller's next command, answering the newest sample it has.
    Command,
    /// The controller restarts: its commands count from 1 again, and answer no sample until
    /// it has one.
    ControllerRestart,
    /// The `i`-th command captured so far, sent again to the plant.
    ReplayCommand(usize),
}

fn session_op() -> impl Strategy<Value = SessionOp> {
    prop_oneof![
        12 => prop_oneof![4 => Just(0.1), 1 => 0.0..1.0].prop_map(|dt| SessionOp::Live { dt }),
        1 => Just(SessionOp::Restart),
        4 => any::<usize>().prop_map(SessionOp::Replay),
        6 => Just(SessionOp::Command),
        1 => Just(SessionOp::ControllerRestart),
        3 => any::<usize>().prop_map(SessionOp::ReplayCommand),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// With a key, whatever an attacker replays of what it captured, in either direction:
    /// no replayed datagram is used twice, none opens a session (the sessions counted are
    /// the genuine restarts' at most), a refused one leaves the estimate as it was, and every
    /// refusal is counted once. Genuine restarts after a long enough session are followed.
    #[test]
    fn prop_replayed_datagrams_never_open_a_session_or_count_twice(
        ops in proptest::collection::vec(session_op(), 1..400),
    ) {
        let k = key();
        let cfg = ControllerConfig::default();
        let mut c = core_of(&cfg, Some(k.clone()));
        let ctrl: SocketAddr = ([127, 0, 0, 1], 9100).into();
        let m = model();
        let plant_settings = PlantSettings {
            controller: ctrl,
            key: Some(k.clone()),
            limits: CommandLimits { u_min: 0.0, u_max: 1.5e-3 },
            command_timeout_ns: u64::MAX / 4,
            fail_safe_u_cal_cm2_s_k: 1.5e-3,
            initial_u_cal_cm2_s_k: 5e-4,
            max_step_s: 0.025,
            version: Default::default(),
        };
        let new_plant = || {
            PlantCore::new(
                plant_settings.clone(),
                m,
                m.to_state(3.531e-7, 460.91),
                cstrctl::core::noise::Noise::new(
                    cstrctl::core::noise::NoiseModel::default(), m.psi, 350.0, 1),
                0,
            )
        };
        let mut p = new_plant();
        let (mut seq, mut t, mut wall) = (0u64, 0.0f64, 1_000_000_000u64);
        let mut captured: Vec<Vec<u8>> = Vec::new();
        let mut commands: Vec<Vec<u8>> = Vec::new();
        let (mut restarts, mut ctrl_restarts) = (0u64, 0u64);
        let mut cmd_seq = 0u64;
        let mut now = 0u64;
        let mut errors = 0u64;
        for op in ops {
            now += 1_000_000;
            wall += 1_000_000;
            match op {
                SessionOp::Live { dt } => {
                    t += dt;
                    let b = sample_bytes_at(seq, t, 460.91, wall, Some(&k));
                    seq += 1;
                    captured.push(b.clone());
                    errors += u64::from(feed_checked(&mut c, &b, PLANT.into(), now)?.is_err());
                }
                SessionOp::Restart => {
                    restarts += 1;
                    (seq, t) = (0, 0.0);
                    let b = sample_bytes_at(seq, t, 460.91, wall, Some(&k));
                    seq += 1;
                    captured.push(b.clone());
                    errors += u64::from(feed_checked(&mut c, &b, PLANT.into(), now)?.is_err());
                }
                SessionOp::Replay(i) if !captured.is_empty() => {
                    let b = captured[i % captured.len()].clone();
                    let (sessions, est) = (c.counters().sessions, c.estimate());
                    let r = feed_checked(&mut c, &b, PLANT.into(), now)?;
                    prop_assert!(r.is_err(), "a replayed sample was accepted");
                    prop_assert_eq!(c.counters().sessions, sessions);
                    prop_assert_eq!(c.estimate(), est);
                    errors += 1;
                }
                SessionOp::Replay(_) => {}
                SessionOp::Command => {
                    cmd_seq += 1;
                    let reply_to = c.last_sample().map_or(0, |l| l.seq);
                    let cmd = Command { seq: cmd_seq, reply_to, u_cal_cm2_s_k: 1e-3, mode: Mode::Normal };
                    let mut b = [0u8; MAX_DATAGRAM];
                    let n = protocol::encode_command(&cmd, Some(&k), &mut b);
                    commands.push(b[..n].to_vec());
                    let _ = p.handle_datagram(&b[..n], ctrl, now, t);
                }
                SessionOp::ControllerRestart => {
                    ctrl_restarts += 1;
                    cmd_seq = 0;
                }
                SessionOp::ReplayCommand(i) if !commands.is_empty() => {
                    let b = commands[i % commands.len()].clone();
                    let (sessions, u) = (p.counters().sessions, p.u());
                    prop_assert!(p.handle_datagram(&b, ctrl, now, t).is_err(), "a replayed command was applied");
                    prop_assert_eq!((p.counters().sessions, p.u()), (sessions, u));
                }
                SessionOp::ReplayCommand(_) => {}
            }
            // The plant's own count of samples, which its commands' `reply_to` refer to.
            let _ = p.make_sample(now, wall);
        }
        prop_assert!(c.counters().sessions <= restarts + 1, "{} sessions, {} restarts", c.counters().sessions, restarts);
        prop_assert!(p.counters().sessions <= ctrl_restarts + 1);
        prop_assert_eq!(c.counters().rejected.total(), errors);
    }
}

/// Issue 22, point 2 at the level of the whole core, with a key: the captured first sample of
/// the session in force (seq 3, as in the attack run), sent again after 100 s. It used to open
/// a new session and restart the filter from its prior (a +5.37 K excursion at will).
#[test]
fn a_replayed_session_start_does_not_restart_the_filter() {
    let k = key();
    let mut c = core_of(&ControllerConfig::default(), Some(k.clone()));
    let ms = 1_000_000;
    let wall = |seq: u64| 1_700_000_000_000_000_000 + seq * 100 * ms;
    let first = sample_bytes_at(3, 0.3, 460.91, wall(3), Some(&k));
    c.handle_datagram(&first, PLANT.into(), 0).unwrap();
    for seq in 4..1000u64 {
        let b = sample_bytes_at(seq, seq as f64 * 0.1, 460.91, wall(seq), Some(&k));
        c.handle_datagram(&b, PLANT.into(), seq * ms).unwrap();
    }
    let est = c.estimate();
    assert_eq!(c.handle_datagram(&first, PLANT.into(), 1000 * ms), Err(Reject::OldSession));
    assert_eq!((c.counters().sessions, c.estimate()), (1, est), "the filter did not restart");
    // The live stream is followed without a pause.
    for seq in 1000..1010u64 {
        let b = sample_bytes_at(seq, seq as f64 * 0.1, 460.91, wall(seq), Some(&k));
        c.handle_datagram(&b, PLANT.into(), (seq + 1) * ms).unwrap();
    }
    // A plant whose clock stepped back across its restart is refused the same way (the
    // daemon logs it once, in words); one whose clock went on is a new session.
    let stepped_back = sample_bytes_at(0, 0.0, 460.91, wall(500), Some(&k));
    assert_eq!(c.handle_datagram(&stepped_back, PLANT.into(), 1011 * ms), Err(Reject::OldSession));
    let restarted = sample_bytes_at(0, 0.0, 460.91, wall(2000), Some(&k));
    c.handle_datagram(&restarted, PLANT.into(), 1012 * ms).unwrap();
    assert_eq!(c.counters().sessions, 2);
}
