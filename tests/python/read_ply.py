"""Reads PLY files with the `plyfile` library (not our code) and prints, per
file, its vertex and face counts and whether every coordinate is finite,
as one JSON line. Used by tests/export.rs.
"""
import json
import sys

import numpy as np
from plyfile import PlyData


def main(paths):
    out = {}
    for p in paths:
        ply = PlyData.read(p)
        v = ply["vertex"]
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1)
        faces = len(ply["face"]) if "face" in ply else 0
        colours = all(c in v.data.dtype.names for c in ("red", "green", "blue"))
        out[p] = {"vertices": len(v), "faces": faces, "finite": bool(np.isfinite(xyz).all()), "colours": colours}
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
