"""`kinefuse demo` end to end on a short workload: the table, the figures and the numbers it writes."""

import json
import os
import subprocess
import sys


def test_demo_runs_and_writes_its_outputs(tmp_path):
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "kinefuse", "demo", "--duration", "4", "--out", str(out)],
                       capture_output=True, text=True, env={**os.environ, "COLUMNS": "120", "MPLBACKEND": "Agg"})
    assert p.returncode == 0, p.stderr
    for row in ("upperarm.rx", "forearm.flex", "hand.rz", "joint centres", "sensor positions"):
        assert row in p.stdout
    for png in ("fig2_joint_angles.png", "fig3_sensor_position.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    numbers = json.loads((out / "demo.json").read_text())
    assert set(numbers["joint_rmse_deg"]) == {"upperarm.rx", "upperarm.ry", "upperarm.rz", "forearm.flex",
                                              "forearm.pron", "hand.ry", "hand.rz"}
    # even after 4 s the joint angles are within a few degrees of the truth
    assert max(v["after"] for v in numbers["joint_rmse_deg"].values()) < 5.0
    for f in ("recording.csv", "truth.csv", "model_true.toml"):
        assert (out / "data" / f).stat().st_size > 0
    for f in ("states.csv", "results.nc", "summary.json"):
        assert (out / "estimate" / f).stat().st_size > 0
