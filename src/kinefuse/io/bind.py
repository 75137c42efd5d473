"""Bind a recording's columns to a model's sensors: one ``(T, dim)`` array per sensor, NaN where missing."""

from __future__ import annotations

import difflib
from pathlib import Path

import numpy as np

from ..model.spec import SpecError
from ..sensors.registry import Model
from .recording import Recording, merge, read_csv


def read_recordings(paths: list[str | Path]) -> Recording:
    """Read one or more recordings (CSV) and fuse them on one timeline."""
    recs = []
    for p in paths:
        p = Path(p)
        suffix = p.suffix.lower()
        if suffix in ("", ".csv", ".txt"):
            recs.append(read_csv(p))
        else:
            raise SpecError(f"{p}: unsupported recording format {suffix!r} (this version reads CSV recordings)")
    if not recs:
        raise SpecError("no recording given")
    return recs[0] if len(recs) == 1 else merge(recs)


def bind(model: Model, recording: Recording) -> list[np.ndarray]:
    """Each sensor's readings in component order. Every model column must be present and every recording
    column must belong to a sensor; otherwise one line lists what is missing and what is extra."""
    wanted = model.columns
    have = set(recording.columns)
    missing = [c for c in wanted if c not in have]
    extra = [c for c in recording.columns if c not in set(wanted)]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {', '.join(missing[:20])}" + (" ..." if len(missing) > 20 else ""))
        if extra:
            hints = []
            for c in extra[:20]:
                close = difflib.get_close_matches(c, missing or wanted, n=1)
                hints.append(f"{c} (did you mean {close[0]}?)" if close else c)
            parts.append(f"extra {len(extra)}: {', '.join(hints)}" + (" ..." if len(extra) > 20 else ""))
        raise SpecError(f"{recording.source}: columns do not match the sensors of {model.body.name}: "
                        + "; ".join(parts))
    index = {c: i for i, c in enumerate(recording.columns)}
    out = [np.array(recording.values[:, [index[c] for c in s.columns]]) for s in model.sensors]
    if not any(np.any(np.all(np.isfinite(z), axis=1)) for z in out):
        raise SpecError(f"{recording.source}: no usable reading (every reading is missing or non-finite)")
    return out
