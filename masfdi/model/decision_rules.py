"""Algorithm 1's decision rules, in one registry: the spec's ``[evaluation] decision_rule``, the FMUs'
``max_mismatched_blocks``, the decision ranges and the reports all read it.

Every rule decides through a function of :mod:`masfdi.runtime` that the FMUs (pythonfmu and, in C,
masfdi_observer.c) and the engines share, called as ``f(patterns, max_mismatched_blocks, margins)``: the
entry names it (``function``, one of :data:`masfdi.runtime.RULE_FUNCTIONS`, whose index is the observers'
Integer parameter ``decision_rule``) and the block budget it passes. A new rule is one entry in
:data:`DECISION_RULES` (or :func:`register`), plus its function in masfdi.runtime and its C twin where a
native observer should run it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from masfdi import runtime


@dataclass(frozen=True)
class DecisionRule:
    """``budget(max_mismatched_blocks)``: the observers' block budget from the spec's
    ``max_mismatched_blocks`` (read only where ``takes_budget``). ``function``: the name of its decision
    function in :mod:`masfdi.runtime`. ``c_twin``: the native observer computes the same decision (its
    masfdi_observer.c has the function's twin)."""

    name: str
    description: str
    budget: Callable[[int], int]
    takes_budget: bool
    function: str = "decide"
    c_twin: bool = True
    reads_margins: bool = False  # the function reads the own blocks' margins (runtime.block_margins)

    def __post_init__(self):
        if self.function not in runtime.RULE_FUNCTIONS:
            raise ValueError(f"decision rule {self.name!r}: no function {self.function!r} in masfdi.runtime's "
                             f"RULE_FUNCTIONS")

    @property
    def code(self) -> int:
        """The observers' ``decision_rule`` parameter that selects the function."""
        return runtime.RULE_FUNCTIONS.index(self.function)

    def decide(self, patterns, max_mismatched_blocks: int = 0, margins=None) -> int:
        """The rule's decision on ``patterns`` (as :func:`masfdi.runtime.decide`) with the given budget."""
        return runtime.rule_function(self.code)(patterns, max_mismatched_blocks, margins)

    def label(self, budget: int) -> str:
        """How the reports name the rule with its budget."""
        return f"{self.name} rule" + (f", max_mismatched_blocks = {budget}" if self.takes_budget else "")


DEFAULT = "exact"
DECISION_RULES: dict[str, DecisionRule] = {}


def register(rule: DecisionRule) -> DecisionRule:
    DECISION_RULES[rule.name] = rule
    return rule


register(DecisionRule("exact", "Algorithm 1 as printed: a hypothesis must predict every pattern exactly",
                      budget=lambda _: 0, takes_budget=False))
register(DecisionRule("nearest", "the nearest single-fault hypothesis, if unique and at most "
                                 "max_mismatched_blocks blocks off", budget=int, takes_budget=True))
register(DecisionRule("explain", "the single-fault hypothesis that explains the fired blocks best: a fired "
                                 "block it does not predict costs two silent ones it does, ties go to the "
                                 "evidence (the own blocks' log(J/J_th))", budget=lambda _: 0, takes_budget=False,
                      function="explain", reads_margins=True))


def rule_label(name: str, budget: int) -> str:
    """The label of the rule called ``name`` (a report's ``rule``), or the name itself if unregistered."""
    rule = DECISION_RULES.get(name)
    return rule.label(budget) if rule is not None else f"{name} rule"


def rule_of_budget(budget: int) -> str:
    """The rule a bare block budget stands for: the exact rule at 0, else the nearest rule."""
    return "exact" if budget == 0 else "nearest"


__all__ = ["DecisionRule", "DECISION_RULES", "DEFAULT", "register", "rule_label", "rule_of_budget"]
