#!/usr/bin/env python3
"""Peak resident memory of one CLI bake, in all and stage by stage (docs/benchmarks.md,
"Memory per point").

Runs `aobake bake INPUT -o OUTPUT --report R.json [options]`, samples the resident set of the
process (and of its isolated decoder child) every few milliseconds from /proc, and lines the
samples up with the stages of the report (their seconds, in order, ending when the process
does). Prints the peak (the kernel's own high-water mark, VmHWM, of the bake process) in MB and
bytes per point, and each stage's sampled peak.

    python3 scripts/rss_by_stage.py [--output OUT.ply] target/release/aobake /tmp/bunny-10m.ply \
        [-- --device cpu ...]

Linux only; needs nothing beyond Python's standard library.
"""

import argparse
import json
import os
import subprocess
import tempfile
import time


def rss_kib(pid, field="VmRSS"):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0


def children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except FileNotFoundError:
        return []


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("aobake")
    ap.add_argument("input")
    ap.add_argument("--output", help="default: a temporary .glb")
    ap.add_argument("--interval", type=float, default=0.005)
    ap.add_argument("--trace", help="also write every sample (seconds, MB) to this file")
    ap.add_argument("rest", nargs="*", help="more options for aobake bake (after --)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = args.output or os.path.join(tmp, "out.glb")
        report = os.path.join(tmp, "report.json")
        cmd = [args.aobake, "bake", args.input, "-o", out, "--report", report, "--quiet", *args.rest]
        start = time.monotonic()
        proc = subprocess.Popen(cmd)
        samples, hwm, child_peak = [], 0, 0
        while proc.poll() is None:
            now = time.monotonic() - start
            samples.append((now, rss_kib(proc.pid)))
            hwm = max(hwm, rss_kib(proc.pid, "VmHWM"))
            for c in children(proc.pid):
                child_peak = max(child_peak, rss_kib(c, "VmHWM"))
            time.sleep(args.interval)
        end = time.monotonic() - start
        if proc.returncode != 0:
            raise SystemExit(f"aobake exited with {proc.returncode}")
        rep = json.load(open(report))

    if args.trace:
        with open(args.trace, "w") as f:
            for ts, kib in samples:
                f.write(f"{ts:.3f} {kib * 1024 / 1e6:.1f}\n")
    points = rep["points"]
    mb = lambda kib: kib * 1024 / 1e6
    per_point = lambda kib: kib * 1024 / points
    print(f"{points} points, {end:.2f} s: peak RSS {mb(hwm):.0f} MB = {per_point(hwm):.1f} B/pt"
          f" (decoder child {mb(child_peak):.0f} MB)")
    # The stages ran back to back and the process ended with the last: place them from the end,
    # so that the start-up before decode (and the clock's offset) falls into "start".
    stages = [(s["name"], s["seconds"]) for s in rep["stages"]]
    t = end - sum(sec for _, sec in stages)
    spans = [("start", 0.0, t)]
    for name, sec in stages:
        spans.append((name, t, t + sec))
        t += sec
    for name, lo, hi in spans:
        inside = [kib for (ts, kib) in samples if lo <= ts < hi]
        peak = max(inside, default=0)
        print(f"  {name:10s} {hi - lo:7.2f} s  peak {mb(peak):7.0f} MB  {per_point(peak):6.1f} B/pt")


if __name__ == "__main__":
    main()
