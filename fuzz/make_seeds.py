"""Writes the seed corpus under fuzz/corpus/<target>/: a few small, valid files per reader.

    python3 fuzz/make_seeds.py            (from the repository root)

PLY is a piece of assets/bunny.ply (binary) plus small ASCII and big-endian files; glTF, GLB,
OBJ and XYZ are written by hand; USD with Pixar's usd-core, LAS/LAZ with laspy + lazrs (as in
tests/support/formats_fixtures.py). The E57 seeds are written by the `e57` crate's writer
(fuzz/e57_seed.rs, see the comment there). Each file is a few KB at most: small seeds keep
every libFuzzer execution fast.
"""

import base64
import json
import math
import os
import struct
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "fuzz", "corpus")


def out(target, name, data):
    d = os.path.join(CORPUS, target)
    os.makedirs(d, exist_ok=True)
    mode = "w" if isinstance(data, str) else "wb"
    with open(os.path.join(d, name), mode) as f:
        f.write(data)


def grid(n, z=lambda x, y: 0.0):
    return [(i / (n - 1), j / (n - 1), z(i / (n - 1), j / (n - 1))) for j in range(n) for i in range(n)]


def grid_tris(n):
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            tris += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return tris


def bunny_piece(max_vertices=120):
    """The first faces of assets/bunny.ply whose vertices are all among the first ones."""
    with open(os.path.join(ROOT, "assets", "bunny.ply"), "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    nv = int(header.split("element vertex ")[1].split()[0])
    nf = int(header.split("element face ")[1].split()[0])
    verts = [struct.unpack_from("<3f", data, end + 12 * i) for i in range(nv)]
    at = end + 12 * nv
    faces = []
    for _ in range(nf):
        k = data[at]
        idx = struct.unpack_from("<%di" % k, data, at + 1)
        at += 1 + 4 * k
        if all(i < max_vertices for i in idx):
            faces.append(idx)
    return verts[:max_vertices], faces


def ply_seeds():
    verts, faces = bunny_piece()
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment a piece of assets/bunny.ply\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = b"".join(struct.pack("<3f", *v) for v in verts)
    body += b"".join(struct.pack("<B3i", 3, *f) for f in faces)
    out("ply", "bunny_piece_le.ply", head.encode() + body)

    pts = grid(5, lambda x, y: 0.1 * x * y)
    s = (
        "ply\nformat ascii 1.0\ncomment points with normals and colours\n"
        f"element vertex {len(pts)}\nproperty double x\nproperty double y\nproperty double z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
        "end_header\n"
    )
    for i, p in enumerate(pts):
        s += "%g %g %g 0 0 1 %d %d %d 255\n" % (p + (i * 10 % 256, 255 - i * 7 % 256, 128))
    out("ply", "points_ascii.ply", s)

    pts = grid(4)
    tris = grid_tris(4)
    head = (
        "ply\nformat binary_big_endian 1.0\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property ushort red\nproperty ushort green\nproperty ushort blue\n"
        f"element face {len(tris) // 2}\nproperty list uchar uint vertex_indices\nend_header\n"
    )
    body = b"".join(struct.pack(">3f3H", *p, 1000, 20000, 65535) for p in pts)
    # Quads (split by the reader) from pairs of triangles.
    for t in range(0, len(tris), 2):
        a, b, c = tris[t]
        d = tris[t + 1][1]
        body += struct.pack(">B4I", 4, a, b, d, c)
    out("ply", "quads_be_ushort_colours.ply", head.encode() + body)


def gltf_doc(points_only, indices_u16=True):
    pts = grid(4, lambda x, y: 0.2 * x)
    bin_ = b"".join(struct.pack("<3f", *p) for p in pts)
    normals = b"".join(struct.pack("<3f", 0, 0, 1) for _ in pts)
    colors = b"".join(struct.pack("<4B", 255, i * 15, 0, 255) for i in range(len(pts)))
    tris = [i for t in grid_tris(4) for i in t]
    idx = b"".join(struct.pack("<H", i) for i in tris)
    views, accessors = [], []

    def view(b, target=None):
        nonlocal bin_
        while len(bin_) % 4:
            bin_ += b"\0"
        v = {"buffer": 0, "byteOffset": len(bin_), "byteLength": len(b)}
        if target:
            v["target"] = target
        bin_ += b
        views.append(v)
        return len(views) - 1

    views.append({"buffer": 0, "byteOffset": 0, "byteLength": len(pts) * 12, "target": 34962})
    mn = [min(p[a] for p in pts) for a in range(3)]
    mx = [max(p[a] for p in pts) for a in range(3)]
    accessors.append({"bufferView": 0, "componentType": 5126, "count": len(pts), "type": "VEC3", "min": mn, "max": mx})
    accessors.append({"bufferView": view(normals, 34962), "componentType": 5126, "count": len(pts), "type": "VEC3"})
    accessors.append({"bufferView": view(colors, 34962), "componentType": 5121, "normalized": True, "count": len(pts), "type": "VEC4"})
    attrs = {"POSITION": 0, "NORMAL": 1, "COLOR_0": 2}
    prim = {"attributes": attrs, "mode": 0}
    if not points_only:
        accessors.append({"bufferView": view(idx, 34963), "componentType": 5123, "count": len(tris), "type": "SCALAR"})
        prim = {"attributes": attrs, "indices": 3, "mode": 4}
    while len(bin_) % 4:
        bin_ += b"\0"
    doc = {
        "asset": {"version": "2.0", "generator": "fuzz/make_seeds.py"},
        "buffers": [{"byteLength": len(bin_)}],
        "bufferViews": views,
        "accessors": accessors,
        "meshes": [{"primitives": [prim]}],
        "nodes": [
            {"children": [1], "translation": [10, 0, -2], "rotation": [0, 0.7071068, 0, 0.7071068]},
            {"mesh": 0, "scale": [2, 2, 2]},
        ],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }
    return doc, bin_


def glb(doc, bin_):
    j = json.dumps(doc, separators=(",", ":")).encode()
    while len(j) % 4:
        j += b" "
    total = 12 + 8 + len(j) + 8 + len(bin_)
    return (
        b"glTF" + struct.pack("<II", 2, total) + struct.pack("<I", len(j)) + b"JSON" + j
        + struct.pack("<I", len(bin_)) + b"BIN\0" + bin_
    )


def gltf_seeds():
    for name, points in [("mesh", False), ("points", True)]:
        doc, bin_ = gltf_doc(points)
        out("glb", f"{name}.glb", glb(doc, bin_))
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bin_).decode()
        out("gltf", f"{name}.gltf", json.dumps(doc, indent=1))


