"""Every error masfdi raises, in one hierarchy.

* :class:`MasfdiError` is the root: ``except MasfdiError`` catches anything masfdi
  raises on purpose.
* :class:`InputError` (also a ``ValueError``) is a problem the user can fix in a file or
  an argument. It names the source (a file or an argument), the field and the problem;
  ``str()`` is the one line the command line prints. Validators that collect several
  problems (like fmpy's) carry them all in ``problems``.
* :class:`DesignError`: the design could not be computed or certified.
* :class:`CosimError`: a co-simulation failed (which instance, when, with which status).
"""
from __future__ import annotations

import signal as _signal


def shown(value) -> str:
    """A value in a message as the user would write it: numbers plainly (numpy's too: ``5.99``, not
    ``np.float64(5.99)``), true/false, text quoted."""
    if hasattr(value, "item") and getattr(value, "shape", None) == ():   # a numpy scalar
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)   # the shortest text that reads back as the same number
    return repr(value) if isinstance(value, str) else str(value)


def one_line(text: str) -> str:
    """``text`` as it can stand in one line of a message: a newline or another control character a file's
    key or value holds (a TOML key "\\r") is written as its escape, never as a line break."""
    return text if text.isprintable() else repr(text)[1:-1]


class MasfdiError(Exception):
    """Root of the errors masfdi raises.

    ``except MasfdiError`` catches anything masfdi raises on purpose: ``InputError`` (a problem the
    user can fix in a file or an argument), ``DesignError`` (the design could not be computed or
    certified), ``CosimError`` (a co-simulation failed: which instance, when, with which status) and
    ``ContractError`` (FMUs masfdi wrote break the network contract, a bug of masfdi's). An
    interruption by a signal (``KeyboardInterrupt``, ``Terminated``) is no MasfdiError: it is no
    failure of masfdi's.
    """


class InputError(MasfdiError, ValueError):
    """A problem with a file or an argument: which source, which field, what.

    It is also a ``ValueError``. ``str()`` is what the command line prints, one line per problem;
    validators that collect several problems (like fmpy's) carry them all in ``problems``. Its
    subclasses name the kind of input: ``SpecError``, ``DesignFileError``, ``ReportError``,
    ``BuildError``, ``NetworkError``, ``SSPError``, ``CampaignError``, ``LinearizeError``, ``IdentifyError`` and
    others.

    Parameters
    ----------
    source : str or Path
        The file or the argument (e.g. ``--engine``) the problem is in.
    field : str
        The field within it (e.g. ``simulation.step``; ``(file)`` for the file as a whole).
    problem : str
        What is wrong, in the user's terms.

    Attributes
    ----------
    problems : list of str
        Every one-line message, ``source: field: problem``.
    source : str
        The source of the first problem.
    field : str
        The field of the first problem.
    problem : str
        The first problem.
    """

    def __init__(self, source, field: str, problem: str):
        self.source, self.field, self.problem = one_line(str(source)), one_line(str(field)), one_line(str(problem))
        self.problems = [f"{self.source}: {self.field or repr(self.field)}: {self.problem}"]
        super().__init__(self.problems[0])

    @classmethod
    def collected(cls, problems: list[str]):
        """One error for several ``source: field: problem`` lines found by a validator."""
        problems = [one_line(str(p)) for p in problems]   # a line holds what a file held: never a line break
        first = problems[0].split(": ", 2)
        source, field, problem = (first + ["", ""])[:3]
        err = cls(source, field, problem)
        err.problems = list(problems)
        err.args = ("\n".join(problems),)
        return err

    def __str__(self) -> str:
        return "\n".join(self.problems)

    def __reduce__(self):  # raised in worker processes too: must cross back whole
        return (_rebuild_input_error, (type(self), self.problems))


def _rebuild_input_error(cls, problems):
    return cls.collected(problems)


class SpecError(InputError):
    """A problem with a network specification (TOML)."""


class DesignFileError(InputError):
    """A saved design file that cannot be used."""


class ReportError(InputError):
    """A report.json that cannot be used (e.g. for its thresholds)."""


class BuildError(InputError):
    """The design, the thresholds or the output folder cannot give a network of FMUs."""


class NetworkError(InputError):
    """A network folder (network.json and its FMUs) that is missing or inconsistent."""


class SSPError(InputError):
    """An SSP archive, or a network to export as one, that cannot be used."""


class ConformanceError(InputError):
    """A conformance kit that cannot be exported as asked, or a result or reference that cannot be compared."""


class AugmentError(InputError):
    """A user's system (SSP archive) or the TOML beside it that masfdi augment cannot take."""


