"""Estimation options: the ``[estimation]`` table of a model file, or a separate ``--config`` file.

The names of FORMATS.md (``jerk_std``, ``offset_drift``, ``sensor_drift``, ``max_iterations``) are fixed; the
rest are kinefuse's own. Defaults are chosen for human movement sampled at 30-250 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

from ..model.spec import SpecError, _Where, number

Calibration = Literal["all", "sensors", "off"]
InformationPoint = Literal["prediction", "optimum"]
OBSERVABILITY = ("frame", "bias", "window")


@dataclass(frozen=True)
class EstimationOptions:
    jerk_std: float = 100.0
    """white-jerk intensity σ_j of every coordinate (rad/s³/√Hz, m/s³/√Hz for translations): the third
    derivative is white noise with spectral density σ_j²; a segment's ``jerk_std`` overrides it"""
    offset_drift: float = 1e-4
    """random walk of the joint offsets (m/√s): over ``dt`` each drifts with variance ``offset_drift² dt``"""
    sensor_drift: float = 1e-3
    """random walk of the sensor parameters (per unit/√s: m, rad, gain, bias, heading): sliding on the skin;
    a sensor's ``drift`` overrides it"""
    max_iterations: int = 10
    """Levenberg-Marquardt iterations per frame at most"""
    smoother_passes: int = 5
    """``--method smoother``: Gauss-Newton passes over the whole trial at most (each a forward filter on the
    readings linearised at the current trajectory and a Rauch-Tung-Striebel backward pass); it stops earlier
    when no state moves by more than ``step_tolerance`` standard deviations of the pass's forward filter (at
    least the smoothed ones); a last pass at the final trajectory gives the reported covariances"""
    step_tolerance: float = 0.1
    """stop iterating when the step, measured in prior standard deviations (``sqrt(δᵀ P̃⁻¹ δ)``), is below this
    (with the posterior at the prediction, the filter's default, also when the next step is predicted to be:
    ``update.map_update``'s ``stop_on_contraction``)"""
    initial_rate_std: float = 1.0
    """prior std of every coordinate's rate at the first frame (rad/s, m/s)"""
    initial_acc_std: float = 10.0
    """prior std of every coordinate's acceleration at the first frame (rad/s², m/s²)"""
    information_at: InformationPoint = "prediction"
    """where the measurement Jacobian of the posterior information ``P⁻¹ = P̃⁻¹ + Hᵀ V⁻¹ H`` is evaluated: at
    the prediction X̃ (default) or at the LM optimum X̂ (the paper's eq. 14). The estimate itself is the LM
    optimum either way. At the optimum, H is taken where the noise of the frame has been fitted, and on
    marker data this makes the filter overconfident along weakly determined parameters (segment lengths,
    joint centres along the limb): on simulated fullbody data 47 of 159 parameters ended with error/std > 2
    with "optimum", 26 with "prediction", and the placements improved (8.1 mm from 10.6) instead of
    worsening (11.7 mm); on the arm with pose sensors the two agree"""
    parameter_jacobian_at_prediction: float = 0.0
    """experimental, off by default (0): in every Levenberg-Marquardt iteration of the filter after the
    calibration has started, the Jacobian's parameter columns are ``w H_β(X̃) + (1 − w) H_β(X_i)``, this
    weight ``w`` on the prediction's and the rest on the iterate's (the coordinates' columns are always the
    iterate's; frames solved from the prior and the smoother use the iterate's). Along parameter combinations
    that a frame determines only through curvature (a one-marker hand: the wrist centre against the marker's
    lever), the iterate's Jacobian is correlated with the frame's own noise and the filter drifts one way
    (``bench/accuracy_hand_lever.py``: +38 mm in 20 s, error/std 13), the prediction's neglects the curvature and
    it drifts the other (-16 mm); 0.7 cancels the two there (-0.4 mm, error/std 0.3; seeds 2-5 0.2-1.5, 1 and
    10 mm noise 1.6 and 0.4) and on simulated fullbody leaves 15 of 159 parameters with error/std > 2 instead of
    27, the placements 4.4 mm from 10.6 instead of 8.1, with 3.97 LM iterations per frame instead of 3.01. On
    the hand lever the cancelling weight is 0.66-0.78 over 36 variants (lever 5-12 cm, noise 2-10 mm, the wrist's
    range halved or not, two seeds; 0.7 leaves -5 to +7 mm where 0 drifts +24 to +48 and 1 drifts -11 to -21).
    But it is not one weight for every combination: on fullbody over 60 s the feet get worse as the hands get
    better (``foot_r.ry`` RMSE 1.8, 3.2, 5.5, 8.3 deg with 0, 0.3, 0.5, 0.7, even with the weight on the marker
    rows alone), so it is not the default (measured 2026-12-14; the issue 3 note has the commands)"""
    relinearise: int = 0
    """experimental, off by default (0): every this many frames the filter goes back over the frames since the
    last time and relinearises them by one Gauss-Newton step of their MAP problem, the smoother's step on that
    block: the Rauch-Tung-Striebel means over the filter's own pass give the block's smoothed trajectory, and a
    forward pass with every frame's readings linearised there (instead of at each frame's own prediction)
    gives the state the filter goes on from. Still causal: a frame's estimate uses the readings up to it. The
    calibration's information is then gathered at better estimates, and the filter is less overconfident:
    on simulated arm7 (seed 6) the parameters' error/std is 1.3-1.7 at 1-2 s instead of 3.4-3.7 with 10; on
    fullbody 14 of 159 parameters end with error/std > 2 instead of 28 (largest 4.2 instead of 14.9) with 25;
    the hand lever's wrist centre drifts 15 mm in 20 s instead of 40 (error/std 4.2 instead of 17). It costs
    about 1.7 times the filter's time on fullbody (1.55-1.76 in ``python bench/speed_relinearise.py``,
    2026-12-15; 2.06 before the block's RTS means were taken without factoring each prediction,
    :func:`.smoother.rts_means`, in the same window; arm7 1.50 when first measured; mostly one linear Kalman pass
    over the block) and keeps each frame's posterior covariance (N x N) and its update's Bᵀ and H (N x m each)
    in memory: about 25 MB for fullbody with 25. Blocks with a re-initialisation, a
    Grassia flip or frames before the calibration starts are left as they are. Not the default: it slows the
    filter, and the tests built on the plain filter's drift would need new premises (see the issue 3 note).
    ``relinearise_lag`` (below) takes it to about the smoother's accuracy"""
    relinearise_lag: int = 0
    """experimental, with ``relinearise`` (0: none): a fixed lag. Each block is relinearised only once this many
    frames after it have been filtered too, at the Rauch-Tung-Striebel means over the block and those frames:
    the block's last frames are then linearised at estimates that have seen what came after them, not at their
    own filtered ones. The filter goes on from the block and the lag's frames relinearised there; the lag's frames
    are relinearised again with the next block. Still causal: a frame's estimate uses the readings up to it.
    With ``relinearise = 25, relinearise_lag = 25`` the hand lever's wrist centre ends +8.9, +3.2 and +5.3 mm
    off after 20 s (seeds 1-3; error/std over the second half 2.3, 1.3, 1.3) instead of +15.5, +8.7 and +11.1
    without the lag (4.2, 2.7, 2.7) and +40 with the filter; the smoother ends +6.8, +2.6 and +4.3. On fullbody
    over 60 s the placements end 4.2 mm from the truth (prior 10.6; without the lag 5.2, the filter 11.5, the
    smoother 4.1), with 10 of 159 parameters beyond 2 stds (largest 3.7; the smoother 10, largest 4.1), and the
    feet at 2.0-3.3 deg RMSE with error/std 0.7-1.05 (the smoother's 2.3-3.0 deg). It costs 2.3-2.6 times the
    filter's time on fullbody (without the lag about 1.7; ``python bench/speed_relinearise.py``, 2026-12-15; 3.34
    before the RTS means without factors, in the same window) and keeps B + L frames' covariances and updates in
    memory where ``relinearise`` alone keeps B (about 50 MB for fullbody with 25 + 25). Blocks of 50 with 25 of
    lag do as well (the hand lever +8.7, +3.1, +5.4 mm; fullbody over 60 s 4.2 mm, 10 beyond 2 stds) at 2.2-2.3
    times the filter's time (2.67 before), about 230 frames/s. On arm7 it changes little (``python
    bench/accuracy_relinearise.py``). Measured 2026-12-15; docs/error_bars.md"""
    relinearise_step: str = "kalman"
    """experimental, with ``relinearise``: how a block is relinearised. ``kalman`` (the default): a forward
    Kalman pass with every frame's readings linearised at the block's smoothed trajectory (a Gauss-Newton step
    of the block's MAP problem: new means and new covariances). ``chord``: only the means are solved again, by a
    chord step of that problem, the filter's own gains and covariances kept (its Hessian, the gradient at the
    smoothed trajectory; the same fixed point): ``m N + N²`` a frame instead of a Kalman update. Where the
    chord step moves the block's last state more than :data:`.smoother.CHORD_FALLBACK` of the filter's stds
    (in the first blocks, while the filter's linearisation is still far off, chord steps overshoot), the block
    takes the Kalman pass instead. The means come out as good as the Kalman pass's, the stds stay the filter's:
    on the hand lever (``bench/accuracy_hand_lever.py``, 25 + 25, seeds 1-3) the wrist centre ends +6.2, +3.6,
    +3.8 mm off after 20 s with error/std 3.1, 2.1, 1.8 (``kalman``: +8.9, +3.2, +5.3 mm, 2.3, 1.3, 1.3; the
    plain filter +40 mm, 17); fullbody over 60 s ends with placements 4.1 mm off (``kalman`` 4.2, the plain
    filter 11.5) and 11 of 159 parameters beyond 2 stds (``kalman`` 10), at 1.35-1.39 times the filter's time
    instead of 2.16-2.60 (``python bench/speed_relinearise.py --settings 0,50+25,50+25c,25+25,25+25c``, measured
    2026-12-15; a setting's trailing ``c`` is this option). So: the calibration's values nearly as the
    smoother's at real-time speed, its error bars as overconfident as the plain filter's (docs/error_bars.md)"""
    outlier_probability: float = 1e-6
    """a reading is rejected as an outlier (mislabelled marker, glitch) when its normalised innovation
    squared under the predicted covariance exceeds the chi-square quantile ``1 - outlier_probability`` for
    its number of components; every rejection is counted in summary.json. 0: no gate (every reading is used)"""
    divergence_nis: float = 25.0
    """a frame is inconsistent when its normalised innovation squared per reading component exceeds this"""
    divergence_frames: int = 20
    """that many inconsistent frames in a row is a divergence: the coordinates are re-initialised from the data"""
    hold_unobservable: bool = True
    """hold the parameter combinations no data can determine at their prior (see
    ``kinefuse.estimation.observability``); False estimates them like the rest, as a literal transcription of
    the paper would (kept for comparison: the filter then drifts and grows overconfident along them)"""
    observability: str = "bias"
    """how the combinations to hold are found: ``frame`` lets every frame's coordinates, rates and accelerations
    move independently (exact for markers and pose sensors; for gyroscopes and accelerometers it also holds
    combinations that are determined only through time, such as a gyroscope's bias); ``window`` then releases
    those that a few frames determine when rates must be the derivatives of the coordinates
    (:func:`~kinefuse.estimation.observability.release_by_dynamics`); ``bias`` (the default) releases, of
    those, only the gyroscope biases. A constant gyroscope bias turns the orientation steadily, which gravity
    and the joints reveal; the other releases of ``window`` are absorbed by smooth motion to within a
    polynomial's accuracy, and the filter grows overconfident along them (docs/imu.md). Without gyroscopes the
    three are the same"""
    static_weight: float = 1.0
    """``--static`` / ``--scale-setup``: how many times its own information the static trial's calibration
    counts for in the movement trial's prior (its posterior covariance of the parameters divided by this). 1,
    the default, is the Bayesian combination of the two trials with every reading's error independent, as the
    simulated data are. On real marker data the movement's errors are not independent: soft tissue moves the
    same way at every step, and a model's rigid segments and locked joints miss the same way (gait2354's rigid
    foot against toes that bend at every push-off), so the movement's frames add up to far less information about
    the calibration than they claim, and left alone they pull it off the static's (on gait2354_walk the left
    thigh 28 mm longer than OpenSim's scaling makes it, the lumbar joint 13-78 mm higher). A larger weight trusts the static trial, where the subject stands in a known
    pose with the landmarks palpated; OpenSim's practice (scale and place the markers from the static trial,
    then hold the model fixed in the movement) is the limit of a very large one. On ``gait2354_walk`` from the
    generic model with OpenSim's scale setup (``docs/real_data.md``, ``docs/configs/gait2354_generic.toml``), the
    largest RMS difference of hip, knee and ankle flexion from OpenSim's IK is 3.81 deg with 1, 2.96 with 20,
    2.61 with 100, 2.55 with 200 and 3.70 with the static's calibration held (1e6), with the filter; the
    smoother's 4.72, 3.07, 2.90 and 2.81 (marker errors 7-17 mm, OpenSim's 21.9; measured 2026-12-15). Whatever the
    weight, a parameter that the movement moves more than 4 of the static's own stds from the static's estimate
    is reported (``api.static_disagreement``): the sign that the two trials disagree"""
    calibration: Calibration = "all"
    """which parameters are estimated: every one with a nonzero prior std (``all``), the sensors' only
    (``sensors``), or none (``off``: all held at their prior means)"""

    def __post_init__(self) -> None:
        if self.information_at not in ("prediction", "optimum"):
            raise SpecError(f"estimation option information_at: must be prediction or optimum, got {self.information_at!r}")
        if self.calibration not in ("all", "sensors", "off"):
            raise SpecError(f"estimation option calibration: must be all, sensors or off, got {self.calibration!r}")
        if self.observability not in OBSERVABILITY:
            raise SpecError(f"estimation option observability: must be frame, bias or window, got {self.observability!r}")
        if not isinstance(self.relinearise, int) or self.relinearise < 0:
            raise SpecError("estimation option relinearise: must be a whole number of frames >= 0, got "
                            f"{self.relinearise!r}")
        if not isinstance(self.relinearise_lag, int) or self.relinearise_lag < 0:
            raise SpecError("estimation option relinearise_lag: must be a whole number of frames >= 0, got "
                            f"{self.relinearise_lag!r}")
        if self.relinearise_lag and not self.relinearise:
            raise SpecError("estimation option relinearise_lag: needs relinearise (the block size) too; got "
                            f"relinearise_lag = {self.relinearise_lag} with relinearise = 0")
        if self.relinearise_step not in ("kalman", "chord"):
            raise SpecError("estimation option relinearise_step: must be kalman or chord, got "
                            f"{self.relinearise_step!r}")
        if self.relinearise_step != "kalman" and not self.relinearise:
            raise SpecError("estimation option relinearise_step: needs relinearise (the block size) too; got "
                            f"relinearise_step = {self.relinearise_step} with relinearise = 0")
        if not (isinstance(self.static_weight, (int, float)) and math.isfinite(self.static_weight)
                and self.static_weight > 0):
            raise SpecError(f"estimation option static_weight: must be a positive number, got {self.static_weight!r}")
        if not 0.0 <= self.parameter_jacobian_at_prediction <= 1.0:
            raise SpecError("estimation option parameter_jacobian_at_prediction: must be between 0 and 1, got "
                            f"{self.parameter_jacobian_at_prediction!r}")


