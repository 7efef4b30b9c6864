"""LAS/LAZ fixtures and read-backs for tests/las_output.rs, through laspy (and lazrs for LAZ).

    las_fixtures.py column FORMAT OUT.las OUT.laz   a standing column, Z up, every dimension set
    las_fixtures.py compare IN OUT                  what OUT kept of IN, and its ao and RGB
    las_fixtures.py read OUT                        OUT's points, RGB, ao and header

Each prints JSON on stdout.
"""

import json
import sys

import numpy as np
import laspy


def column(fmt, out_las, out_laz):
    """A column 1 m across and 4 m tall standing on its base (a statue without its floor), at
    georeferenced coordinates, in a shuffled order, with intensity, returns, classification,
    GPS time, RGB (when the format has it) and an extra-bytes dimension of its own."""
    fmt = int(fmt)
    around, up = 40, 50
    a, k = np.meshgrid(np.arange(around), np.arange(up), indexing="ij")
    theta = 2 * np.pi * a.ravel() / around
    x = 500_000.0 + 0.5 * np.cos(theta)
    y = 4_000_000.0 + 0.5 * np.sin(theta)
    z = 100.0 + 4.0 * k.ravel() / (up - 1)
    perm = np.random.default_rng(7).permutation(x.size)
    x, y, z = x[perm], y[perm], z[perm]
    m = x.size
    header = laspy.LasHeader(point_format=fmt, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.0005])
    header.offsets = np.array([500_000.0, 4_000_000.0, 90.0])
    extra_type = np.float32 if fmt >= 6 else np.uint16
    header.add_extra_dim(
        laspy.ExtraBytesParams(name="reflectance", type=extra_type, description="test dimension")
    )
    header.vlrs.append(
        laspy.VLR(user_id="aobake_test", record_id=42, description="kept", record_data=b"hello")
    )
    data = laspy.LasData(header)
    data.x, data.y, data.z = x, y, z
    idx = np.arange(m)
    data.intensity = (idx * 37 % 65536).astype(np.uint16)
    data.return_number = (1 + idx % 3).astype(np.uint8)
    data.number_of_returns = np.full(m, 3, dtype=np.uint8)
    data.classification = (idx % (31 if fmt < 6 else 200)).astype(np.uint8)
    data.user_data = (idx % 251).astype(np.uint8)
    data.point_source_id = (idx % 7).astype(np.uint16)
    if "gps_time" in data.point_format.dimension_names:
        data.gps_time = 1.0e8 + idx * 0.001
    if "red" in data.point_format.dimension_names:
        data.red = (idx * 11 % 65536).astype(np.uint16)
        data.green = (idx * 13 % 65536).astype(np.uint16)
        data.blue = np.full(m, 40000, dtype=np.uint16)
    data.reflectance = (np.linspace(-1, 1, m) if fmt >= 6 else idx % 1000).astype(extra_type)
    data.write(out_las)
    data.write(out_laz, laz_backend=laspy.LazBackend.Lazrs)
    print(json.dumps({"points": int(m), "z_min": float(z.min()), "z_max": float(z.max())}))


def read(path):
    f = laspy.read(path)
    dims = set(f.point_format.dimension_names)
    rgb = np.stack([f.red, f.green, f.blue], axis=1).tolist() if "red" in dims else None
    return f, {
        "format": int(f.header.point_format.id),
        "version": str(f.header.version),
        "count": int(len(f.points)),
        "world": np.stack([f.x, f.y, f.z], axis=1).tolist(),
        "scales": f.header.scales.tolist(),
        "offsets": f.header.offsets.tolist(),
        "extra_dims": list(f.point_format.extra_dimension_names),
        "ao": np.asarray(f["ao"]).tolist() if "ao" in dims else None,
        "ao_dtype": str(np.asarray(f["ao"]).dtype) if "ao" in dims else None,
        "rgb": rgb,
        "vlrs": [[v.user_id, v.record_id] for v in f.header.vlrs],
    }


def compare(inp, out):
    a = laspy.read(inp)
    b, info = read(out)
    out_dims = set(b.point_format.dimension_names)
    info["kept"] = {
        d: bool(d in out_dims and np.array_equal(np.asarray(a[d]), np.asarray(b[d])))
        for d in a.point_format.dimension_names
    }
    info["input_dims"] = list(a.point_format.dimension_names)
    info["same_scales"] = bool(np.array_equal(a.header.scales, b.header.scales))
    info["same_offsets"] = bool(np.array_equal(a.header.offsets, b.header.offsets))
    print(json.dumps(info))


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "column":
        column(*args)
    elif cmd == "compare":
        compare(*args)
    elif cmd == "read":
        print(json.dumps(read(*args)[1]))
    else:
        sys.exit(f"unknown command {cmd}")
