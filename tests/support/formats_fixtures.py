"""Fixtures and checks for tests/formats.rs, made with the reference libraries.

USD with Pixar's usd-core (`pxr`), LAS/LAZ with laspy (+ lazrs), PLY with Open3D and plyfile. Every command prints one JSON
object on stdout: what the Rust test compares against.

    formats_fixtures.py usd-points OUT.(usda|usdc)   Points under a translate/rotate/scale xform
    formats_fixtures.py usd-mesh OUT.(usda|usdc)     a quad Mesh under an xform
    formats_fixtures.py usdz IN.usdc OUT.usdz        packages a layer (UsdUtils)
    formats_fixtures.py usd-read FILE                 what usd-core sees in aobake's output
    formats_fixtures.py usd-validate FILE             usd-core's validators, units and extent
    formats_fixtures.py ply-open3d FILE               what Open3D's legacy and tensor readers see
    formats_fixtures.py ply-plyfile FILE              the properties and values plyfile reads
    formats_fixtures.py las OUT.las OUT.laz           a coloured scan around 1e6 m
    formats_fixtures.py zip-bomb OUT.usdz             a deflated entry of zeros (ratio ~1000)
"""

import json
import sys


def world_points(prim, attr="points", time=None):
    from pxr import Usd, UsdGeom, Gf

    time = Usd.TimeCode.Default() if time is None else time
    xf = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time)
    pts = prim.GetAttribute(attr).Get(time)
    return [list(xf.Transform(Gf.Vec3d(p))) for p in pts]


def usd_points(out):
    from pxr import Usd, UsdGeom, Gf, Vt, Sdf

    stage = Usd.Stage.CreateNew(out)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(100.0, -20.0, 5.0))
    world.AddRotateXYZOp().Set(Gf.Vec3f(30.0, 0.0, 90.0))
    world.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    stage.SetDefaultPrim(world.GetPrim())
    pts = UsdGeom.Points.Define(stage, "/World/Scan")
    pts.AddTranslateOp().Set(Gf.Vec3d(0.5, 0.0, 0.0))
    pts.AddOrientOp().Set(Gf.Quatf(0.9238795, 0.0, 0.3826834, 0.0))
    positions, colors, normals = [], [], []
    n = 24
    for i in range(n):
        for j in range(n):
            x, y = i / (n - 1) - 0.5, j / (n - 1) - 0.5
            positions.append(Gf.Vec3f(x, y, 0.1 * x * x))
            normals.append(Gf.Vec3f(0.0, 0.0, 1.0))
            colors.append(Gf.Vec3f(i / (n - 1), j / (n - 1), 0.5))
    pts.CreatePointsAttr(Vt.Vec3fArray(positions))
    pts.CreateNormalsAttr(Vt.Vec3fArray(normals))
    pts.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    pts.CreateWidthsAttr(Vt.FloatArray([0.01] * len(positions)))
    pv = pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec3fArray(colors))
    # A class prim and an inactive prim with geometry: neither is part of the scene.
    UsdGeom.Points.Define(stage, "/World/Hidden").CreatePointsAttr(
        Vt.Vec3fArray([Gf.Vec3f(9, 9, 9)])
    )
    stage.GetPrimAtPath("/World/Hidden").SetActive(False)
    stage.Save()
    prim = stage.GetPrimAtPath("/World/Scan")
    print(
        json.dumps(
            {
                "world": world_points(prim),
                "colors": [list(c) for c in colors],
                "up": UsdGeom.GetStageUpAxis(stage),
            }
        )
    )


