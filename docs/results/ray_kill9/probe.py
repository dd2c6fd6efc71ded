"""issue 24 probe: kill -9 of a Ray sweep's driver; which processes the driver started remain, and for how long."""
# run from the repository root: python3 docs/results/ray_kill9/probe.py (one Ray start-up, ~30-60 s on 2 loaded cores)
import os, signal, subprocess, sys, time
def procs():
    out = {}
    for p in os.listdir('/proc'):
        if not p.isdigit(): continue
        try:
            st = open(f'/proc/{p}/stat').read()
            cmd = open(f'/proc/{p}/cmdline','rb').read().replace(b'\0',b' ').decode(errors='replace')
        except OSError: continue
        rp = st.rfind(')'); f = st[rp+2:].split()
        if f[0] != 'Z': out[int(p)] = (int(f[1]), f[19], cmd[:100])
    return out
def desc(ps, root):
    s = {root}; ch = True
    while ch:
        ch = False
        for p, d in ps.items():
            if d[0] in s and p not in s: s.add(p); ch = True
    return s
print('load', open('/proc/loadavg').read().strip())
drv = subprocess.Popen([sys.executable, '-m', 'torchact.sweep', 'tmaze', '--grid', 'kappa=1,5', '--episodes', '200', '--sims', '200',
                        '--backend', 'ray', '--ray-cpus', '1', '--out-dir', '/tmp/s624/out', '--overwrite', '--no-plot'],
                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
t0 = time.time()
for line in drv.stdout:
    if b'discounted' in line: break
print('first episode back after %.1f s' % (time.time() - t0))
ps = procs(); tree = {p: ps[p] for p in desc(ps, drv.pid) if p != drv.pid}
for p, (pp, st, c) in sorted(tree.items()): print('  started by the driver:', p, 'ppid', pp, c[:90])
os.kill(drv.pid, signal.SIGKILL); drv.wait(); t1 = time.time()
shown = None
while time.time() - t1 < 60:
    now = procs()
    alive = sorted(p for p in tree if p in now and now[p][1] == tree[p][1])
    if alive != shown:
        print('%5.1f s after kill -9: %d alive %s' % (time.time() - t1, len(alive), [now[p][2][:40] for p in alive])); shown = alive
    if not alive: break
    time.sleep(0.1)
print('temp dirs left:', [d for d in os.listdir('/tmp') if d.startswith('torchact-ray-')])