class CampaignError(InputError):
    """Campaign arguments, or a campaign folder, that cannot be used."""


class ContractError(MasfdiError):
    """FMUs that masfdi wrote do not honour the network contract (masfdi/contract.py): a bug of masfdi's.

    ``problems`` holds every finding, one line each."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("the FMUs written break the network contract (please report this):\n  "
                         + "\n  ".join(self.problems))

    @classmethod
    def collected(cls, problems: list[str]):
        return cls(problems)

    def __reduce__(self):
        return (type(self), (self.problems,))


class LinearizeError(InputError):
    """An FMU that cannot be linearized as asked (no model exchange, no states, a bad mapping, a failure)."""


class IdentifyError(InputError):
    """An FMU whose model cannot be identified as asked (no co-simulation, no input, a bad mapping or
    setting, a failed experiment, data that fix no model)."""


class PlantCheckError(SpecError):
    """A plant FMU that its agent's linear model does not describe (the plant check refused it).

    ``checks`` holds every agent's figures (:class:`masfdi.plants.check.AgentCheck`) where known."""

    checks: dict = {}

    @classmethod
    def collected(cls, problems: list[str], checks: dict | None = None):
        err = super().collected(problems)
        err.checks = dict(checks or {})
        return err


class DescriptionError(MasfdiError, ValueError):
    """An FMU's model description cannot be read; the text says why (callers put it into their own
    message: file, field, problem)."""


class ExportLibraryError(MasfdiError, RuntimeError):
    """pythonfmu's export library, with masfdi's patches, cannot be compiled on this machine."""


class DesignError(MasfdiError):
    """The design could not be computed."""


class CertificationError(DesignError):
    """A norm or index could not be certified (the solver gave no verified answer)."""


class CosimError(MasfdiError, RuntimeError):
    """A co-simulation failed: which instance, at what time, in which call, with which status.

    ``messages`` are what the FMU logged (its own words); ``results`` holds what
    was recorded before the failure, if anything.
    """

    def __init__(self, instance: str, time: float, function: str, status: str, messages=(),
                 results=None):
        self.instance, self.time, self.function, self.status = instance, time, function, status
        self.results = results
        self.messages = list(messages)
        said = f"; it said: {self.messages[-1]}" if self.messages else ""
        super().__init__(f"{instance}: {function} at t = {time:.6g} s returned {status}{said}")

    def __reduce__(self):  # calibration runs fail in worker processes: the error must cross back
        return (type(self), (self.instance, self.time, self.function, self.status, self.messages, self.results))


class LibcosimError(CosimError):
    """libcosim failed or is not available; the message is libcosim's last error."""

    def __init__(self, message: str):
        self.instance, self.time, self.function, self.status = None, None, None, None
        self.results, self.messages = None, []
        RuntimeError.__init__(self, message)

    def __reduce__(self):
        return (type(self), (str(self),))


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, handled like Ctrl-C: work stops, ``finally`` blocks clean up, results so far stay.
    Not a MasfdiError: like KeyboardInterrupt, it is no failure of masfdi's. ``signum`` is the signal."""

    signum: int = _signal.SIGTERM


# The signals that stop a command cleanly (a terminal's Ctrl-C, a kill or a CI timeout, a closed terminal).
STOP_SIGNALS = (_signal.SIGINT, _signal.SIGTERM, _signal.SIGHUP)


def interruption(signum: int, detail: str = "") -> KeyboardInterrupt:
    """The exception that stops the work on signal ``signum``: KeyboardInterrupt for SIGINT (as Python's
    own), :class:`Terminated` for the others; :func:`signal_of` gives the signal back."""
    if signum == _signal.SIGINT:
        return KeyboardInterrupt(detail)
    exc = Terminated(detail)
    exc.signum = signum
    return exc


def signal_of(exc: KeyboardInterrupt) -> int:
    """The signal that raised ``exc`` (SIGINT for a plain KeyboardInterrupt)."""
    return exc.signum if isinstance(exc, Terminated) else _signal.SIGINT


def signal_name(signum: int) -> str:
    return _signal.Signals(signum).name


__all__ = ["Terminated", "MasfdiError", "InputError", "SpecError", "DesignFileError", "ReportError", "BuildError",
           "NetworkError", "SSPError", "PlantCheckError", "LinearizeError", "IdentifyError", "CampaignError",
           "ConformanceError", "AugmentError", "ContractError", "DescriptionError", "ExportLibraryError", "DesignError", "CertificationError", "CosimError", "LibcosimError"]
