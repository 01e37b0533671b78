#!/usr/bin/env python3
"""A version-1 controller for cstrctl's plant, written from docs/PROTOCOL.md alone.

It only replies: it sends nothing until it has a sample, then one command in reply to each
sample it accepts (`reply_to` = that sample's seq), as a controller written from version 1
naturally does. It reads version 1 only: a datagram of any other length is refused as
`length`, as a version-1 receiver must (PROTOCOL.md, "Validation and rejection reasons").

Its law is its own, not cstrctl's: a PI law, U = U^d + gain * (e + I / reset_s) with
e = T_f - T^d and I the integral of e over plant time, clamped to the bounds of U (the integral
held while U is clamped), on T_f, an exponential average of the measured temperature (the
plant's noise is tens of kelvin).
It runs until no sample has come for `--quiet-s` (the plant stopped) and prints a JSON
summary on stdout.

Standard library only (socket, struct, hmac, hashlib).
"""

import argparse
import hashlib
import hmac
import json
import math
import socket
import struct
import sys
import time

SAMPLE = struct.Struct('<4sBBHQddQ')      # 40 bytes, version 1
COMMAND = struct.Struct('<4sBBHQQdB7s')   # 40 bytes, version 1


def addr(s):
    host, port = s.rsplit(':', 1)
    return host, int(port)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--listen', required=True)
    ap.add_argument('--plant', required=True)
    ap.add_argument('--key-hex', default=None)
    ap.add_argument('--setpoint-k', type=float, default=460.91)
    ap.add_argument('--u-desired', type=float, default=5e-4)
    ap.add_argument('--u-max', type=float, default=1.5e-3)
    ap.add_argument('--gain', type=float, default=5e-5, help='cal/(cm² s K) per K')
    ap.add_argument('--reset-s', type=float, default=20.0, help='integral time, plant s')
    ap.add_argument('--smoothing', type=float, default=0.03, help='weight of a new sample')
    ap.add_argument('--quiet-s', type=float, default=3.0)
    ap.add_argument('--give-up-s', type=float, default=120.0)
    a = ap.parse_args()
    key = bytes.fromhex(a.key_hex) if a.key_hex else None
    plant = addr(a.plant)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(addr(a.listen))
    sock.settimeout(0.2)
    # For a test to start the plant once this controller can hear it.
    print(f'listening on {a.listen}', file=sys.stderr, flush=True)

    rejected = {}

    def reject(reason):
        rejected[reason] = rejected.get(reason, 0) + 1

    seq = 0                 # this controller's sequence number, +1 per datagram
    highest = None          # the highest sample seq accepted (this peer needs no window)
    last_time = None        # plant time of the newest sample applied
    t_f = None
    integral = 0.0
    samples = 0
    started = time.monotonic()
    last_sample = None
    first_sample_after_s = None
    while True:
        now = time.monotonic()
        if last_sample is not None and now - last_sample > a.quiet_s:
            break
        if last_sample is None and now - started > a.give_up_s:
            break
        try:
            d, src = sock.recvfrom(200)
        except socket.timeout:
            continue
        # The checks of PROTOCOL.md's checklist, in its order.
        if src != plant:
            reject('source'); continue
        if len(d) not in (40, 72):
            # Version 2's 80 and 112 bytes are not lengths this version knows.
            reject('length'); continue
        if d[0:4] != b'CSTR':
            reject('magic'); continue
        if d[4] != 1:
            reject('version'); continue
        if d[5] not in (1, 2):
            reject('kind'); continue
        flags = struct.unpack_from('<H', d, 6)[0]
        if flags & ~1:
            reject('flags'); continue
        tagged = bool(flags & 1)
        if len(d) != 40 + (32 if tagged else 0):
            reject('length'); continue
        if key is not None and not tagged:
            reject('tag_missing'); continue
        if key is None and tagged:
            reject('tag_unexpected'); continue
        if key is not None and not hmac.compare_digest(
                d[40:72], hmac.new(key, d[:40], hashlib.sha256).digest()):
            reject('tag_invalid'); continue
        if d[5] != 1:
            reject('wrong_kind'); continue
        (_, _, _, _, sseq, plant_time, temp, _sent_ns) = SAMPLE.unpack(d[:40])
        if not (math.isfinite(plant_time) and math.isfinite(temp)):
            reject('non_finite'); continue
        if plant_time < 0:
            reject('out_of_range'); continue
        if highest is not None and sseq <= highest:
            reject('replay'); continue
        if last_time is not None and plant_time <= last_time:
            reject('stale'); continue
        dt = 0.0 if last_time is None else plant_time - last_time
        highest, last_time = sseq, plant_time
        last_sample = now
        if first_sample_after_s is None:
            first_sample_after_s = now - started
        samples += 1
        t_f = temp if t_f is None else t_f + a.smoothing * (temp - t_f)
        e = t_f - a.setpoint_k
        u = a.u_desired + a.gain * (e + integral / a.reset_s)
        if 0.0 < u < a.u_max:
            integral += e * dt
        u = min(max(u, 0.0), a.u_max)
        body = COMMAND.pack(b'CSTR', 1, 2, 1 if key else 0, seq, sseq, u, 0, bytes(7))
        if key is not None:
            body += hmac.new(key, body, hashlib.sha256).digest()
        sock.sendto(body, plant)
        seq += 1

    print(json.dumps({
        'samples': samples,
        'commands': seq,
        'rejected': rejected,
        'first_sample_after_s': first_sample_after_s,
        'last_filtered_temperature_k': t_f,
    }))


if __name__ == '__main__':
    main()
