"""The one error a design raises."""

from __future__ import annotations


class DesignError(ValueError):
    """The gains describe no usable controller (one line: what is unstable or unsolvable)."""