def usd_mesh(out):
    from pxr import Usd, UsdGeom, Gf, Vt

    stage = Usd.Stage.CreateNew(out)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    root = UsdGeom.Xform.Define(stage, "/Root")
    root.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(1000.0, 2000.0, -50.0))
    root.AddRotateYOp().Set(45.0)
    mesh = UsdGeom.Mesh.Define(stage, "/Root/Quad")
    mesh.AddScaleOp().Set(Gf.Vec3f(3.0, 1.0, 2.0))
    mesh.AddRotateXOp().Set(-90.0)
    corners = [Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(1, 1, 0), Gf.Vec3f(0, 1, 0)]
    mesh.CreatePointsAttr(Vt.Vec3fArray(corners))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    stage.SetDefaultPrim(root.GetPrim())
    stage.Save()
    print(json.dumps({"corners": world_points(stage.GetPrimAtPath("/Root/Quad"))}))


def usdz(src, out):
    from pxr import UsdUtils, Sdf

    ok = UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(src), out)
    print(json.dumps({"ok": bool(ok)}))


def usd_read(path):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(path)
    if stage is None:
        raise SystemExit(f"usd-core cannot open {path}")
    prims = [p for p in stage.Traverse() if p.IsA(UsdGeom.Points)]
    if len(prims) != 1:
        raise SystemExit(f"expected one Points prim, found {len(prims)}")
    prim = prims[0]
    pts = UsdGeom.Points(prim)
    api = UsdGeom.PrimvarsAPI(prim)
    dc = api.GetPrimvar("displayColor")
    ao = api.GetPrimvar("ao")
    xf = UsdGeom.Xformable(prim)
    ops = [(op.GetOpName(), op.GetPrecision() == UsdGeom.XformOp.PrecisionDouble) for op in xf.GetOrderedXformOps()]
    translate = [list(op.Get()) for op in xf.GetOrderedXformOps() if op.GetOpType() == UsdGeom.XformOp.TypeTranslate]
    print(
        json.dumps(
            {
                "path": str(prim.GetPath()),
                "default_prim": str(stage.GetDefaultPrim().GetPath()) if stage.GetDefaultPrim() else None,
                "up": UsdGeom.GetStageUpAxis(stage),
                "count": len(pts.GetPointsAttr().Get()),
                "world": world_points(prim),
                "translate": translate,
                "ops": ops,
                "normals": [list(v) for v in pts.GetNormalsAttr().Get()],
                "widths": list(pts.GetWidthsAttr().Get()),
                "widths_interpolation": pts.GetWidthsInterpolation(),
                "display_color": [list(c) for c in dc.Get()],
                "display_color_interpolation": dc.GetInterpolation(),
                "display_color_type": str(dc.GetTypeName()),
                "ao": list(ao.Get()),
                "ao_interpolation": ao.GetInterpolation(),
                "ao_type": str(ao.GetTypeName()),
                "custom_data": prim.GetCustomData(),
            }
        )
    )


def usd_validate(path):
    """Every validator usd-core registers (what `usdchecker` runs), and the stage's units and
    the Points prim's extent next to what usd-core computes for it."""
    from pxr import Usd, UsdGeom, UsdValidation

    stage = Usd.Stage.Open(path)
    if stage is None:
        raise SystemExit(f"usd-core cannot open {path}")
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    found = UsdValidation.ValidationContext(validators).Validate(stage)

    def describe(e):
        v = e.GetValidator()
        return {
            "type": str(e.GetType()).rsplit(".", 1)[-1],
            "name": str(e.GetName()),
            "message": e.GetMessage(),
            "validator": v.GetMetadata().name if v else None,
        }

    prim = stage.GetDefaultPrim()
    pts = UsdGeom.Points(prim)
    time = Usd.TimeCode.Default()
    extent = pts.GetExtentAttr()
    computed = UsdGeom.Boundable.ComputeExtentFromPlugins(pts, time)
    bound = (
        UsdGeom.BBoxCache(time, [UsdGeom.Tokens.default_])
        .ComputeWorldBound(prim)
        .ComputeAlignedRange()
    )
    world = world_points(prim)
    print(
        json.dumps(
            {
                "validators": len(validators),
                "issues": [describe(e) for e in found],
                "meters_per_unit": UsdGeom.GetStageMetersPerUnit(stage),
                "meters_per_unit_authored": stage.HasAuthoredMetadata(
                    UsdGeom.Tokens.metersPerUnit
                ),
                "up": UsdGeom.GetStageUpAxis(stage),
                "up_authored": stage.HasAuthoredMetadata(UsdGeom.Tokens.upAxis),
                "extent_authored": extent.HasAuthoredValue(),
                "extent": [list(v) for v in extent.Get()] if extent.HasAuthoredValue() else None,
                "computed_extent": [list(v) for v in computed] if computed else None,
                "world_bound": [list(bound.GetMin()), list(bound.GetMax())],
                "world_points": [
                    [min(p[k] for p in world) for k in range(3)],
                    [max(p[k] for p in world) for k in range(3)],
                ],
            }
        )
    )


