"""Where the model puts each marker, with the estimated coordinates, segment offsets and placements: the
distances to the measured markers are what OpenSim reports as marker errors (``marker_error_RMS``: per frame,
the root mean square over the markers of those distances)."""

from __future__ import annotations

import numpy as np

from ..model.kinematics import forward


def model_marker_positions(model, q: np.ndarray, offsets: np.ndarray,
                           positions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The world positions ``(T, 3)`` of the marker sensors named in ``positions`` (sensor name -> its
    placement ``(T, 3)`` in its segment), at coordinates ``q`` ``(T, n)`` and joint offsets ``(T, S, 3)``."""
    kin = forward(model.body, np.asarray(q, dtype=float), offsets=np.asarray(offsets, dtype=float))
    return {name: model.sensor(name).predict(model.body, kin, np.asarray(x, dtype=float))
            for name, x in positions.items()}


def marker_error_rms(errors: np.ndarray) -> np.ndarray:
    """Per frame, ``sqrt(mean over markers of distance²)`` of ``errors`` ``(T, M)`` (NaN entries left out)."""
    return np.sqrt(np.nanmean(np.asarray(errors, dtype=float) ** 2, axis=1))
