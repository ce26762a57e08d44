"""keydance studio's edit-to-motion latency: the time from an edit (a moved key or a moved speed
slider) to the new motion in the answer, through the running server on the loopback, as the
page does it (POST /api/generate, waiting for the job).

Starts ``keydance studio`` as a subprocess on a free loopback port (or drives one already
running with ``--url``), then runs bounded request loops (``--edits`` per case, and at most
``--budget`` seconds each) and prints p50 and p95 for:

- a 100-frame segment, one user (every edit is new, so the segment is generated again), on the
  clip's own path (both keys from DANCE_C_8 in increasing order) and on the path the model
  predicts;
- a 400-frame dance (four 100-frame segments), one user: a slider of one segment (that segment
  again, the three others from the cache) and a moved key (the two segments beside it);
- the 100-frame segment with 4 users editing at once (4 threads, each its own page).

Target: p95 under 300 ms for a 100-frame segment with one user.

    .venv/bin/python benchmarks/bench_studio.py [--edits 30] [--budget 60] [--url http://127.0.0.1:PORT/]
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO.parent / "shared" / "data" / "melody" / "DANCE_C_8"
CK = REPO / "checkpoints" / "melody.pt"


class Client:
    """One page: a keep-alive connection to the loopback server."""

    def __init__(self, url: str, name: str):
        u = urlsplit(url)
        if u.hostname not in ("127.0.0.1", "localhost", "::1"):
            raise SystemExit(f"bench_studio drives a loopback server only, not {u.hostname}")
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=120)
        self.name = name

    def generate(self, project: dict) -> tuple[float, dict]:
        body = json.dumps({"project": project, "client": self.name})
        t0 = time.perf_counter()
        self.conn.request("POST", "/api/generate?wait=120", body, {"Content-Type": "application/json"})
        r = self.conn.getresponse()
        data = r.read()
        dt = time.perf_counter() - t0
        out = json.loads(data)
        if r.status != 200 or out.get("state") != "done":
            raise SystemExit(f"generate failed ({r.status}): {out.get('error', out.get('state'))}")
        return dt * 1000, out["dance"]


def project(frames, times, speeds=None, path="auto") -> dict:
    """Keys of DANCE_C_8 (``auto``: in increasing order, the clip's own path; ``predicted``: the
    model's), with ``speeds`` {segment: {part: multiplier}}."""
    keys = [{"clip": "DANCE_C_8", "frame": f, "time": t, "segment": {"path": path}} for f, t in zip(frames, times)]
    for i, s in (speeds or {}).items():
        keys[i]["segment"]["speeds"] = s
    return {"checkpoint": "melody", "keys": keys}


def loop(client: Client, edits: int, budget: float, make) -> tuple[list[float], list[int]]:
    """``edits`` edits at most, for ``budget`` seconds at most; each ``make(i)`` a new project."""
    times, generated = [], []
    end = time.time() + budget
    for i in range(edits):
        if time.time() > end:
            break
        ms, dance = client.generate(make(i))
        times.append(ms)
        generated.append(dance["generated"])
    return times, generated


def row(name: str, times: list[float], generated: list[int]) -> str:
    if not times:
        return f"{name:58s} (no edits ran)"
    t = np.asarray(times)
    return (f"{name:58s} {len(t):4d} {np.percentile(t, 50):8.0f} {np.percentile(t, 95):8.0f} {t.max():8.0f}"
            f"   {np.mean(generated):.1f}")


def start_server() -> tuple[subprocess.Popen, str]:
    env = dict(os.environ)
    p = subprocess.Popen([sys.executable, "-m", "keydance", "studio", str(CLIP), "--checkpoint", str(CK),
                          "--port", "0", "--no-browser"], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    line = p.stdout.readline()
    if not line.startswith("keydance studio at "):
        p.kill()
        raise SystemExit(f"the studio did not start: {line}")
    return p, line.split()[3]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--edits", type=int, default=30, help="edits per case (default 30)")
    ap.add_argument("--budget", type=float, default=60.0, help="seconds per case at most (default 60)")
    ap.add_argument("--users", type=int, default=4, help="users at once in the last case (default 4)")
    ap.add_argument("--url", help="a studio already running on the loopback (else one is started)")
    args = ap.parse_args()
    if not 1 <= args.edits <= 1000 or not 1 <= args.users <= 16 or not 0 < args.budget <= 600:
        raise SystemExit("--edits 1..1000, --users 1..16, --budget (0, 600]")
    proc = None
    url = args.url
    if url is None:
        proc, url = start_server()
    try:
        import torch

        print(f"keydance studio at {url}; {platform.processor() or platform.machine()}, {os.cpu_count()} CPU(s), "
              f"torch {torch.__version__}, load average {os.getloadavg()[0]:.2f}")
        warm = Client(url, "warm")
        warm.generate(project([100, 200], [0, 100]))  # loads the model and the clip
        print(f"{'case':58s} {'n':>4s} {'p50 ms':>8s} {'p95 ms':>8s} {'max ms':>8s}   segments generated")
        c = Client(url, "one")
        print(row("100-frame segment, 1 user: speed slider",
                  *loop(c, args.edits, args.budget,
                        lambda i: project([100, 200], [0, 100], {0: {"trunk": 1.0 + 0.01 * (i + 1)}}))))
        print(row("100-frame segment, 1 user: key moved (its clip frame)",
                  *loop(c, args.edits, args.budget, lambda i: project([100, 201 + i], [0, 100]))))
        print(row("100-frame segment, 1 user, path predicted: speed slider",
                  *loop(c, args.edits, args.budget,
                        lambda i: project([100, 200], [0, 100], {0: {"right_arm": 1.0 + 0.01 * (i + 1)}},
                                          path="predicted"))))
        frames, times = [300, 400, 500, 600, 700], [0, 100, 200, 300, 400]
        first, dance = c.generate(project(frames, times, {0: {"trunk": 0.5}}))
        print(row("400-frame dance, 1 user: first generation (4 segments)", [first], [dance["generated"]]))
        print(row("400-frame dance, 1 user: speed slider of segment 3",
                  *loop(c, args.edits, args.budget,
                        lambda i: project(frames, times, {2: {"left_arm": 1.0 + 0.01 * (i + 1)}}))))
        print(row("400-frame dance, 1 user: key 3 moved (its clip frame)",
                  *loop(c, args.edits, args.budget,
                        lambda i: project(frames[:2] + [501 + i] + frames[3:], times))))
        results: dict[int, tuple] = {}

        def user(u: int) -> None:
            cu = Client(url, f"user{u}")
            results[u] = loop(cu, args.edits, args.budget,
                              lambda i: project([100 + 10 * u, 200 + 10 * u], [0, 100],
                                                {0: {"right_leg": 1.0 + 0.01 * (i + 1)}}))

        threads = [threading.Thread(target=user, args=(u,)) for u in range(args.users)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        all_times = [x for u in results.values() for x in u[0]]
        all_gen = [x for u in results.values() for x in u[1]]
        print(row(f"100-frame segment, {args.users} users at once: speed slider", all_times, all_gen))
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