def ply_open3d(path):
    """What Open3D's two readers take from a PLY: the legacy `o3d.io` (points, normals, colours
    as floats) and the tensor `o3d.t.io` (every property by name, with its dtype)."""
    import numpy as np
    import open3d as o3d

    legacy = o3d.io.read_point_cloud(path)
    t = o3d.t.io.read_point_cloud(path)
    attributes = {}
    for name in sorted(t.point):
        a = t.point[name].numpy()
        attributes[name] = {"dtype": str(a.dtype), "values": a.reshape(len(a), -1).tolist()}
    print(
        json.dumps(
            {
                "legacy_points": np.asarray(legacy.points).tolist(),
                "legacy_normals": np.asarray(legacy.normals).tolist(),
                "legacy_colors": np.asarray(legacy.colors).tolist(),
                "tensor": attributes,
            }
        )
    )


def ply_plyfile(path):
    """The vertex element as plyfile reads it: each property's type and values."""
    from plyfile import PlyData

    vertex = PlyData.read(path)["vertex"]
    print(
        json.dumps(
            {
                "properties": [[p.name, p.val_dtype] for p in vertex.properties],
                "values": {p.name: vertex[p.name].tolist() for p in vertex.properties},
            }
        )
    )


def las(out_las, out_laz):
    import numpy as np
    import laspy

    n = 60
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x = 1_000_000.0 + 0.05 * i.ravel() + 0.00037 * j.ravel()
    y = 2_000_000.0 + 0.05 * j.ravel()
    z = 150.0 + 0.2 * np.sin(i.ravel() / 7.0) * np.cos(j.ravel() / 5.0)
    header = laspy.LasHeader(point_format=2, version="1.2")
    header.scales = np.array([0.0001, 0.0001, 0.0001])
    header.offsets = np.array([1_000_000.0, 2_000_000.0, 0.0])
    data = laspy.LasData(header)
    data.x, data.y, data.z = x, y, z
    data.red = (i.ravel() * 1000).astype(np.uint16)
    data.green = (j.ravel() * 1000).astype(np.uint16)
    data.blue = np.full(n * n, 40000, dtype=np.uint16)
    data.write(out_las)
    data.write(out_laz, laz_backend=laspy.LazBackend.Lazrs)
    back = laspy.read(out_las)
    print(
        json.dumps(
            {
                "world": np.stack([back.x, back.y, back.z], axis=1).tolist(),
                "rgb": np.stack([back.red, back.green, back.blue], axis=1).tolist(),
            }
        )
    )


def zip_bomb(out):
    import zipfile

    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("scene.usda", "w") as f:
            block = b"#usda 1.0\n" + b" " * (1 << 20)
            for _ in range(64):
                f.write(block)
    print(json.dumps({"ok": True}))


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    {
        "usd-points": usd_points,
        "usd-mesh": usd_mesh,
        "usdz": usdz,
        "usd-read": usd_read,
        "usd-validate": usd_validate,
        "ply-open3d": ply_open3d,
        "ply-plyfile": ply_plyfile,
        "las": las,
        "zip-bomb": zip_bomb,
    }[cmd](*args)
