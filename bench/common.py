"""What the bench scripts share: ``key=value`` overrides of estimation options from the command line."""

from __future__ import annotations


def option_value(text: str) -> int | float | str:
    """A command-line option value as the int, float or string it reads as."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text
