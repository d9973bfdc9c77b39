"""Values made JSON-safe: NaN and infinities (not JSON) become null; numpy values and dataclasses
become plain lists and dicts. Used for every JSON the bridge writes (robot state, MCAP topics)."""
from __future__ import annotations

import math
from dataclasses import asdict, is_dataclass
from typing import Any


def plain(obj: Any) -> Any:
    """json.dumps fallback: numpy arrays and scalars via tolist(), dataclasses as dicts."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if is_dataclass(obj) and not isinstance(obj, type):
        return asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


_PLAIN = (str, int, bool, type(None))  # exact types, checked first: most values are these


def json_safe(obj: Any) -> Any:
    """`obj` with every non-finite float replaced by None, recursively."""
    if type(obj) in _PLAIN:
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") or (is_dataclass(obj) and not isinstance(obj, type)):
        return json_safe(plain(obj))
    return obj
