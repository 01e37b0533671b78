#!/usr/bin/env python3
"""A plant peer for cstrctl's controller, written from docs/PROTOCOL.md alone (version 2).

It is not the reactor: its temperature relaxes towards a value set by the U it applies
(dT/dt = (T_eq(U) - T) / 20 s, T_eq from 500 K at U = 0 to 420 K at the upper bound), so a
controller can steer it. It sends a version-2 sample every `--period-ms` of wall time
(`--dt-s` of plant time), applies every valid version-2 command on receipt, reports what it
applied in each sample's read-back, goes to its fail-safe U after `--timeout-ms` without a
command, and prints a JSON summary on stdout when done.

Standard library only (socket, struct, hmac, hashlib).
"""

import argparse
import hashlib
import hmac
import json
import math
import socket
import struct
import time

SAMPLE = struct.Struct('<4sBBHQddQQdddB7s')   # 80 bytes, version 2
COMMAND = struct.Struct('<4sBBHQQdB7sQ32s')   # 80 bytes, version 2
U_MAX = 0.0015


def addr(s):
    host, port = s.rsplit(':', 1)
    return host, int(port)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--listen', required=True)
    ap.add_argument('--controller', required=True)
    ap.add_argument('--key-hex', default=None)
    ap.add_argument('--samples', type=int, default=300)
    ap.add_argument('--period-ms', type=float, default=10.0)
    ap.add_argument('--dt-s', type=float, default=0.1)
    ap.add_argument('--timeout-ms', type=float, default=200.0)
    a = ap.parse_args()
    key = bytes.fromhex(a.key_hex) if a.key_hex else None
    ctl = addr(a.controller)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(addr(a.listen))
    sock.setblocking(False)

    rejected = {}
    def reject(reason):
        rejected[reason] = rejected.get(reason, 0) + 1

    temp = 440.0
    u_now, u_start, u_since = 5e-4, 5e-4, 0.0
    mode, applied_seq = 0, 0          # 0 initial, 1 commanded, 2 fail-safe
    highest = None                    # replay window: only increasing seq here
    last_cmd = time.monotonic()
    commands, fail_safe_commands, modes_seen = 0, 0, set()
    deadline_ns = 0
    seq = 0
    t_plant = 0.0
    start = time.monotonic()

    def set_u(u, now_plant):
        nonlocal u_now, u_since
        if u != u_now:
            u_since = now_plant
        u_now = u

    def receive(now_plant):
        nonlocal mode, applied_seq, highest, last_cmd, commands, fail_safe_commands, deadline_ns
        while True:
            try:
                d, src = sock.recvfrom(200)
            except BlockingIOError:
                return
            if src != ctl:
                reject('source'); continue
            if len(d) not in (40, 72, 80, 112):
                reject('length'); continue
            if d[0:4] != b'CSTR':
                reject('magic'); continue
            if d[4] != 2:
                reject('version'); continue
            if d[5] not in (1, 2):
                reject('kind'); continue
            flags = struct.unpack_from('<H', d, 6)[0]
            if flags & ~1:
                reject('flags'); continue
            tagged = bool(flags & 1)
            if len(d) != 80 + (32 if tagged else 0):
                reject('length'); continue
            if key is not None and not tagged:
                reject('tag_missing'); continue
            if key is None and tagged:
                reject('tag_unexpected'); continue
            if key is not None and not hmac.compare_digest(
                    d[80:112], hmac.new(key, d[:80], hashlib.sha256).digest()):
                reject('tag_invalid'); continue
            if d[5] != 2:
                reject('wrong_kind'); continue
            (_, _, _, _, cseq, reply_to, u, cmode, res1, fs_after, res2) = COMMAND.unpack(d[:80])
            if any(res1) or any(res2):
                reject('reserved'); continue
            if cmode not in (0, 1):
                reject('mode'); continue
            if not math.isfinite(u):
                reject('non_finite'); continue
            if u < 0:
                reject('out_of_range'); continue
            if u > U_MAX:
                reject('implausible'); continue
            if highest is not None and cseq <= highest:
                reject('replay'); continue
            highest = cseq
            set_u(u, now_plant)
            mode, applied_seq = 1, cseq
            deadline_ns = fs_after
            last_cmd = time.monotonic()
            commands += 1
            fail_safe_commands += cmode == 1

    for k in range(a.samples):
        due = start + k * a.period_ms / 1000.0
        while True:
            now = time.monotonic()
            # Plant time runs with wall time between samples: a command applies at its receipt.
            now_plant = t_plant + max(0.0, now - (due - a.period_ms / 1000.0)) / (a.period_ms / 1000.0) * a.dt_s
            receive(min(now_plant, k * a.dt_s))
            timeout = a.timeout_ms / 1000.0
            if deadline_ns:
                timeout = min(timeout, deadline_ns / 1e9)
            if mode != 2 and now - last_cmd > timeout:
                set_u(U_MAX, min(now_plant, k * a.dt_s))
                mode, highest = 2, None
            if now >= due:
                break
            time.sleep(min(0.001, due - now))
        # Integrate to this sample's plant time with the U applied (piecewise, as reported).
        t1 = k * a.dt_s
        t_eq = lambda u: 500.0 - 80.0 * u / U_MAX
        if k > 0:
            split = min(max(u_since, t_plant), t1)
            for (ua, ta, tb) in ((u_start, t_plant, split), (u_now, split, t1)):
                temp = t_eq(ua) + (temp - t_eq(ua)) * math.exp(-(tb - ta) / 20.0)
        t_plant = t1
        modes_seen.add(mode)
        body = SAMPLE.pack(b'CSTR', 2, 1, 1 if key else 0, seq, t_plant, temp,
                           time.time_ns(), applied_seq, u_now, min(u_since, t_plant), u_start,
                           mode, bytes(7))
        if key is not None:
            body += hmac.new(key, body, hashlib.sha256).digest()
        sock.sendto(body, ctl)
        seq += 1
        u_start = u_now

    print(json.dumps({
        'samples': seq,
        'commands': commands,
        'fail_safe_commands': fail_safe_commands,
        'rejected': rejected,
        'last_u': u_now,
        'last_temperature_k': temp,
        'modes_seen': sorted(modes_seen),
    }))


if __name__ == '__main__':
    main()