def obj_seeds():
    pts = grid(4, lambda x, y: 0.1 * x)
    s = "# a grid with normals and texture coordinates\nmtllib none.mtl\no grid\ng part\nusemtl m\n"
    s += "".join("v %g %g %g\n" % p for p in pts)
    s += "vn 0 0 1\nvt 0 0\nvt 1 1\n"
    for t in grid_tris(4):
        s += "f %d/1/1 %d/2/1 %d//1\n" % (t[0] + 1, t[1] + 1, t[2] + 1)
    out("obj", "grid.obj", s)
    s = "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\ns off\nf -4 -3 -2 -1\nl 1 3\n"
    out("obj", "quad_vertex_colours_negative_indices.obj", s)
    s = "".join("v %g %g %g\n" % p for p in grid(5))
    out("obj", "points_only.obj", s)


def xyz_seeds():
    pts = grid(6, lambda x, y: math.sin(x * 3) * 0.1)
    out("xyz", "plain.xyz", "".join("%g %g %g\n" % p for p in pts))
    out("xyz", "colours.xyz", "# x y z r g b\n" + "".join("%g,%g,%g,%d,%d,%d\n" % (p + (i * 7 % 256, 40, 200)) for i, p in enumerate(pts)))
    out("xyz", "normals.xyz", "".join("%.9f\t%.9f\t%.9f\t0 0 1\n" % (1e6 + p[0], 2e6 + p[1], p[2]) for p in pts))


