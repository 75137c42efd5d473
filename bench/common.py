"""What the bench scripts share: ``key=value`` overrides of estimation options from the command line."""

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
