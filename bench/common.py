"""What the bench scripts share: ``key=value`` overrides of estimation options from the command line, and the
``B+L`` settings of the relinearised filter."""

from __future__ import annotations


def option_value(text: str) -> bool | int | float | str:
    """A command-line option value as the bool (``true``/``false``), int, float or string it reads as."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def relinearise_options(setting: str):
    """The :class:`~kinefuse.estimation.options.EstimationOptions` of a setting ``B`` (``relinearise = B``; 0: the
    plain filter) or ``B+L`` (with ``relinearise_lag = L``), either with a trailing ``c`` for
    ``relinearise_step = "chord"``."""
    from kinefuse.estimation.options import EstimationOptions

    chord = setting.endswith("c")
    block, _, lag = setting.removesuffix("c").partition("+")
    return EstimationOptions(relinearise=int(block), relinearise_lag=int(lag or 0),
                             relinearise_step="chord" if chord else "kalman")
