"""The ``kinefuse`` command line: parse -> io -> bind channels to sensors -> estimation -> io/report. No math.

Exit status 0 on success; 2 with a one-line message naming the file, line or field for bad input.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from .model.spec import SpecError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Estimate multi-joint movement from any mix of sensors, with honest error bars.",
)


def _fail(msg: str) -> None:
    typer.echo(f"kinefuse: error: {msg}", err=True)
    raise typer.Exit(2)


@app.command()
def simulate(
    model: str = typer.Argument(..., help="a TOML model spec or a built-in name (arm7, fullbody)"),
    duration: float = typer.Option(10.0, help="trial length (s)"),
    rate: float = typer.Option(100.0, help="frames per second (Hz)"),
    seed: int = typer.Option(0, help="random seed; the output is deterministic for a seed"),
    out: Path = typer.Option(Path("sim"), help="output folder"),
    slide: float = typer.Option(0.0, help="sensor sliding: distance each placement drifts over the trial (m)"),
    sta: float = typer.Option(0.0, help="soft-tissue artefact: displacement per radian of joint motion (m/rad)"),
    dropout: float = typer.Option(0.0, help="probability that a reading is missing in a frame"),
    gaps: int = typer.Option(0, help="number of longer gaps (one sensor missing for --gap-duration)"),
    gap_duration: float = typer.Option(0.5, help="length of each gap (s)"),
    swaps: int = typer.Option(0, help="number of marker label swaps"),
    swap_duration: float = typer.Option(0.3, help="length of each label swap (s)"),
    miscalibrate: bool = typer.Option(True, help="draw the true calibration from the priors"),
) -> None:
    """Simulate a recording: writes recording.csv, truth.csv, model_true.toml (and simulation.json)."""
    from .sensors import load_model
    from .sim.simulate import SimOptions, simulate as run, write_simulation

    try:
        m = load_model(model)
        opts = SimOptions(duration, rate, seed, miscalibrate, slide, sta, dropout, gaps, gap_duration, swaps,
                          swap_duration)
        sim = run(m, opts)
        written = write_simulation(sim, out)
    except SpecError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"{out}: cannot write: {e.strerror or e}")
    typer.echo(
        f"simulated {m.body.name}: {len(sim.time)} frames at {rate:g} Hz, {len(m.sensors)} sensors, "
        f"{m.body.ncoords} coordinates -> {', '.join(str(p) for p in written)}"
    )


@app.command()
def demo(
    out: Path = typer.Option(Path("kinefuse-demo"), help="output folder"),
    seed: int = typer.Option(1, help="random seed"),
) -> None:
    """The paper's 7-DOF arm experiment on built-in data (until the estimator lands: simulation only)."""
    from .sensors import load_model
    from .sim.simulate import SimOptions, simulate as run, write_simulation

    m = load_model("arm7")
    sim = run(m, SimOptions(duration=60.0, rate=100.0, seed=seed, slide=0.03))
    written = write_simulation(sim, out)
    typer.echo("kinefuse demo: the estimator has not landed yet; this demo only simulates the paper's arm.")
    typer.echo(f"simulated arm7: {len(sim.time)} frames, {len(m.sensors)} pose sensors, sliding 3 cm")
    rms = np.sqrt(np.nanmean((sim.true_model.sensor("hand_pose").mean[:3] - m.sensor("hand_pose").mean[:3]) ** 2))
    typer.echo(f"hand sensor placement error of the prior: {rms * 1000:.1f} mm RMS per axis")
    typer.echo(f"wrote {', '.join(str(p) for p in written)}")


def main() -> None:
    try:
        app()
    except SpecError as e:  # pragma: no cover - commands catch their own
        typer.echo(f"kinefuse: error: {e}", err=True)
        sys.exit(2)


import numpy as np  # noqa: E402  (used by demo)
