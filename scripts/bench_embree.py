#!/usr/bin/env python3
"""Raycast throughput of aobake against Embree through its Python wrapper `embreex`.

The wrapper makes Embree look about half as fast as it is: the comparison of record is
native, tools/bench-embree (docs/benchmarks.md, "Raycast against native Embree").

Same mesh (PLY), same number of points and rays per point, same ray length; occlusion
queries only; both BVHs are built before the clock starts. Embree runs through the PyPI
package `embreex`, one process per core, each tracing its share of the rays; aobake runs
`aobake bench rays` (rayon over all cores). Prints both rates and their ratio.

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install embreex numpy plyfile
    cargo build --release
    /tmp/venv/bin/python scripts/bench_embree.py --model assets/bunny.ply --points 100000 --rays 64
"""

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import time

import numpy as np
from plyfile import PlyData


def load_mesh(path):
    ply = PlyData.read(path)
    v = ply["vertex"]
    verts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    faces = np.vstack(ply["face"]["vertex_indices"]).astype(np.int32)
    return verts, faces


def rays(verts, faces, points, per_point, radius_fraction, seed=1):
    """Points uniform by area with face normals, cosine-weighted random directions."""
    rng = np.random.default_rng(seed)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    tri = rng.choice(len(faces), size=points, p=area / area.sum())
    u, w = rng.random(points), rng.random(points)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    p = a[tri] + (b[tri] - a[tri]) * u[:, None] + (c[tri] - a[tri]) * w[:, None]
    n = cross[tri] / area[tri, None]
    diag = np.linalg.norm(verts.max(0) - verts.min(0))
    origins = np.repeat(p + n * 1e-5 * diag, per_point, axis=0)
    nn = np.repeat(n, per_point, axis=0)
    # Cosine-weighted directions around each normal.
    r1, r2 = rng.random(len(nn)), rng.random(len(nn))
    t1 = np.cross(nn, np.where(np.abs(nn[:, :1]) > 0.9, [[0, 1, 0]], [[1, 0, 0]]))
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    t2 = np.cross(nn, t1)
    s = np.sqrt(r1)
    d = (t1 * (s * np.cos(2 * np.pi * r2))[:, None] + t2 * (s * np.sin(2 * np.pi * r2))[:, None]
         + nn * np.sqrt(1 - r1)[:, None])
    dist = np.full(len(d), np.inf if radius_fraction == "inf" else float(radius_fraction) * diag)
    return origins.astype(np.float32), d.astype(np.float32), dist.astype(np.float32)


def worker(args):
    model, points, per_point, radius, part, parts, barrier_path = args
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh
    verts, faces = load_mesh(model)
    o, d, t = rays(verts, faces, points, per_point, radius)
    o, d, t = (np.array_split(x, parts)[part] for x in (o, d, t))
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, verts.astype(np.float32), faces)
    scene.run(o[:1], d[:1], query="OCCLUDED")  # builds the BVH before the clock
    start = time.perf_counter()
    hit = scene.run(o, d, dists=t, query="OCCLUDED")
    elapsed = time.perf_counter() - start
    return len(o), elapsed, float((hit < 0).mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="assets/bunny.ply")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--rays", type=int, default=64)
    ap.add_argument("--radius", default="0.25", help="fraction of the diagonal, or inf")
    ap.add_argument("--aobake", default="target/release/aobake")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    with mp.Pool(cores) as pool:
        parts = pool.map(worker, [(args.model, args.points, args.rays, args.radius, i, cores, None)
                                  for i in range(cores)])
    total = sum(p[0] for p in parts)
    embree_rate = total / max(p[1] for p in parts)
    embree_open = sum(p[0] * p[2] for p in parts) / total
    ours = json.loads(subprocess.check_output(
        [args.aobake, "bench", "rays", "--model", args.model, "--points", str(args.points),
         "--rays", str(args.rays), "--radius", args.radius]))
    print(json.dumps({
        "model": args.model, "points": args.points, "rays_per_point": args.rays,
        "radius": args.radius, "cores": cores,
        "embree_rays_per_second": embree_rate, "embree_open_fraction": embree_open,
        "aobake_rays_per_second": ours["rays_per_second"], "aobake_mean_ao": ours["mean_ao"],
        "ratio_aobake_over_embree": ours["rays_per_second"] / embree_rate,
    }, indent=2))


if __name__ == "__main__":
    main()
