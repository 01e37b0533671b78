#!/usr/bin/env python3
r"""bench/ctl_flood.py: load a controller's control socket while it runs (docs/PERFORMANCE.md,
"The control socket under a flood").

    python3 bench/ctl_flood.py SOCKET [--rate 1000] [--duration 6] [--wait 20]

Waits up to --wait s for SOCKET to appear, then for --duration s sends --rate `status`
requests per second, each on a connection of its own (connect, request, read the reply,
close), paced on absolute times; beside them one client that connects and never sends and one
that sends requests and never reads its replies. Prints one JSON line: requests answered,
failed, the achieved rate, and how many requests the never-reading client got written before
the server closed it.
"""
import argparse, json, os, socket, sys, threading, time

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("socket")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--wait", type=float, default=20.0)
    a = ap.parse_args()
    t0 = time.monotonic()
    while not os.path.exists(a.socket):
        if time.monotonic() - t0 > a.wait:
            sys.exit(f"{a.socket}: not there within {a.wait} s")
        time.sleep(0.01)
    time.sleep(0.2)
    silent = socket.socket(socket.AF_UNIX)
    silent.connect(a.socket)
    deaf = socket.socket(socket.AF_UNIX)
    deaf.connect(a.socket)
    deaf.settimeout(5)
    deaf_sent = [0]
    def never_read():
        req = b'{"cmd":"status"}\n' * 64
        try:
            while deaf_sent[0] < 200000:
                deaf.sendall(req)
                deaf_sent[0] += 64
        except OSError:
            pass
    th = threading.Thread(target=never_read, daemon=True)
    th.start()
    ok = failed = 0
    n = int(a.rate * a.duration)
    start = time.monotonic()
    for i in range(n):
        due = start + i / a.rate
        d = due - time.monotonic()
        if d > 0:
            time.sleep(d)
        try:
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(5)
            s.connect(a.socket)
            s.sendall(b'{"cmd":"status"}\n')
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
            s.close()
            if b'"ok":true' in buf:
                ok += 1
            else:
                failed += 1
        except OSError:
            failed += 1
    took = time.monotonic() - start
    th.join(timeout=10)
    print(json.dumps({"answered": ok, "failed": failed, "seconds": round(took, 3),
                      "rate": round(ok / took, 1), "never_reading_client_sent": deaf_sent[0]}))

if __name__ == "__main__":
    main()
