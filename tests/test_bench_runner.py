"""The benchmark runner (``python -m bench``), run as CI runs it: ``--quick`` (one repeat, short simulations).
No timing is asserted; the test proves the runner runs every method in its own process, writes the page, and
reports each peer as measured or skipped with a reason."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def test_quick_run_writes_the_table(tmp_path):
    out = tmp_path / "benchmarks.md"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "bench", "--quick", "--out", str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    page = out.read_text()
    assert page.startswith("# Benchmarks") and "python -m bench --quick" in page
    rows = {line.split("|")[1].strip(): line for line in page.splitlines()
            if line.startswith("| ") and not line.startswith("| method")}
    assert set(rows) == {"kinefuse-off", "kinefuse-all", "biorbd-ekf", "biorbd-ik", "opensim-solver",
                         "opensim-tool", "kinefuse-startup", "kinefuse-arm7", "kinefuse-fullbody"}
    for name in ("kinefuse-arm7", "kinefuse-fullbody"):  # need nothing outside the repository
        assert "skipped" not in rows[name] and "| 200 |" in rows[name], rows[name]
    assert "skipped: --quick" in rows["opensim-tool"]
    if (DATA / "gait2354_walk").is_dir():
        assert "| 151 |" in rows["kinefuse-off"] and "| 151 |" in rows["kinefuse-all"]
        seconds = float(rows["kinefuse-startup"].split("|")[5].split()[0])
        assert seconds > 0  # (measured, not judged: no timing is asserted)
    for name in ("biorbd-ekf", "biorbd-ik", "opensim-solver"):
        cells = [c.strip() for c in rows[name].split("|")]
        assert "skipped" in rows[name] or (cells[4] == "151" and float(cells[5].split()[0]) > 0), rows[name]
