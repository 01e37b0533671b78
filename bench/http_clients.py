#!/usr/bin/env python3
r"""bench/http_clients.py: the observers of bench/http_cost.sh, against a controller's endpoint.

    python3 bench/http_clients.py HOST:PORT [--wait 20]

Waits up to --wait s for HOST:PORT to accept, then until SIGTERM: a scrape of /metrics every
second (paced on absolute times, a connection each, as Prometheus does at scrape_interval 1s)
and, beside it, one client of /trend/events that reads everything (a page left open). Prints
one JSON line at the end: scrapes answered and failed, event bytes and events received.
"""
import argparse, json, signal, socket, sys, threading, time


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("addr")
    ap.add_argument("--wait", type=float, default=20.0)
    a = ap.parse_args()
    host, port = a.addr.rsplit(":", 1)
    port = int(port)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    t0 = time.monotonic()
    while True:
        try:
            socket.create_connection((host, port), timeout=1).close()
            break
        except OSError:
            if time.monotonic() - t0 > a.wait or stop.is_set():
                print(json.dumps({"error": f"{a.addr}: no endpoint within {a.wait} s"}))
                return
            time.sleep(0.01)
    got = {"event_bytes": 0, "events": 0}

    def events():
        try:
            s = socket.create_connection((host, port), timeout=5)
            s.sendall(f"GET /trend/events HTTP/1.1\r\nHost: {a.addr}\r\n\r\n".encode())
            while not stop.is_set():
                b = s.recv(65536)
                if not b:
                    break
                got["event_bytes"] += len(b)
                got["events"] += b.count(b"\nevent: ") + b.startswith(b"event: ")
        except OSError:
            pass

    th = threading.Thread(target=events, daemon=True)
    th.start()
    ok = failed = 0
    start = time.monotonic()
    i = 0
    while not stop.is_set():
        try:
            s = socket.create_connection((host, port), timeout=5)
            s.sendall(f"GET /metrics HTTP/1.1\r\nHost: {a.addr}\r\nConnection: close\r\n\r\n".encode())
            data = b""
            while True:
                b = s.recv(65536)
                if not b:
                    break
                data += b
            ok += data.startswith(b"HTTP/1.1 200")
            failed += not data.startswith(b"HTTP/1.1 200")
        except OSError:
            failed += 1
        i += 1
        stop.wait(max(0.0, start + i - time.monotonic()))
    print(json.dumps({"scrapes_ok": ok, "scrapes_failed": failed, **got}))


if __name__ == "__main__":
    sys.exit(main())
