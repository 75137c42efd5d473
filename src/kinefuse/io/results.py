"""Results out: ``states.csv``, ``results.nc`` (xarray, h5netcdf) and ``summary.json`` (FORMATS.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .recording import write_csv


def write_states_csv(path: str | Path, time: np.ndarray, names: tuple[str, ...], mean: np.ndarray,
                     std: np.ndarray) -> None:
    """``time``, then ``<name>, <name>.std`` for every quantity."""
    cols: list[str] = []
    for name in names:
        cols += [name, f"{name}.std"]
    values = np.empty((len(time), 2 * len(names)))
    values[:, 0::2] = mean
    values[:, 1::2] = std
    write_csv(path, time, cols, values)


def write_netcdf(path: str | Path, dataset) -> None:
    dataset.to_netcdf(path, engine="h5netcdf")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_summary(path: str | Path, summary: dict) -> None:
    with open(path, "w") as f:
        json.dump(_jsonable(summary), f, indent=2)
        f.write("\n")
