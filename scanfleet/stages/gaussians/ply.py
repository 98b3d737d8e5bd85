"""Standard 3DGS PLY (as written by the reference implementation and read by common splat viewers).

Layout: binary little endian, one float32 vertex property each, in this order:
x, y, z, nx, ny, nz (zeros), f_dc_0..2 (degree-0 SH), f_rest_0..3*(K-1)-1 (higher bands, channel-major:
f_rest index = channel * (K-1) + band), opacity (logit), scale_0..2 (log), rot_0..3 (w, x, y, z).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from scanfleet.stages.gaussians.model import GaussianMap


def gaussian_ply_properties(sh_degree: int) -> list[str]:
    """Vertex property names of the standard layout for an SH degree."""
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_gaussian_ply(path, gmap: GaussianMap) -> Path:
    """Write the map to path in the standard 3DGS layout; returns the path."""
    path = Path(path)
    arrays = gmap.to_numpy()
    n = len(gmap)
    columns = [arrays["means"], np.zeros((n, 3), np.float32), arrays["sh_dc"], arrays["sh_rest"],
               arrays["opacity_logits"][:, None], arrays["log_scales"], arrays["quats"]]
    data = np.ascontiguousarray(np.concatenate(columns, axis=1), dtype="<f4")
    names = gaussian_ply_properties(gmap.sh_degree)
    assert data.shape[1] == len(names)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(data.tobytes())
    return path


_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
              "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4"}


def read_ply_header(path) -> tuple[str, int, list[tuple[str, str]], int]:
    """(format, vertex count, [(property name, ply type)], header length in bytes) of a PLY file."""
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file")
        fmt, count, props, element = None, 0, [], None
        while True:
            line = fh.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                if element == "vertex":
                    count = int(words[2])
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list":
                    raise ValueError(f"{path}: list properties on vertices are not supported")
                props.append((words[2], words[1]))
            elif words[0] == "end_header":
                return fmt, count, props, fh.tell()


def read_gaussian_ply(path, device="cpu") -> GaussianMap:
    """Read a standard 3DGS PLY (any property order, float or double) into a GaussianMap."""
    fmt, count, props, offset = read_ply_header(path)
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: only binary_little_endian PLY is supported, got {fmt}")
    dtype = np.dtype([(name, "<" + _PLY_TYPES[t]) for name, t in props])
    data = np.fromfile(path, dtype=dtype, count=count, offset=offset)
    names = set(dtype.names)
    n_rest = len([n for n in names if n.startswith("f_rest_")])
    sh_degree = int(round(math.sqrt(n_rest / 3 + 1))) - 1
    if 3 * ((sh_degree + 1) ** 2 - 1) != n_rest:
        raise ValueError(f"{path}: {n_rest} f_rest properties do not match any SH degree")
    required = set(gaussian_ply_properties(sh_degree)) - {"nx", "ny", "nz"}
    missing = required - names
    if missing:
        raise ValueError(f"{path}: missing 3DGS properties {sorted(missing)}")
    col = lambda *keys: np.stack([data[k].astype(np.float32) for k in keys], axis=1)  # noqa: E731
    arrays = {
        "means": col("x", "y", "z"),
        "sh_dc": col("f_dc_0", "f_dc_1", "f_dc_2"),
        "sh_rest": col(*[f"f_rest_{i}" for i in range(n_rest)]) if n_rest else np.zeros((count, 0), np.float32),
        "opacity_logits": data["opacity"].astype(np.float32),
        "log_scales": col("scale_0", "scale_1", "scale_2"),
        "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
    }
    return GaussianMap.from_numpy(arrays, sh_degree=sh_degree, device=device)
