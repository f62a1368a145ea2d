"""Binary PLY point clouds with arbitrary per-vertex properties (float32 xyz, uchar rgb, float normals, ...)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io_utils import atomic_path

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}


def write_ply(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """Write vertex properties (name -> (N,) array) as binary little-endian PLY, atomically."""
    n = len(next(iter(columns.values())))
    dtype = np.dtype([(k, np.asarray(v).dtype.newbyteorder("<").str) for k, v in columns.items()])
    rec = np.empty(n, dtype=dtype)
    for k, v in columns.items():
        if len(v) != n:
            raise ValueError(f"PLY column {k} has {len(v)} rows, expected {n}")
        rec[k] = v
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_NP_TO_PLY[np.dtype(dtype[k]).str[1:]]} {k}" for k in dtype.names]
    header.append("end_header")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(rec.tobytes())


def write_cloud_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray | None = None,
                    extra: dict[str, np.ndarray] | None = None) -> None:
    """The scene cloud layout: float x,y,z; uchar red,green,blue; float nx,ny,nz; then extras."""
    xyz = np.asarray(xyz, np.float32)
    rgb = np.asarray(rgb, np.uint8)
    normals = np.zeros_like(xyz) if normals is None else np.asarray(normals, np.float32)
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
            "nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2]}
    cols.update(extra or {})
    write_ply(path, cols)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read the vertex element of a binary (little/big endian) or ASCII PLY into name -> array."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(p, f"cannot read ({exc.strerror or exc})") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(p, "not a PLY file (missing 'ply' magic or end_header)")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements, cur = None, [], None
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                cur = (parts[1], int(parts[2]), [])
                if cur[1] < 0:
                    raise ValueError
                elements.append(cur)
            elif parts[0] == "property" and cur is not None:
                if parts[1] == "list":
                    cur[2].append((parts[4], None))
                else:
                    if parts[1] not in _PLY_TYPES:
                        raise InputError(p, f"unknown PLY property type {parts[1]!r}")
                    cur[2].append((parts[2], _PLY_TYPES[parts[1]]))
        except (IndexError, ValueError):
            raise InputError(p, f"malformed PLY header line {line[:60]!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(p, f"unknown PLY format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise InputError(p, "PLY has no leading vertex element")
    _, n, props = elements[0]
    if any(t is None for _, t in props):
        raise InputError(p, "list properties on vertices are not supported")
    if fmt == "ascii":
        body = data[body_start:].decode("ascii", "replace").split()
        ncol = len(props)
        if len(body) < n * ncol:
            raise InputError(p, f"truncated: expected {n} vertices")
        try:
            arr = np.array(body[: n * ncol], dtype=np.float64).reshape(n, ncol)
        except ValueError:
            raise InputError(p, "ASCII PLY holds a value that is not a number") from None
        return {name: arr[:, i].astype(t) for i, (name, t) in enumerate(props)}
    endian = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, endian + t) for name, t in props])
    if len(data) - body_start < n * dtype.itemsize:
        raise InputError(p, f"truncated: expected {n} vertices of {dtype.itemsize} bytes")
    rec = np.frombuffer(data, dtype=dtype, count=n, offset=body_start)
    return {name: rec[name].astype(rec[name].dtype.newbyteorder("=")) for name in dtype.names}


def read_cloud_ply(path: str | Path):
    """Read a PLY as (xyz float32, rgb uint8, normals float32); missing colour/normals become zeros."""
    cols = read_ply(path)
    for k in ("x", "y", "z"):
        if k not in cols:
            raise InputError(path, f"PLY lacks vertex property {k!r}")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float32)
    n = len(xyz)
    bad = int(np.count_nonzero(~np.isfinite(xyz).all(axis=1)))
    if bad:  # every later stage (fingerprints, kNN, hash grid bounds) assumes finite points
        raise InputError(path, f"{bad} of {n} vertices have non-finite (NaN or inf) coordinates")
    rgb = (np.stack([cols["red"], cols["green"], cols["blue"]], 1).astype(np.uint8)
           if "red" in cols else np.zeros((n, 3), np.uint8))
    normals = (np.nan_to_num(np.stack([cols["nx"], cols["ny"], cols["nz"]], 1).astype(np.float32),
                             nan=0.0, posinf=0.0, neginf=0.0)   # a broken normal becomes unknown (zero)
               if "nx" in cols else np.zeros((n, 3), np.float32))
    return xyz, rgb, normals