_INT_FIELDS = {"max_iterations", "divergence_frames", "smoother_passes", "relinearise", "relinearise_lag"}
_OFF_AT_ZERO = {"relinearise", "relinearise_lag"}  # (of those, 0 is a value: off)


def parse_options(table: dict[str, Any], source: str = "<options>", base: EstimationOptions | None = None
                  ) -> EstimationOptions:
    """Options from an ``[estimation]`` table; unknown names are rejected with the list of known ones."""
    w = _Where(source, "estimation")
    known = {f.name for f in fields(EstimationOptions)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise w.err(key, f"unknown estimation option (known: {', '.join(sorted(known))})")
        if key == "information_at":
            if value not in ("prediction", "optimum"):
                raise w.err(key, f"must be prediction or optimum, got {value!r}")
            values[key] = value
        elif key == "hold_unobservable":
            if not isinstance(value, bool):
                raise w.err(key, f"must be true or false, got {value!r}")
            values[key] = value
        elif key == "observability":
            if value not in OBSERVABILITY:
                raise w.err(key, f"must be frame, bias or window, got {value!r}")
            values[key] = value
        elif key == "calibration":
            if value not in ("all", "sensors", "off"):
                raise w.err(key, f"must be all, sensors or off, got {value!r}")
            values[key] = value
        elif key == "relinearise_step":
            if value not in ("kalman", "chord"):
                raise w.err(key, f"must be kalman or chord, got {value!r}")
            values[key] = value
        elif key in _INT_FIELDS:
            least = 0 if key in _OFF_AT_ZERO else 1
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise w.err(key, f"must be a whole number >= {least}, got {value!r}" if least == 0 else
                            f"must be a positive integer, got {value!r}")
            values[key] = value
        elif key in ("offset_drift", "sensor_drift"):
            values[key] = number(w, table, key, nonneg=True)
        elif key == "parameter_jacobian_at_prediction":
            values[key] = number(w, table, key, nonneg=True)
            if values[key] > 1:
                raise w.err(key, f"must be between 0 and 1, got {value!r}")
        elif key == "outlier_probability":
            values[key] = number(w, table, key, nonneg=True)
            if values[key] >= 1:
                raise w.err(key, f"must be below 1 (0: no gate), got {value!r}")
        else:
            values[key] = number(w, table, key, positive=True)
    try:  # (the checks between options, which the dataclass makes: named with the file too)
        return replace(base or EstimationOptions(), **values)
    except SpecError as e:
        raise SpecError(f"{source}: {e}") from None
