"""Algorithm 1's decision rules, in one registry: the spec's ``[evaluation] decision_rule``, the FMUs'
``max_mismatched_blocks``, the decision ranges and the reports all read it.

Every rule decides through :func:`masfdi.runtime.decide`, the function the FMUs (pythonfmu and, in C,
masfdi_observer.c) and the engines share; a rule is the block budget it gives that function: how many
blocks of its neighbours' patterns the named single-fault hypothesis may mismatch. A new rule is one
entry in :data:`DECISION_RULES` (or :func:`register`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class DecisionRule:
    """``budget(max_mismatched_blocks)``: the observers' block budget from the spec's
    ``max_mismatched_blocks`` (read only where ``takes_budget``). ``c_twin``: the native observer
    computes the same decision (it implements the budgeted :func:`masfdi.runtime.decide`)."""

    name: str
    description: str
    budget: Callable[[int], int]
    takes_budget: bool
    c_twin: bool = True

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


def rule_label(name: str, budget: int) -> str:
    """The label of the rule called ``name`` (a report's ``rule``), or the name itself if unregistered."""
    rule = DECISION_RULES.get(name)
    return rule.label(budget) if rule is not None else f"{name} rule"


def rule_of_budget(budget: int) -> str:
    """The rule a bare block budget stands for: the exact rule at 0, else the nearest rule."""
    return "exact" if budget == 0 else "nearest"


__all__ = ["DecisionRule", "DECISION_RULES", "DEFAULT", "register", "rule_label", "rule_of_budget"]
