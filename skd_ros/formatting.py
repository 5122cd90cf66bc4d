"""How the reports write numbers: one place, so every table reads alike."""

from __future__ import annotations


def number(value: float | None, digits: int = 3) -> str:
    """Write ``value`` with ``digits`` decimals, or '-' when there is none."""
    return '-' if value is None else f'{value:.{digits}f}'


def percent(value: float | None) -> str:
    """Write a share in [0, 1] as a percentage with one decimal, or '-' if none."""
    return '-' if value is None else f'{100 * value:.1f} %'
