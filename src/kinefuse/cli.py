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


def _check_out(out: Path) -> None:
    """Refuse an output folder that cannot be one before any work is done."""
    if out.exists() and not out.is_dir():
        _fail(f"{out}: --out exists and is not a folder")


@app.command()
def simulate(
    model: str = typer.Argument(..., help="a TOML model spec, a built-in name (arm7, fullbody) or an OpenSim .osim"),
    duration: float = typer.Option(10.0, help="trial length (s)"),
    rate: float = typer.Option(100.0, help="frames per second (Hz)"),
    seed: int = typer.Option(0, help="random seed; the output is deterministic for a seed"),
    out: Path = typer.Option(Path("sim"), help="output folder"),
    slide: float = typer.Option(0.0, help="sensor sliding: distance each placement drifts over the trial (m)"),
    slide_sensors: Optional[str] = typer.Option(
        None, help="comma-separated sensors that slide (default: every sensor whose position is estimated)"),
    sta: float = typer.Option(0.0, help="soft-tissue artefact: displacement per radian of joint motion (m/rad)"),
    dropout: float = typer.Option(0.0, help="probability that a reading is missing in a frame"),
    gaps: int = typer.Option(0, help="number of longer gaps (one sensor missing for --gap-duration)"),
    gap_duration: float = typer.Option(0.5, help="length of each gap (s)"),
    swaps: int = typer.Option(0, help="number of marker label swaps"),
    swap_duration: float = typer.Option(0.3, help="length of each label swap (s)"),
    miscalibrate: bool = typer.Option(True, help="draw the true calibration from the priors"),
    motion: str = typer.Option("smooth", help="smooth (sums of sinusoids in each range) | random (white jerk, "
                                              "as the estimator's process model)"),
) -> None:
    """Simulate a recording: writes recording.csv, truth.csv, model_true.toml (and simulation.json)."""
    from .api import load_model
    from .sim.simulate import SimOptions, simulate as run, write_simulation

    _check_out(out)
    try:
        m = load_model(model)
        sliding = tuple(x.strip() for x in slide_sensors.split(",") if x.strip()) if slide_sensors else None
        opts = SimOptions(duration, rate, seed, miscalibrate, slide, sliding, sta, dropout, gaps, gap_duration,
                          swaps, swap_duration, motion)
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
    duration: float = typer.Option(60.0, help="trial length (s)"),
) -> None:
    """The paper's 7-DOF arm experiment end to end on built-in simulated data; prints a summary."""
    from rich.console import Console
    from rich.table import Table

    from .demo import run_demo

    console = Console()
    console.print(f"kinefuse demo: the paper's 7-DOF arm, {duration:g} s at 100 Hz, placements and segment "
                  "sizes about 3 cm off, the forearm sensor sliding 3 cm")
    with _progress() as bar:
        rep = run_demo(out, seed=seed, duration=duration, progress=bar)
    table = Table(title="estimation errors (filter)")
    for col in ("quantity", "first 10 s | start", "after | end", "error/std"):
        table.add_column(col, justify="right" if col != "quantity" else "left")
    for row in rep.rows:
        table.add_row(*row)
    console.print(table)
    s = rep.result.summary
    console.print(f"{s['frames']} frames at {s['frames_per_second']:.0f} frames/s; "
                  f"{s['iterations_per_frame']:.2f} LM iterations per frame")
    for w in s["warnings"]:
        console.print(f"note: {w}")
    console.print("wrote " + ", ".join(str(p) for p in rep.files))


class _progress:
    """A rich progress bar on stderr, as a ``progress(done, total)`` callback."""

    def __enter__(self):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        console = Console(stderr=True)
        self._p = None
        if not console.is_terminal:  # no bar (and no stray newline) when stderr is a file or a pipe
            return self
        self._p = Progress(TextColumn("estimating"), BarColumn(), TextColumn("{task.completed}/{task.total} frames"),
                           TimeRemainingColumn(), console=console, transient=True)
        self._p.__enter__()
        self._task = None
        return self

    def __call__(self, done: int, total: int) -> None:
        if self._p is None:
            return
        if self._task is None:
            self._task = self._p.add_task("estimate", total=total)
        if done % 50 == 0 or done == total:
            self._p.update(self._task, completed=done)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)


@app.command()
def estimate(
    model: str = typer.Argument(..., help="a TOML model spec, a built-in name (arm7, fullbody) or an OpenSim .osim"),
    recordings: list[Path] = typer.Argument(..., help="one or more recordings (CSV, TRC, C3D, OpenSense .sto, "
                                                      "*.map.toml), fused on one timeline"),
    out: Path = typer.Option(Path("kinefuse-out"), help="output folder"),
    method: str = typer.Option("filter", help="filter (causal, real time) | smoother (offline: every frame uses "
                                              "the whole trial)"),
    config: Optional[Path] = typer.Option(None, help="a TOML file with an \\[estimation] table (and a "
                                                     "\\[recording] table: lab_axes)"),
    calibration: Optional[str] = typer.Option(None, help="all | sensors | off (default: the options' value, all)"),
    ik_setup: Optional[Path] = typer.Option(None, help="an OpenSim IK setup XML: marker weights become noise, "
                                                       "coordinate tasks priors"),
    static: Optional[Path] = typer.Option(None, help="a static trial: its calibration is estimated first and the "
                                                     "movement trial starts from it"),
    marker_set: Optional[Path] = typer.Option(None, help="an OpenSim marker set XML (a scale setup's "
                                                         "marker_set_file) whose markers are added to the .osim "
                                                         "model, replacing those of the same name"),
    scale_setup: Optional[Path] = typer.Option(None, help="an OpenSim scale setup XML: its marker placer's tasks "
                                                          "fit the static trial (its marker_file, unless --static), "
                                                          "its marker_set_file is the marker set (unless "
                                                          "--marker-set)"),
) -> None:
    """Estimate movement and calibration: writes states.csv, results.nc and summary.json."""
    from .api import estimate as run

    _check_out(out)
    try:
        if method not in ("filter", "smoother"):
            raise SpecError(f"--method: must be filter or smoother, got {method!r}")
        with _progress() as bar:
            res = run(model, *recordings, method=method, config=config, calibration=calibration, progress=bar,
                      ik_setup=ik_setup, static=static, marker_set=marker_set, scale_setup=scale_setup)
        written = res.write(out)
    except SpecError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"{getattr(e, 'filename', None) or out}: {e.strerror or e}")
    unobservable = set(res.summary["unobservable"])
    if len(unobservable) > 3:  # a full-body marker set has dozens: count them here, list them in the summary
        typer.echo(f"kinefuse: warning: {len(unobservable)} combinations of parameters cannot be determined from "
                   f"any data and are held at their prior (listed in {out / 'summary.json'})", err=True)
    for w in res.summary["warnings"]:
        if len(unobservable) <= 3 or w not in unobservable:
            typer.echo(f"kinefuse: warning: {w}", err=True)
    s = res.summary
    typer.echo(f"estimated {s['frames']} frames at {s['frames_per_second']:.0f} frames/s -> "
               + ", ".join(str(p) for p in written))


def main() -> None:
    try:
        app()
    except SpecError as e:  # pragma: no cover - commands catch their own
        typer.echo(f"kinefuse: error: {e}", err=True)
        sys.exit(2)

