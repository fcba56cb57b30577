"""Observer gains: L0 from the H2 filter Riccati equation (Lemma 1).

SKELETON: the H2/H- correction ΔL and the certification are being written;
until then ``design_network`` returns L = L0.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.linalg import solve_continuous_are

from .relative import RelativeModel, relative_model
from .spec import Spec, SpecError, parse_spec, spec_to_dict

DESIGN_FORMAT = "masfdi-design/1"


@dataclass(frozen=True)
class AgentDesign:
    model: RelativeModel
    L: np.ndarray   # designed gain, rows = states of x_Ni, columns = entries of z_i
    L0: np.ndarray  # H2 (Kalman) gain of Lemma 1, the baseline


@dataclass(frozen=True)
class Design:
    spec: Spec  # with the scenario applied
    agents: tuple[AgentDesign, ...]

    def agent(self, agent_id: int) -> AgentDesign:
        return next(a for a in self.agents if a.model.agent == agent_id)


def noise_covariance(model: RelativeModel, noise_weight: float) -> np.ndarray:
    """R = D̄_d D̄_dᵀ, plus noise_weight·I where it is singular (D̄_d = 0 in the actuator scenario)."""
    R = model.Dd @ model.Dd.T
    if np.linalg.matrix_rank(R) < R.shape[0]:
        R = R + noise_weight * np.eye(R.shape[0])
    return R


def h2_gain(model: RelativeModel, noise_weight: float = 1.0) -> np.ndarray:
    """L0 = (Y C̄ᵀ + B_d D̄_dᵀ) R⁻¹ with Y the stabilising solution of the filter Riccati equation."""
    R = noise_covariance(model, noise_weight)
    S = model.Bd @ model.Dd.T
    Y = solve_continuous_are(model.A.T, model.C.T, model.Bd @ model.Bd.T, R, s=S)
    return np.linalg.solve(R, (Y @ model.C.T + S).T).T


def design_network(spec: Spec) -> Design:
    if spec.scenario is None:
        raise ValueError("apply a scenario first: spec.for_scenario(...)")
    agents = []
    for i in spec.ids:
        m = relative_model(spec, i)
        L0 = h2_gain(m, spec.design.noise_weight)
        agents.append(AgentDesign(m, L0, L0))
    return Design(spec, tuple(agents))


def design_to_dict(design: Design) -> dict:
    return {
        "format": DESIGN_FORMAT,
        "scenario": design.spec.scenario,
        "spec": spec_to_dict(design.spec),
        "agents": [{"agent": a.model.agent, "neighbors": list(a.model.neighbors),
                    "gain": a.L.tolist(), "L0": a.L0.tolist()} for a in design.agents],
    }


def save_design(design: Design, path: str | Path) -> Path:
    """Write the design atomically: a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(design_to_dict(design), fh, indent=1)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def load_design(path: str | Path) -> Design:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpecError(path, "(file)", "no such file") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise SpecError(path, "(file)", f"is not a readable design file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != DESIGN_FORMAT:
        raise SpecError(path, "format", f"expected {DESIGN_FORMAT!r}")
    spec = replace(parse_spec(data["spec"], str(path)), scenario=data["scenario"])
    agents = []
    for k, entry in enumerate(data["agents"]):
        m = relative_model(spec, entry["agent"])
        L, L0 = np.array(entry["gain"], dtype=float), np.array(entry["L0"], dtype=float)
        if L.shape != (m.n, m.nz) or L0.shape != (m.n, m.nz):
            raise SpecError(path, f"agents[{k}].gain", f"expected shape {m.n}x{m.nz}, found {L.shape}")
        agents.append(AgentDesign(m, L, L0))
    return Design(spec, tuple(agents))
