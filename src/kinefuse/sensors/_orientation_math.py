"""Shared algebra of orientation readings (pose and orientation sensors): residual, noise, Jacobian rows.

The residual of a quaternion reading ``q_meas`` against a prediction ``q_pred`` is
``r = log(conj(q_pred) ⊗ q_meas)``, a rotation vector in the predicted sensor frame, the same for ``±q_meas``.
A world-side perturbation ``q_pred -> exp(φ) ⊗ q_pred`` changes it by ``-Jl(r)^-1 R_predᵀ φ``.
"""

from __future__ import annotations

import numpy as np

from ..model import rotations as rot


def residual(q_meas: np.ndarray, q_pred: np.ndarray) -> np.ndarray:
    return rot.rotvec_from_quat(rot.quat_mul(rot.quat_conj(q_pred), q_meas))


def add_noise(q_pred: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``q_pred ⊗ exp(e)``: the reading whose residual is ``e``."""
    return rot.quat_mul(q_pred, rot.quat_from_rotvec(e))


def tangent_map(q_pred: np.ndarray, z: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(Jl(r)^-1, R_pred)`` for one frame: rows of ``H`` for a world-side perturbation ``φ`` are
    ``Jl(r)^-1 R_predᵀ φ``; for a sensor-side one ``ψ`` (``q_pred ⊗ exp(ψ)``) they are ``Jl(r)^-1 ψ``."""
    r = np.zeros(3) if z is None else residual(np.asarray(z, dtype=float), q_pred)
    return rot.left_jacobian_inv(r), rot.matrix_from_quat(q_pred)
