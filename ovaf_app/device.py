"""Device selection: `auto` picks CUDA when available, else CPU. Code never assumes a GPU.

Names are checked against what this machine has (`cuda:N` needs N < the number of CUDA devices), so a bad
`--device` (or a perception config's "device") is one line before any work.
"""
from __future__ import annotations

import re

from .errors import OvafError


def resolve_device(name: str = "auto") -> str:
    import torch

    name = str(name).strip()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return name
    m = re.fullmatch(r"cuda(?::(\d{1,4}))?", name)
    if m is None:
        raise OvafError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise OvafError(f"--device {name}: no CUDA device is available (use --device cpu or auto)")
    count = torch.cuda.device_count()
    if m.group(1) is not None and int(m.group(1)) >= count:
        raise OvafError(f"--device {name}: this machine has {count} CUDA device{'s' if count != 1 else ''} "
                        f"(cuda:0..cuda:{count - 1})")
    return name
