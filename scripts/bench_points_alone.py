#!/usr/bin/env python3
"""`horizon` on points alone, timed and ranked against the truth (docs/benchmarks.md, "Against CloudCompare's qPCV").

qPCV works on a bare point cloud, so this bakes one: the mesh is sampled to N points by a
raycast bake with many rays (the reference, which uses the mesh and its normals); those points
are written as a PLY cloud with no normals; `horizon` bakes that cloud (PCA normals, estimated
and oriented by aobake) and, for comparison, the mesh's own samples with the mesh's normals.
All bakes use one radius (by default a horizon bake's own, a quarter of the samples'
diagonal, given explicitly, so the cloud's own extent cannot change it). Prints each bake's stage times and the Spearman rank correlation
and mean absolute error of its `_AO` against the reference, over every point.

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install numpy scipy
    cargo build --release
    /tmp/venv/bin/python scripts/bench_points_alone.py --aobake target/release/aobake
"""

import argparse
import json
import os
import struct
import subprocess
import tempfile

import numpy as np
from scipy.stats import spearmanr


def read_glb(path):
    """World positions (POSITION plus the node's translation) and _AO of a glb that aobake
    wrote (one node, one primitive, one buffer)."""
    b = open(path, "rb").read()
    n = struct.unpack_from("<I", b, 12)[0]
    doc = json.loads(b[20:20 + n])
    off = 20 + n
    blob = b[off + 8:off + 8 + struct.unpack_from("<I", b, off)[0]]
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]

    def accessor(name, width):
        acc = doc["accessors"][attrs[name]]
        view = doc["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        count = acc["count"] * width
        return np.frombuffer(blob, "<f4", count, start).reshape(acc["count"], width)

    shift = np.array(doc["nodes"][0].get("translation", [0.0, 0.0, 0.0]))
    return accessor("POSITION", 3) + shift, accessor("_AO", 1)[:, 0]


def write_cloud(path, positions):
    """A binary PLY of bare points (no normals, no colours)."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(positions)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(np.ascontiguousarray(positions, "<f4").tobytes())


def bake(aobake, src, out, report, *extra):
    subprocess.run(
        [aobake, "bake", src, "-o", out, "--device", "cpu", "--report", report, *extra],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    r = json.load(open(report))
    return {s["name"]: s["seconds"] for s in r["stages"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--aobake", default="target/release/aobake")
    ap.add_argument("--model", default="assets/bunny.ply")
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--ref-rays", type=int, default=4096)
    ap.add_argument("--radius", type=float, help="default: a horizon bake's own (a quarter of the samples' diagonal)")
    ap.add_argument("--rounds", type=int, default=3, help="timed horizon bakes of each input")
    ap.add_argument("--reference", help="a reference glb from an earlier run (same model, "
                    "points, radius), instead of baking it again")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp()
    p = lambda name: os.path.join(tmp, name)
    n = str(args.points)
    radius = args.radius
    if radius is None:
        # The default radius of a horizon bake of the mesh (its report says it).
        bake(args.aobake, args.model, p("probe.glb"), p("probe.json"), "--points", n)
        radius = json.load(open(p("probe.json")))["params"]["radius"]
    r = ["--radius", repr(radius)]
    reference = args.reference
    if reference is None:
        reference = p("ref.glb")
        bake(args.aobake, args.model, reference, p("ref.json"), "--points", n,
             "--method", "raycast", "--rays", str(args.ref_rays), *r)
    positions, truth = read_glb(reference)
    print(f"{args.model}: {len(truth)} points, radius {radius:.6g}, reference raycast on the "
          f"mesh with {args.ref_rays} rays")
    write_cloud(p("cloud.ply"), positions)
    inputs = [
        ("points alone (PCA normals)", p("cloud.ply"), []),
        ("mesh samples (mesh normals)", args.model, ["--points", n]),
    ]
    for name, src, extra in inputs:
        runs = [bake(args.aobake, src, p("hz.glb"), p("hz.json"), "--method", "horizon", *r,
                     *extra) for _ in range(args.rounds)]
        hz_pos, ao = read_glb(p("hz.glb"))
        # The same points in the same order (to the f32 rounding of the recentring).
        tol = 1e-5 * float(np.abs(positions).max())
        assert np.allclose(hz_pos, positions, rtol=0, atol=tol), "the bakes must see the same points"
        rho = spearmanr(ao, truth).statistic
        mae = float(np.abs(ao - truth).mean())
        ms = lambda stage: "/".join(f"{run[stage] * 1000:.0f}" for run in runs if stage in run)
        print(f"{name}: Spearman {rho:.4f}, MAE {mae:.4f}; ms per round: normals "
              f"{ms('normals') or '-'}, index {ms('index')}, ao {ms('ao')}")


if __name__ == "__main__":
    main()
