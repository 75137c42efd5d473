"""The real ring_chain recording (../shared/data/ring_chain): joint angles from IMUs, markers or both, against the
optical segment orientations, through bench/accuracy_ring_chain.py (the model docs/models/ring_chain.toml, the
readings through a mapping file, IMUs at 40 Hz and markers at 30 Hz on one timeline).

The first 20 s of the trial, the filter; the statistics leave out the first 5 s. Measured on 2026-12-14 (see
docs/imu.md for the whole trial) and asserted with a margin.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "ring_chain" / "trial1"
if not (DATA / "omc.csv").exists():
    pytest.skip(f"shared data not available: {DATA}", allow_module_level=True)
sys.path.insert(0, str(ROOT / "bench"))
import accuracy_ring_chain as ring  # noqa: E402  (bench/, after the skip)


def _rows(sensors: str, **overrides):
    rows, facts = ring.run("rigid", sensors, "filter", 0.0, 20.0, 5.0, 0.015, overrides)
    return {seg: (rmse, ratio, std) for seg, rmse, ratio, std, _ in rows}, facts


def test_imus_and_markers():
    # measured: hinges 0.60-0.79 deg, the spherical joint 2.16 deg; error / std 0.56-2.09
    rows, facts = _rows("imu-markers")
    assert facts["frames"] > 1300  # 40 Hz and 30 Hz readings on one timeline: most instants are one stream's
    for seg in ("seg3", "seg4", "seg5"):
        assert rows[seg][0] < 1.2, rows
    assert rows["seg2"][0] < 3.0, rows
    for seg, (_, ratio, _) in rows.items():
        assert 0.3 < ratio < 3.0, (seg, rows)


def test_imus_alone():
    # measured: hinges 1.23-2.06 deg; the spherical joint 4.39 deg with a std of 34 deg: its heading about the
    # vertical is seen only through the accelerometers' lever arms, and its error bar says so. With
    # observability = "frame" (the gyroscope biases of the base and of seg2 held at 0; they are 5-10 mrad/s) the
    # spherical joint was 13.4 deg, its heading drifting with the biases
    rows, _ = _rows("imu")
    for seg in ("seg3", "seg4", "seg5"):
        assert rows[seg][0] < 2.5, rows
    assert rows["seg2"][0] < 6.0, rows
    assert rows["seg2"][2] > rows["seg2"][0]


def test_imus_with_magnetometers_in_a_disturbed_field():
    # The chain lies at rest in a disturbed field for its first ~3 s (120 readings per IMU; the field's angle to
    # the vertical reads 15-140 deg off at IMUs 1-4). measured: 2.21 / 1.03 / 1.69 / 1.16 deg, with 95-108
    # readings of each of those magnetometers left out. Without the model's tolerances, bias and gain (as the
    # model file was before): 8.23 / 11.94 / 12.11 / 108.32 deg, seg5's hinge turned by the disturbed start.
    rows, facts = _rows("imu-mag")
    for seg in ("seg3", "seg4", "seg5"):
        assert rows[seg][0] < 2.5, rows
    assert rows["seg2"][0] < 3.5, rows
    left_out = {w.split(":")[0]: int(w.split(":")[1].split()[0]) for w in facts["warnings"]
                if "left out as disturbed" in w}
    for k in (1, 2, 3, 4):
        assert 60 <= left_out.get(f"imu{k}_mag", 0) <= 200, left_out


def test_imus_alone_with_the_imu_config():
    # docs/configs/ring_chain_imu.toml (jerk_std 500 instead of the model's 1000). measured: 2.82 / 1.65 / 0.95 /
    # 1.92 deg over 5-20 s (the model's 1000: 4.39 at the spherical joint, test_imus_alone); the whole trial 2.53 /
    # 1.00 / 0.77 / 1.93
    from kinefuse.api import load_options
    from kinefuse.sensors import load_model

    config = ROOT / "docs" / "configs" / "ring_chain_imu.toml"
    options = load_options(load_model(ROOT / "docs" / "models" / "ring_chain.toml"), config)
    assert options.jerk_std == 500.0
    rows, _ = _rows("imu", jerk_std=options.jerk_std)
    for seg in ("seg3", "seg4", "seg5"):
        assert rows[seg][0] < 2.3, rows
    assert rows["seg2"][0] < 3.3, rows
