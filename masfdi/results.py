"""Recorded signals of one run, whichever engine produced them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .network import element, signal_key


@dataclass
class Results:
    """``time[k]`` and ``signals["instance.variable"][k]``.

    ``complete`` is False when a run stopped early (interrupted, or an FMU
    failed); what was recorded until then is kept, and ``error`` says why.
    """

    time: np.ndarray
    signals: dict[str, np.ndarray]
    complete: bool = True
    error: str | None = None

    def block(self, instance: str, variable: str, size: int) -> np.ndarray:
        """Columns ``instance.variable[1..size]`` as a (len(time), size) array."""
        return np.column_stack([self.signals[signal_key(instance, element(variable, m + 1))] for m in range(size)])
