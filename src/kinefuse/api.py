"""The Python API: ``kinefuse.estimate(model, recording, ...) -> Result``.

parse -> io -> bind channels to sensors -> estimation -> Result (an xarray Dataset, a summary, and the
files of FORMATS.md via :meth:`Result.write`). No math here beyond summarising.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np

from .estimation.filter import FilterOutput, build_layout, run_filter, seen_in
from .estimation.layout import carry_parameters
from .estimation.options import EstimationOptions, parse_options
from .estimation.smoother import run_smoother
from .io.bind import bind, read_recordings
from .io.recording import Recording, merge
from .io.results import write_netcdf, write_states_csv, write_summary
from .model.spec import SpecError, read_toml
from .sensors.registry import Model
from .sensors.registry import load_model as _load_model
from .sensors.registry import with_prior_stds, with_sensors

Method = Literal["filter", "smoother"]


def _unit(name: str, model: Model) -> str:
    body = model.body
    base, _, deriv = name.rpartition(".") if name.endswith((".vel", ".acc")) else (name, "", "")
    if base in body.coord_names:
        lin = bool(body.coord_translational[body.coord_index(base)])
        u = "m" if lin else "rad"
        return {"": u, "vel": f"{u}/s", "acc": f"{u}/s^2"}[deriv]
    sensor, _, param = name.partition(".")
    if ".offset." in name or param.startswith("position"):
        return "m"
    if param.startswith(("rotation", "heading")):
        return "rad"
    if param == "gain":
        return "1"
    if param.startswith("bias"):
        kind = model.sensor(sensor).kind
        return {"gyro": "rad/s", "accel": "m/s^2", "goniometer": "rad"}.get(kind, "1")
    return "1"


@dataclass(frozen=True, eq=False)
class Result:
    """An estimation's output: per-frame values and stds of every quantity, and the run's summary."""

    model: Model
    output: FilterOutput
    method: str
    notes: tuple[str, ...] = ()  # from reading and binding the recordings (ignored labels, absent markers)
    trial: str = "trial"  # the first recording file's stem: names <trial>_ik.mot for OpenSim models

    @property
    def time(self) -> np.ndarray:
        return self.output.time

    @property
    def names(self) -> tuple[str, ...]:
        return self.output.names

    def value(self, name: str) -> np.ndarray:
        return self.output.mean[:, self.names.index(name)]

    def std(self, name: str) -> np.ndarray:
        return self.output.std[:, self.names.index(name)]

    @cached_property
    def dataset(self):
        """``xarray.Dataset`` with ``value`` and ``std`` over dims ``(time, quantity)``, units as attributes."""
        import xarray as xr

        units = [_unit(n, self.model) for n in self.names]
        ds = xr.Dataset(
            {"value": (("time", "quantity"), self.output.mean), "std": (("time", "quantity"), self.output.std)},
            coords={"time": ("time", self.time, {"units": "s"}), "quantity": list(self.names),
                    "units": ("quantity", units)},
            attrs={"model": self.model.body.name, "method": self.method, "software": "kinefuse"},
        )
        ds["value"].attrs["description"] = "posterior mean"
        ds["std"].attrs["description"] = "posterior standard deviation"
        return ds

    @cached_property
    def summary(self) -> dict:
        o = self.output
        sensors = self.model.sensors
        # a pose's position residuals (m) under its name, its rotation residuals (rad) under '<name>.rotation'
        rms = {key: (float(np.sqrt(o.residual_sq[key] / cnt)) if cnt else None)
               for key, cnt in o.residual_count.items()}
        markers = [s.name for s in sensors if s.kind == "marker"]
        summary = {
            "frames": int(len(o.time)),
            "frames_per_second": float(len(o.time) / o.seconds) if o.seconds > 0 else None,
            "method": self.method,
            "residual_rms": rms,
        }
        if markers:
            summary["marker_rms"] = _marker_rms(o, self.model)
        used = o.dof > 0
        nis_per = o.nis[used] / o.dof[used]
        summary["consistency"] = {
            "mean_nis_per_component": float(nis_per.mean()) if used.any() else None,
            "normalised_innovation_ms": {
                key: (o.innovation_sq[key] / cnt if cnt else None) for key, cnt in o.residual_count.items()},
            "note": "normalised innovation squared at the prediction, per reading component: about 1 when the "
                    "noise and process models fit the data",
        }
        n3 = 3 * self.model.body.ncoords
        summary["parameters"] = {
            name: {"value": float(o.mean[-1, n3 + i]), "std": float(o.std[-1, n3 + i]),
                   "prior": float(o.layout.params.mean[i]), "prior_std": float(o.layout.params.prior_std[i]),
                   "unit": _unit(name, self.model)}
            for i, name in enumerate(o.layout.params.names)
        }
        summary["unobservable"] = list(o.layout.warnings)
        summary["started_frame"] = int(o.started_frame)
        summary["iterations_per_frame"] = float(o.iterations.mean()) if len(o.iterations) else 0.0
        summary["status"] = {s: o.status.count(s) for s in sorted(set(o.status))}
        summary["events"] = list(o.events)
        summary["rejected"] = {k: v for k, v in o.rejected.items() if v}
        summary["disturbed"] = {k: v for k, v in o.disturbed.items() if v}
        summary["warnings"] = list(self.notes) + list(o.warnings)
        return summary

    def anatomical_angles(self, segment: str, sequence: str) -> tuple[np.ndarray, np.ndarray]:
        """Euler angles ``(T, 3)`` (intrinsic ``sequence``) of a ball joint and their stds (delta method)."""
        if segment not in self.output.ball_cov:
            raise KeyError(f"{segment!r} is not a ball or free joint")
        seg = self.model.body.segments[self.model.body.segment_index(segment)]
        names = [f"{segment}.{c}" for c in seg.joint.coords[-3:]]
        r = np.stack([self.value(n) for n in names], 1)
        from .analysis.angles import euler_with_std

        e, sd, _ = euler_with_std(r, self.output.ball_cov[segment], sequence)
        return e, sd

    def write(self, out: str | Path) -> list[Path]:
        """Write ``states.csv``, ``results.nc`` and ``summary.json`` into ``out``; for a model read from an
        ``.osim`` file also ``<trial>_ik.mot`` and, when segment offsets or marker placements were calibrated,
        ``<model>_kinefuse.osim`` (the model with those of the last frame; the other sensors' parameters, such as
        an IMU's rotation, are in ``states.csv`` and ``summary.json`` only)."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_states_csv(out / "states.csv", self.time, self.names, self.output.mean, self.output.std)
        write_netcdf(out / "results.nc", self.dataset)
        write_summary(out / "summary.json", self.summary)
        written = [out / "states.csv", out / "results.nc", out / "summary.json"]
        if str(self.model.source).lower().endswith(".osim"):
            written.append(self.write_mot(out / f"{self.trial}_ik.mot"))
            markers = {s.name for s in self.model.sensors if s.kind == "marker"}
            if any(".offset." in n or (n.split(".")[0] in markers and ".position." in n)
                   for n in self.output.layout.params.names):  # what the .osim holds was calibrated
                from .io.osim_write import write_estimated_osim

                written.append(write_estimated_osim(self, out / f"{Path(self.model.source).stem}_kinefuse.osim"))
        return written

    def offsets(self) -> np.ndarray:
        """The joint offsets per frame ``(T, S, 3)``: estimated where the run estimated them, else the prior."""
        body = self.model.body
        off = np.broadcast_to(body.offsets, (len(self.time),) + body.offsets.shape).copy()
        for i, seg in enumerate(body.segment_names):
            for k, ax in enumerate("xyz"):
                if f"{seg}.offset.{ax}" in self.names:
                    off[:, i, k] = self.value(f"{seg}.offset.{ax}")
        return off

    def sensor_params(self, sensor) -> np.ndarray:
        """A sensor's parameters per frame, ``(T, p)``: the estimate where it is a state, else its prior mean."""
        params = np.broadcast_to(sensor.mean, (len(self.time), len(sensor.mean))).copy()
        for k, name in enumerate(sensor.qualified_param_names()):
            if name in self.names:
                params[:, k] = self.value(name)
        return params

    def _on_my_times(self, recording: Recording | str | Path, lab_axes: Sequence[str] | None) -> Recording:
        """``recording`` (read if a path), which must have this result's times."""
        rec = recording if isinstance(recording, Recording) else read_recordings([recording], lab_axes)
        if len(rec.time) != len(self.time) or not np.allclose(rec.time, self.time, atol=1e-9):
            raise SpecError(f"{rec.source}: its times are not this result's ({len(rec.time)} frames against "
                            f"{len(self.time)})")
        return rec

    def marker_errors(self, recording: Recording | str | Path, markers: Sequence[str] | None = None,
                      lab_axes: Sequence[str] | None = None) -> tuple[tuple[str, ...], np.ndarray]:
        """The distance (m) between each marker of ``recording`` and the model's marker, with this result's
        coordinates, offsets and placements, per frame: ``(names, (T, M))``, NaN where the file has no reading.
        ``markers``: those to compare (default: every marker sensor the recording has); the recording must
        have this result's times. OpenSim's ``marker_error_RMS`` is
        :func:`kinefuse.analysis.markers.marker_error_rms` of it over the markers OpenSim's IK used."""
        from .analysis.markers import model_marker_positions

        rec = self._on_my_times(recording, lab_axes)
        have = set(rec.columns)
        sensors = [s for s in self.model.sensors if s.kind == "marker" and f"{s.name}.x" in have
                   and (markers is None or s.name in markers)]
        positions = {s.name: self.sensor_params(s)[:, :3] for s in sensors}
        q = np.stack([self.value(c) for c in self.model.body.coord_names], 1)
        pred = model_marker_positions(self.model, q, self.offsets(), positions)
        names = tuple(positions)
        err = np.stack([np.linalg.norm(pred[n] - rec.select(n, ("x", "y", "z")), axis=1) for n in names], 1) \
            if names else np.zeros((len(self.time), 0))
        return names, err

    def orientation_errors(self, recording: Recording | str | Path, sensors: Sequence[str] | None = None,
                           lab_axes: Sequence[str] | None = None) -> tuple[tuple[str, ...], np.ndarray]:
        """The angle (rad) between each orientation sensor's reading in ``recording`` and the model's, with this
        result's coordinates and sensor parameters (rotation, heading), per frame: ``(names, (T, S))``, NaN where
        the file has no reading (OpenSense's orientation errors are these angles). ``sensors``: those to compare
        (default: every orientation sensor the recording has); ``lab_axes`` as for :func:`estimate`; the
        recording must have this result's times."""
        from .model.kinematics import forward
        from .model.rotations import quat_conj, quat_mul, rotvec_from_quat

        rec = self._on_my_times(recording, lab_axes)
        have = set(rec.columns)
        chosen = [s for s in self.model.sensors if s.kind == "orientation" and f"{s.name}.qw" in have
                  and (sensors is None or s.name in sensors)]
        q = np.stack([self.value(c) for c in self.model.body.coord_names], 1)
        kin = forward(self.model.body, q, offsets=self.offsets())
        errors = []
        for s in chosen:
            pred = s.predict(self.model.body, kin, self.sensor_params(s))
            z = rec.select(s.name, ("qw", "qx", "qy", "qz"))
            z = z / np.linalg.norm(z, axis=1, keepdims=True)
            errors.append(np.linalg.norm(rotvec_from_quat(quat_mul(quat_conj(pred), z)), axis=1))
        names = tuple(s.name for s in chosen)
        return names, (np.stack(errors, 1) if errors else np.zeros((len(self.time), 0)))

    def write_mot(self, path: str | Path) -> Path:
        """The coordinates as OpenSim writes IK results: every coordinate of the ``.osim`` model, under its
        OpenSim name, rotations in degrees, translations in metres; locked coordinates at their default,
        coupled ones from their coupler, unconverted (as OpenSim writes them)."""
        from .io.osim import coordinate_values, read_osim
        from .io.sto import write_mot

        osim = read_osim(self.model.source)
        body = self.model.body
        known = {c.name for c in osim.coordinates}
        q = {name.split(".", 1)[1]: self.value(name) for name in body.coord_names if name.split(".", 1)[1] in known}
        values = coordinate_values(osim, q)
        cols, data = [], []
        for c in osim.coordinates:
            v = np.broadcast_to(values[c.name], self.time.shape).astype(float)
            cols.append(c.name)
            # OpenSim converts rotational coordinates only: a coupled one (the Rajagopal knee's _beta) stays
            # as its coupler gives it (walking_IK_osim46.mot, markers_walk_ik_osim46.mot)
            data.append(np.degrees(v) if c.motion_type == "rotational" else v)
        path = Path(path)
        write_mot(path, self.time, cols, np.stack(data, 1), name="Coordinates", in_degrees=True)
        return path


def load_model(source: str | Path | dict, marker_set: str | Path | None = None, *,
               sensors: Sequence[dict] | None = None, locked: Sequence[str] | None = None,
               where: str = "config") -> Model:
    """A model from a TOML file, a built-in name (``arm7``, ``fullbody``), a dict shaped like the TOML, or an
    OpenSim ``.osim`` file (read without OpenSim and converted with default priors: marker placements and
    segment sizes 2 cm, :func:`kinefuse.io.osim_model.model_from_osim`).

    ``marker_set``: an OpenSim marker set file whose markers are added to an ``.osim`` model first (a generic
    model such as ``gait2354_simbody.osim`` has none; its scale setup's ``gait2354_Scale_MarkerSet.xml`` has
    them), replacing markers of the same name (:func:`kinefuse.io.osim.read_marker_set`).

    ``sensors``: sensor tables (FORMATS.md ``[[sensors]]``, a ``--config`` file's) added to the model: the way
    to put IMUs on an ``.osim`` model, whose bodies they sit on are then kept (:func:`with_sensors`).
    ``locked``: OpenSim coordinates of an ``.osim`` model to hold at their default value, as if locked in the
    file (a config's ``[model] locked``). Their errors are one line naming ``where`` (the config file)."""
    is_osim = isinstance(source, (str, Path)) and str(source).lower().endswith(".osim")
    label = source if isinstance(source, (str, Path)) else "<dict>"
    if is_osim:
        from .io.osim import read_marker_set, read_osim
        from .io.osim_model import lock_coordinates, model_from_osim

        osim = read_osim(source)
        if locked:
            osim = lock_coordinates(osim, locked, f"{where}: model.locked")
        if marker_set is not None:
            osim = read_marker_set(marker_set, osim)
        model = model_from_osim(osim, sensors=list(sensors or ()), where=str(where))
        # (with a marker set, the .osim writer adds its markers)
        return model if marker_set is None else replace(model, marker_set=str(marker_set))
    if marker_set is not None:
        raise SpecError(f"--marker-set: {marker_set} adds OpenSim markers to an OpenSim .osim model; "
                        f"the model {label} is not one (give its markers as sensors in the spec)")
    if locked:
        raise SpecError(f"{where}: model.locked: locks coordinates of an OpenSim .osim model; the model {label} "
                        "is not one (set the coordinate's prior in the spec instead)")
    model = _load_model(source)
    return with_sensors(model, list(sensors), str(where)) if sensors else model


def load_options(model: Model, config: str | Path | None = None, calibration: str | None = None,
                 **overrides) -> EstimationOptions:
    """The model's ``[estimation]`` table, then a ``--config`` file's, then explicit overrides."""
    opts = parse_options(model.estimation, model.source)
    if config is not None:
        opts = parse_options(_estimation_table(config), str(config), opts)
    if calibration is not None:
        if calibration not in ("all", "sensors", "off"):
            raise SpecError(f"--calibration: must be all, sensors or off, got {calibration!r}")
        opts = replace(opts, calibration=calibration)
    return replace(opts, **overrides) if overrides else opts


def estimate(model: Model | str | Path, *recordings: Recording | str | Path, method: Method = "filter",
             options: EstimationOptions | None = None, config: str | Path | None = None,
             calibration: str | None = None, progress: Callable[[int, int], None] | None = None,
             lab_axes: Sequence[str] | None = None, ik_setup: str | Path | None = None,
             static: str | Path | Recording | None = None, marker_set: str | Path | None = None,
             scale_setup: str | Path | None = None) -> Result:
    """Estimate the movement (and calibration) in ``recordings`` with ``model``.

    ``model``: a :class:`Model`, a TOML path, a built-in name or an OpenSim ``.osim`` file; ``recordings``:
    Recording objects or paths (CSV, TRC, C3D, OpenSense ``.sto``, ``*.map.toml``), fused on one timeline.
    ``lab_axes`` turns marker files' lab axes, and OpenSense orientation files' earth frame, into the model's
    (e.g. ``("x", "z", "-y")`` for a Z-up lab or IMU earth frame and a Y-up model; default: a ``[recording]
    lab_axes`` entry of the ``config`` file, else the file's axes as they are). The ``config`` file may also add
    sensors to the model (``[[sensors]]`` tables as in a model spec: e.g. IMUs on an ``.osim`` model), lock
    OpenSim coordinates (``[model] locked = [names]``: held at their default) and set priors (``[priors]``:
    ``position_std``, ``offset_std``, ``initial_std``, ``scale_std``, name pattern -> std). ``ik_setup``: an OpenSim IK setup XML whose marker
    weights become noise stds and whose coordinate tasks become priors (:mod:`kinefuse.io.ik_setup`); as
    OpenSim's IK, it then has no outlier gate unless the model's or the config's ``[estimation]`` sets
    ``outlier_probability`` (an ``options`` object given here is used as it is).
    ``static``: a static trial (the subject standing still) estimated first, by the smoother; the movement
    trial starts from its posterior calibration (means and their full covariance, the latter divided by the
    ``[estimation] static_weight`` option, 1 by default: see :class:`EstimationOptions`). ``marker_set``: an OpenSim
    marker set file added to an ``.osim`` model (see :func:`load_model`). ``scale_setup``: an OpenSim scale
    setup (:func:`~kinefuse.io.ik_setup.read_scale_setup`) whose marker placer's tasks fit the static trial, as
    OpenSim places the markers (marker weights as noise, coordinate tasks as priors; the movement trial keeps
    ``ik_setup``'s); its ``marker_file``, within the placer's ``time_range``, is the static trial unless
    ``static`` is given (then all of it), and its ``marker_set_file`` the marker set unless ``marker_set`` is.
    Its measurements are not used: the segment sizes are estimated, not scaled by marker distances.
    Raises :class:`SpecError` for bad input.
    """
    scale, static_range, setup_notes = None, None, []
    if scale_setup is not None:
        from .io.ik_setup import read_scale_setup

        scale = read_scale_setup(scale_setup)
        given = None if isinstance(model, Model) else Path(str(model)).name
        if scale.model_file is not None and given is not None and given != scale.model_file.name:
            setup_notes.append(f"{scale.source}: the setup is for the generic model {scale.model_file.name}, not "
                               f"{given}")
        if marker_set is None and scale.marker_set_file is not None and not isinstance(model, Model) \
                and str(model).lower().endswith(".osim"):
            marker_set = scale.marker_set_file
        if static is None:
            if scale.static_file is None:
                raise SpecError(f"{scale.source}: the marker placer names no marker_file (the static trial): give "
                                "--static")
            static, static_range = scale.static_file, scale.placer.time_range
    sensors, locked = _model_tables(config) if config is not None else ([], None)
    if not isinstance(model, Model):
        model = load_model(model, marker_set, sensors=sensors, locked=locked, where=str(config))
    else:
        if marker_set is not None:
            raise SpecError("marker_set: give the .osim path with it, not a loaded Model "
                            "(kinefuse.load_model(path, marker_set) does both)")
        if locked:
            raise SpecError(f"{config}: model.locked: give the .osim path with this config, not a loaded Model "
                            "(kinefuse.load_model(path, locked=...) does both)")
        if sensors:
            model = with_sensors(model, sensors, str(config))
    if config is not None:
        priors = _priors_table(config)
        if priors:
            model = with_prior_stds(model, priors.get("position_std"), priors.get("offset_std"),
                                    f"{config}: priors", priors.get("initial_std"), priors.get("scale_std"))
    if method not in ("filter", "smoother"):
        raise SpecError(f"--method: must be filter or smoother, got {method!r}")
    if options is None:
        options = load_options(model, config, calibration)
        if ik_setup is not None and "outlier_probability" not in _option_keys(model, config):
            # OpenSim's problem has no outlier gate, and its weights say how much each marker counts, not how
            # well it fits: with 1 cm/√w noise a misplaced marker looks like an outlier, and gating such readings
            # loses whole limbs (rajagopal_walk). An explicit outlier_probability still applies.
            options = replace(options, outlier_probability=0.0)
    elif calibration is not None:
        options = replace(options, calibration=calibration)
    recs = [r for r in recordings if isinstance(r, Recording)]
    paths = [r for r in recordings if not isinstance(r, Recording)]
    if lab_axes is None and config is not None:
        lab_axes = _recording_table(config).get("lab_axes")
    if paths:
        recs.append(read_recordings(paths, lab_axes))
    if not recs:
        raise SpecError("no recording given")
    rec = recs[0] if len(recs) == 1 else merge(recs)
    notes: list[str] = list(setup_notes)
    unused: set[str] = set()  # markers the IK setup does not use in the movement trial (a static trial may)
    if ik_setup is not None:
        from .io.ik_setup import apply_ik_setup, read_ik_setup, task_readings, unused_markers

        setup = read_ik_setup(ik_setup)
        model, tasks, ik_notes = apply_ik_setup(model, setup, keep_unused=static is not None)
        unused = unused_markers(model, setup)
        notes += ik_notes
        if tasks:
            rec = merge([rec, task_readings(rec.time, tasks)])
    readings = bind(model, rec, notes)
    readings = [np.full_like(z, np.nan) if s.name in unused else z for s, z in zip(model.sensors, readings)]
    run = run_smoother if method == "smoother" else run_filter
    params_prior = layout = None
    if static is not None:
        srec = static if isinstance(static, Recording) else read_recordings([static], lab_axes)
        s_model, s_tasks, s_unused = model, tasks if ik_setup is not None else {}, set()
        if scale is not None:
            from .io.ik_setup import static_model, task_readings

            if not scale.placer_applied:
                notes.append(f"{scale.source}: its marker placer is off (apply false); its tasks fit the static "
                             "trial all the same")
            s_model, s_tasks, s_unused, s_notes = static_model(model, scale.placer)
            notes += s_notes
            srec = _in_time_range(srec, static_range, scale.source)
        if s_tasks:
            srec = merge([srec, task_readings(srec.time, s_tasks, "--ik-setup coordinate tasks" if scale is None
                                              else "--scale-setup marker-placer tasks")])
        s_read = [np.full_like(z, np.nan) if s.name in s_unused else z
                  for s, z in zip(s_model.sensors, bind(s_model, srec, notes))]
        # the static trial is offline whatever the method: the smoother (the filter grows overconfident on
        # the weakly determined placements of a trial that repeats one pose)
        s_out = run_smoother(s_model.body, s_model.sensors, srec.time, s_read, options)
        if s_out.started_frame < 0:
            raise SpecError(f"{srec.source}: --static: no frame of the static trial determines every coordinate; "
                            "its calibration cannot be used")
        X, P = s_out.final
        src = s_out.layout
        # the movement trial's own layout: the static's coordinate tasks may determine combinations that it
        # cannot (OpenSim's lumbar_extension = 0 in the static pose), which it then holds at the static's value
        seen = seen_in(readings)  # (a marker of the static trial may be missing from the movement trial)
        dst = src if s_model is model and seen == seen_in(s_read) else build_layout(model.body, model.sensors,
                                                                                    options, seen)
        # (options.static_weight: the static's information counted that many times; 1 by default)
        layout, beta0, P_bb0 = carry_parameters(src, X[src.beta], P[src.beta, src.beta] / options.static_weight,
                                                dst)
        params_prior = (beta0, P_bb0)
        rms = _marker_rms(s_out, s_model)
        notes.append(f"calibration from the static trial {srec.source} ({len(srec.time)} frame"
                     + ("s" if len(srec.time) != 1 else "")
                     + (f", marker RMS {rms:.4g} m" if rms is not None else "")
                     + (f", its information counted {options.static_weight:g} times: static_weight)"
                        if options.static_weight != 1 else ")"))
    out = run(model.body, model.sensors, rec.time, readings, options, progress, layout=layout,
              params_prior=params_prior)
    if static is not None:
        moved = static_disagreement(s_out, out)
        if moved:
            notes.append(f"the movement trial moved {len(moved)} parameter(s) more than {DISAGREEMENT:g} of the static "
                         "trial's stds from its calibration (largest: "
                         + ", ".join(f"{name} {z:+.1f}" for name, z in moved[:3])
                         + "): the two trials disagree, as when the model misses some markers in the movement (soft "
                         "tissue, rigid segments) or does not fit the static pose; the [estimation] option "
                         "static_weight sets how much the static trial counts")
    trial = Path(str(paths[0])).name.split(".")[0] if paths else "trial"
    return Result(model, out, method, tuple(notes), trial)


def _in_time_range(rec: Recording, time_range: tuple[float, float] | None, source: str) -> Recording:
    """The frames of ``rec`` within a setup file's ``time_range`` (all of them without one)."""
    if time_range is None:
        return rec
    a, b = time_range
    keep = (rec.time >= a - 1e-9) & (rec.time <= b + 1e-9)
    if not keep.any():
        raise SpecError(f"{source}: time_range {a:g} {b:g} holds no frame of {rec.source} "
                        f"({rec.time[0]:g} to {rec.time[-1]:g} s)")
    return replace(rec, time=rec.time[keep], values=rec.values[keep])


def _estimation_table(config: str | Path) -> dict:
    """The ``[estimation]`` table of a config file (or its top-level keys, less the other tables), checked."""
    data = read_toml(config, "config file")
    table = data.get("estimation", {k: v for k, v in data.items() if k not in _CONFIG_TABLES})
    if not isinstance(table, dict):
        raise SpecError(f"{config}: estimation: must be a table")
    return table


def _option_keys(model: Model, config: str | Path | None) -> set[str]:
    """The [estimation] options the model spec and the config file set explicitly."""
    return set(model.estimation) | (set(_estimation_table(config)) if config is not None else set())


DISAGREEMENT = 4.0
"""a parameter whose movement-trial estimate ends this many of the static trial's own stds (unweighted) from the
static's estimate is reported by :func:`estimate`: on simulated trials, where the two agree by construction, the
largest is about 3 (arm7, ``tests/test_static.py``); on gait2354_walk with ``static_weight = 1``, seven of 144
exceed 3 and three exceed 4 (the left foot's offsets, an acromion marker), and none exceeds 2.4 with 100"""


def static_disagreement(static: FilterOutput, movement: FilterOutput,
                        threshold: float = DISAGREEMENT) -> list[tuple[str, float]]:
    """The parameters whose last estimate in the ``movement`` trial differs from the ``static`` trial's last by
    more than ``threshold`` of the static's reported stds, as ``(name, difference / std)``, largest first."""
    at = {name: i for i, name in enumerate(movement.names)}
    out = []
    for k in range(len(static.names) - len(static.layout.params.names), len(static.names)):  # (the parameters)
        j, sd = at.get(static.names[k]), static.std[-1, k]
        if j is not None and sd > 0:
            z = float((movement.mean[-1, j] - static.mean[-1, k]) / sd)
            if abs(z) > threshold:
                out.append((static.names[k], z))
    return sorted(out, key=lambda nz: -abs(nz[1]))


def _marker_rms(out: FilterOutput, model: Model) -> float | None:
    markers = [s.name for s in model.sensors if s.kind == "marker"]
    n = sum(out.residual_count[m] for m in markers)
    return float(np.sqrt(sum(out.residual_sq[m] for m in markers) / n)) if n else None


_CONFIG_TABLES = ("recording", "priors", "model", "sensors")  # a config file's tables besides [estimation]


def _config_table(config: str | Path, name: str, known: Sequence[str]) -> tuple[dict, dict]:
    """The config file's data and its table ``name`` (empty if absent), checked to be a table of ``known`` keys."""
    data = read_toml(config, "config file")
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise SpecError(f"{config}: {name}: must be a table")
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise SpecError(f"{config}: {name}: unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")
    return data, table


def _model_tables(config: str | Path) -> tuple[list[dict], list[str] | None]:
    """A config file's ``[[sensors]]`` (sensor tables added to the model) and ``[model] locked`` (OpenSim
    coordinates held at their default), checked."""
    data, table = _config_table(config, "model", ("locked",))
    sensors = data.get("sensors", [])
    if not isinstance(sensors, list) or not all(isinstance(t, dict) for t in sensors):
        raise SpecError(f"{config}: sensors: must be an array of [[sensors]] tables")
    locked = table.get("locked")
    if locked is not None and (not isinstance(locked, list) or not all(isinstance(c, str) for c in locked)):
        raise SpecError(f"{config}: model.locked: must be a list of OpenSim coordinate names, got {locked!r}")
    return sensors, locked


def _priors_table(config: str | Path) -> dict:
    """The ``[priors]`` table of a config file (``position_std``, ``offset_std``, ``initial_std``, ``scale_std``:
    name pattern -> std), checked."""
    _, table = _config_table(config, "priors", ("position_std", "offset_std", "initial_std", "scale_std"))
    for key, sub in table.items():
        if not isinstance(sub, dict):
            unit = {"initial_std": "rad or m", "scale_std": "relative"}.get(key, "m")
            raise SpecError(f"{config}: priors.{key}: must be a table of name pattern = std ({unit})")
    return table


def _recording_table(config: str | Path) -> dict:
    """The ``[recording]`` table of a config file (``lab_axes``), checked."""
    _, table = _config_table(config, "recording", ("lab_axes",))
    if "lab_axes" in table:
        from .io.markers import lab_rotation

        lab_rotation(table["lab_axes"], f"{config}: recording.lab_axes")
    return table
