#!/usr/bin/env python3
"""A bare point cloud for memory and speed benchmarks (docs/benchmarks.md, "Memory per point"):
a mesh sampled uniformly by area with a fixed seed, written as a binary little-endian PLY with
only float x, y, z (no normals, no colours), as a scanner export without normals would be.

    python3 scripts/bare_cloud.py assets/bunny.ply 10000000 /tmp/bunny-10m.ply [--seed 1]

Needs numpy and plyfile (PyPI).
"""

import argparse

import numpy as np
from plyfile import PlyData


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh")
    ap.add_argument("points", type=int)
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    ply = PlyData.read(args.mesh)
    v = np.stack([ply["vertex"][c] for c in ("x", "y", "z")], axis=1).astype(np.float64)
    faces = np.stack(ply["face"]["vertex_indices"]).astype(np.int64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cdf = np.cumsum(area / area.sum())

    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {args.points}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with open(args.out, "wb") as f:
        f.write(header.encode("ascii"))
        # In chunks of CHUNK points, chunk i from its own stream of the seed: 10^8 points
        # in a few hundred MB of memory, and the same points whatever the machine.
        for i, start in enumerate(range(0, args.points, CHUNK)):
            m = min(CHUNK, args.points - start)
            rng = np.random.default_rng([args.seed, i])
            tri = np.minimum(np.searchsorted(cdf, rng.random(m)), len(faces) - 1)
            u, w = rng.random(m), rng.random(m)
            flip = u + w > 1.0
            u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
            pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])
            f.write(pts.astype("<f4").tobytes())


CHUNK = 1_000_000


if __name__ == "__main__":
    main()
