#!/usr/bin/env python3
"""The default radius of scans (docs/benchmarks.md, "The default radius of scans").

Builds a seeded, scan-like town tile as LAS (metres, Z up: a street grid, box buildings of
6 to 30 m, open plazas, ground, facades and roofs sampled at about 4 points per m^2 with 2 cm
of noise, no normals), bakes it with the default method at several radii and prints, per
radius, the ao stage's time and the mean AO of ground points by their distance to the nearest
wall, of roofs, and of the open ground of plazas.

    python3 scripts/bench_scan_radius.py [target/release/aobake] [--tile 400] [--radii 3,10,30,default]

Needs numpy, laspy and plyfile (PyPI).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import laspy
import numpy as np
from plyfile import PlyData

DENSITY = 4.0  # points per square metre
NOISE = 0.02  # metres


def town(tile, seed=7):
    rng = np.random.default_rng(seed)
    block, street = 50.0, 12.0
    boxes, pieces = [], []
    for bx in np.arange(0, tile, block):
        for by in np.arange(0, tile, block):
            if rng.random() < 0.25:
                continue  # a plaza
            w, d = rng.uniform(10, block - street, 2)
            x0 = bx + street / 2 + rng.uniform(0, block - street - w)
            y0 = by + street / 2 + rng.uniform(0, block - street - d)
            boxes.append((x0, y0, x0 + w, y0 + d, rng.uniform(6, 30)))
    boxes = np.array(boxes)

    def inside(xy):
        hit = np.zeros(len(xy), bool)
        for x0, y0, x1, y1, _ in boxes:
            hit |= (xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)
        return hit

    n = int(tile * tile * DENSITY)
    xy = rng.uniform(0, tile, (n, 2))
    xy = xy[~inside(xy)]
    pieces.append((np.column_stack([xy, np.zeros(len(xy))]), 2))
    for x0, y0, x1, y1, h in boxes:
        for (ax, ay), (bx_, by_) in [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)),
                                     ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]:
            length = np.hypot(bx_ - ax, by_ - ay)
            m = int(length * h * DENSITY)
            t, z = rng.random(m), rng.uniform(0, h, m)
            pieces.append((np.column_stack([ax + t * (bx_ - ax), ay + t * (by_ - ay), z]), 6))
        m = int((x1 - x0) * (y1 - y0) * DENSITY)
        roof = np.column_stack([rng.uniform(x0, x1, m), rng.uniform(y0, y1, m), np.full(m, h)])
        pieces.append((roof, 7))
    points = np.concatenate([p for p, _ in pieces])
    classes = np.concatenate([np.full(len(p), c, np.uint8) for p, c in pieces])
    points += rng.normal(0, NOISE, points.shape)
    return points, classes, boxes


def wall_distance(xy, boxes):
    """2D distance from each point to the nearest building footprint's outline."""
    best = np.full(len(xy), np.inf)
    for x0, y0, x1, y1, _ in boxes:
        dx = np.maximum.reduce([x0 - xy[:, 0], np.zeros(len(xy)), xy[:, 0] - x1])
        dy = np.maximum.reduce([y0 - xy[:, 1], np.zeros(len(xy)), xy[:, 1] - y1])
        best = np.minimum(best, np.hypot(dx, dy))
    return best


def write_las(path, points):
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.scales = [0.001] * 3
    # A projected CRS's large offsets, as real tiles have them.
    header.offsets = [500000.0, 4000000.0, 0.0]
    las = laspy.LasData(header)
    las.x = points[:, 0] + 500000.0
    las.y = points[:, 1] + 4000000.0
    las.z = points[:, 2]
    las.write(path)


def bake(binary, las, radius, out_dir):
    out = os.path.join(out_dir, f"r{radius}.ply")
    report = os.path.join(out_dir, f"r{radius}.json")
    args = [binary, "bake", las, "-o", out, "--report", report, "--quiet"]
    if radius != "default":
        args += ["--radius", str(radius)]
    subprocess.run(args, check=True)
    with open(report) as f:
        rep = json.load(f)
    ao = np.asarray(PlyData.read(out)["vertex"]["scalar_ao"], dtype=float)
    return rep, ao


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("binary", nargs="?", default="target/release/aobake")
    ap.add_argument("--tile", type=float, default=400.0)
    ap.add_argument("--radii", default="3,10,30,default")
    a = ap.parse_args()
    points, classes, boxes = town(a.tile)
    ground = classes == 2
    dist = wall_distance(points[:, :2], boxes)
    bands = [(0, 1), (1, 3), (3, 10), (10, 25), (25, np.inf)]
    diag = float(np.linalg.norm(points.max(0) - points.min(0)))
    print(f"town tile {a.tile:.0f} m, {len(points)} points, {len(boxes)} buildings, "
          f"diagonal {diag:.0f} m (a quarter: {diag / 4:.0f} m)")
    head = ["radius", "ao s", "bake s"] + [f"ground {lo:g}-{hi:g} m" for lo, hi in bands] + ["roofs"]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    with tempfile.TemporaryDirectory() as tmp:
        las = os.path.join(tmp, "town.las")
        write_las(las, points)
        for radius in a.radii.split(","):
            rep, ao = bake(a.binary, las, radius, tmp)
            stages = {s["name"]: s["seconds"] for s in rep["stages"]}
            row = [f"{rep['params']['radius']:.1f} m" + (" (default)" if radius == "default" else ""),
                   f"{stages['ao']:.2f}", f"{sum(stages.values()):.2f}"]
            for lo, hi in bands:
                pick = ground & (dist >= lo) & (dist < hi)
                row.append(f"{ao[pick].mean():.3f}")
            row.append(f"{ao[classes == 7].mean():.3f}")
            print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