def usd_seeds():
    from pxr import Usd, UsdGeom, Gf, Vt, UsdUtils, Sdf

    tmp = os.path.join(CORPUS, ".tmp-usd")
    os.makedirs(tmp, exist_ok=True)
    for ext in ["usda", "usdc"]:
        for kind in ["points", "mesh"]:
            path = os.path.join(tmp, f"{kind}.{ext}")
            stage = Usd.Stage.CreateNew(path)
            UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if kind == "points" else UsdGeom.Tokens.y)
            world = UsdGeom.Xform.Define(stage, "/World")
            world.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(100.0, -20.0, 5.0))
            world.AddRotateXYZOp().Set(Gf.Vec3f(30.0, 0.0, 90.0))
            world.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
            stage.SetDefaultPrim(world.GetPrim())
            if kind == "points":
                pts = UsdGeom.Points.Define(stage, "/World/Scan")
                pts.AddOrientOp().Set(Gf.Quatf(0.9238795, 0.0, 0.3826834, 0.0))
                p = [Gf.Vec3f(*q) for q in grid(5, lambda x, y: 0.1 * x * x)]
                pts.CreatePointsAttr(Vt.Vec3fArray(p))
                pts.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 1)] * len(p)))
                pts.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
                pts.CreateWidthsAttr(Vt.FloatArray([0.01] * len(p)))
                pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
                    Vt.Vec3fArray([Gf.Vec3f(i / len(p), 0.5, 0.2) for i in range(len(p))])
                )
            else:
                mesh = UsdGeom.Mesh.Define(stage, "/World/Quad")
                mesh.AddScaleOp().Set(Gf.Vec3f(3.0, 1.0, 2.0))
                corners = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0)]
                mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*c) for c in corners]))
                mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4, 3]))
                mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3, 1, 4, 2]))
            stage.Save()
            with open(path, "rb") as f:
                out(ext, f"{kind}.{ext}", f.read())
    usdz = os.path.join(tmp, "points.usdz")
    UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(os.path.join(tmp, "points.usdc")), usdz)
    with open(usdz, "rb") as f:
        out("usdz", "points.usdz", f.read())
    for f in os.listdir(tmp):
        os.remove(os.path.join(tmp, f))
    os.rmdir(tmp)


def las_seeds():
    import laspy
    import numpy as np

    tmp = os.path.join(CORPUS, ".tmp-las")
    os.makedirs(tmp, exist_ok=True)
    n = 60
    for fmt, version in [(2, "1.2"), (6, "1.4")]:
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.offsets = np.array([500000.0, 4000000.0, 100.0])
        header.scales = np.array([0.001, 0.001, 0.001])
        data = laspy.LasData(header)
        i = np.arange(n)
        data.x = 500000.0 + (i % 8) * 0.1
        data.y = 4000000.0 + (i // 8) * 0.1
        data.z = 100.0 + np.sin(i) * 0.05
        if fmt in (2, 3, 5, 7, 8, 10):
            data.red = (i * 1000) % 65536
            data.green = np.full(n, 30000)
            data.blue = np.full(n, 65535)
        for ext, backend in [("las", None), ("laz", laspy.LazBackend.Lazrs)]:
            path = os.path.join(tmp, f"f{fmt}.{ext}")
            if backend is None:
                data.write(path)
            else:
                data.write(path, laz_backend=backend)
            with open(path, "rb") as f:
                out(ext, f"point_format_{fmt}_v{version.replace('.', '')}.{ext}", f.read())
    for f in os.listdir(tmp):
        os.remove(os.path.join(tmp, f))
    os.rmdir(tmp)


if __name__ == "__main__":
    ply_seeds()
    gltf_seeds()
    obj_seeds()
    xyz_seeds()
    usd_seeds()
    las_seeds()
