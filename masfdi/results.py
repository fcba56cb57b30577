"""Recorded signals of one run, whichever engine produced them."""
from __future__ import annotations

import signal
from dataclasses import dataclass

import numpy as np

from masfdi.errors import interruption
from masfdi.network import element, signal_key


@dataclass
class Results:
    """``time[k]`` and ``signals["instance.variable"][k]``.

    ``complete`` is False when a run stopped early (interrupted, or an FMU
    failed); what was recorded until then is kept, and ``error`` says why.
    ``stopped_by`` is the signal that interrupted it, if one did.
    """

    time: np.ndarray
    signals: dict[str, np.ndarray]
    complete: bool = True
    error: str | None = None
    stopped_by: int | None = None

    def raise_if_interrupted(self, detail: str = "") -> None:
        """An interrupted run is no result: raise what its signal raises (masfdi.errors.interruption), with
        ``error`` and ``detail`` as the message."""
        if not self.complete:
            raise interruption(self.stopped_by or signal.SIGINT, "; ".join(x for x in (self.error, detail) if x))

    def block(self, instance: str, variable: str, size: int) -> np.ndarray:
        """Columns ``instance.variable[1..size]`` as a (len(time), size) array."""
        return np.column_stack([self.signals[signal_key(instance, element(variable, m + 1))] for m in range(size)])
