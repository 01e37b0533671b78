# The controller's RSS with a full trend ring: idle, with N stalled /trend/events clients (connected,
# the request sent, never read), after they close (docs/PERFORMANCE.md, section 12).
# python3 bench/trend_stalled.py BINARY N [POINTS [TEST_HOOKS_JSON]]: the shipped configs on free
# loopback ports, the recorder off, http.max_connections 1024, idle_timeout_s 300; waits for
# POINTS in the ring (6000: ten minutes of running; or the hooks' trend_prefill_points).
import json, os, resource, socket, subprocess, sys, tempfile, time, urllib.request
exe, n = sys.argv[1], int(sys.argv[2]); fill = int(sys.argv[3]) if len(sys.argv) > 3 else 6000
hooks = sys.argv[4] if len(sys.argv) > 4 else None
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))
def free_udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); p = s.getsockname()[1]; s.close(); return p
def free_tcp():
    s = socket.socket(); s.bind(("127.0.0.1", 0)); p = s.getsockname()[1]; s.close(); return p
d = tempfile.mkdtemp(prefix="m34-")
cp, pp, hp = free_udp(), free_udp(), free_tcp()
repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
c = json.load(open(f"{repo}/config/controller.json"))
c.update(listen=f"127.0.0.1:{cp}", plant=f"127.0.0.1:{pp}", stats_path=f"{d}/stats.json",
         http={"listen": f"127.0.0.1:{hp}", "max_connections": 1024, "idle_timeout_s": 300}, log={"target": "stderr"})
c["recorder"]["enabled"] = False
c.pop("control_socket", None)
p = json.load(open(f"{repo}/config/plant.json"))
p.update(listen=f"127.0.0.1:{pp}", controller=f"127.0.0.1:{cp}", record_path=None, summary_path=None,
         http={"listen": None}, log={"target": "stderr"})
json.dump(c, open(f"{d}/c.json", "w")); json.dump(p, open(f"{d}/p.json", "w"))
env = dict(os.environ); env.pop("NOTIFY_SOCKET", None)
cenv = dict(env)
if hooks: cenv["CSTRCTL_TEST_HOOKS"] = hooks
ctrl = subprocess.Popen([exe, "controller", "--config", f"{d}/c.json"], cwd=d, env=cenv,
                        stdout=open(f"{d}/c.out", "w"), stderr=open(f"{d}/c.log", "w"))
plant = subprocess.Popen([exe, "plant", "--config", f"{d}/p.json"], cwd=d, env=env,
                         stdout=open(f"{d}/p.out", "w"), stderr=open(f"{d}/p.log", "w"))
def rss():
    for l in open(f"/proc/{ctrl.pid}/status"):
        if l.startswith("VmRSS:"): return int(l.split()[1]) / 1024
def data():
    try: return json.load(urllib.request.urlopen(f"http://127.0.0.1:{hp}/trend/data", timeout=30))
    except Exception: return None
t0 = time.time()
while True:
    v = data()
    if v and len(v["points"]) >= fill: break
    if ctrl.poll() is not None: print(open(f"{d}/c.log").read()); sys.exit(1)
    time.sleep(5)
v = data(); print(flush=True); print(f"ring {len(v['points'])} points after {time.time()-t0:.0f} s; reset json {len(json.dumps(v))/1e6:.2f} MB")
idle = rss()
t0 = time.time()
cl = []
for i in range(n):
    s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", hp)); s.sendall(b"GET /trend/events HTTP/1.1\r\nHost: x\r\n\r\n"); cl.append(s)
print(f"{n} clients connected in {time.time()-t0:.1f} s", flush=True)
t1 = time.time(); peak = rss(); most = 0
while time.time() - t1 < 15:
    peak = max(peak, rss())
    v = data()
    if v: most = max(most, v["clients"])
    time.sleep(0.2)
print(f"most event streams counted open: {most}; fds {len(os.listdir(f'/proc/{ctrl.pid}/fd'))}", flush=True)
for s in cl: s.close()
t2 = time.time()
while data()["clients"] > 0 and time.time() - t2 < 30: time.sleep(0.5)
time.sleep(5)
after = rss()
print(f"RSS MB: idle {idle:.1f}, with {n} stalled {peak:.1f}, after close {after:.1f}")
plant.terminate(); ctrl.terminate(); ctrl.wait(); plant.wait()
