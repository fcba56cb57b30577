"""The relative model of eq. (2): what agent i sees through z_ij = y_i - y_j.

x_Ni stacks (x_i, x_j1, ..., x_jk) in the order of the neighbour list; A, B_u,
B_f, B_d are block diagonal over those members; C̄, D̄_f, D̄_d have one block
row per neighbour j with H_i in the first block column and -H_j in j's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag

from masfdi.model.spec import Agent, Spec


@dataclass(frozen=True)
class RelativeModel:
    """x' = A x + Bu u + Bf f + Bd d,  z = C x + Df f + Dd d, stacked over ``members``."""

    agent: int
    members: tuple[int, ...]  # (i, *N_i): order of the state, input, fault and disturbance blocks
    A: np.ndarray
    Bu: np.ndarray
    Bf: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    Df: np.ndarray
    Dd: np.ndarray
    state_sizes: tuple[int, ...]
    input_sizes: tuple[int, ...]
    fault_sizes: tuple[int, ...]
    ny: int  # outputs per agent = entries per residual block

    def __post_init__(self):
        n, nb = sum(self.state_sizes), len(self.members) - 1
        m = nb * self.ny
        expected = {"A": (n, n), "Bu": (n, sum(self.input_sizes)), "Bf": (n, sum(self.fault_sizes)),
                    "C": (m, n), "Df": (m, sum(self.fault_sizes)), "Dd": (m, self.Bd.shape[1])}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"Incompatible dimensions of {name} matrix; expected {shape} "
                                 f"but found {getattr(self, name).shape}")

    @property
    def neighbors(self) -> tuple[int, ...]:
        return self.members[1:]

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def nz(self) -> int:
        return self.C.shape[0]

    def state_slice(self, member: int) -> slice:
        """Rows of x_Ni that hold the state of ``member``."""
        return _block(self.state_sizes, self.members.index(member))

    def fault_slice(self, member: int) -> slice:
        return _block(self.fault_sizes, self.members.index(member))

    def block_slice(self, neighbor: int) -> slice:
        """Rows of z_i (and r_i) that form the block of ``neighbor``."""
        b = self.neighbors.index(neighbor)
        return slice(b * self.ny, (b + 1) * self.ny)

    def signature(self) -> np.ndarray:
        """Structure matrix: rows = residual blocks, columns = members; 1 where a fault should show.

        A fault of agent i enters every block of r_i through y_i; a fault of
        neighbour j enters block j only.
        """
        nb = len(self.neighbors)
        s = np.zeros((nb, nb + 1), dtype=bool)
        s[:, 0] = True
        s[np.arange(nb), np.arange(1, nb + 1)] = True
        return s


def _block(sizes: tuple[int, ...], k: int) -> slice:
    start = sum(sizes[:k])
    return slice(start, start + sizes[k])


def _relative_rows(own: np.ndarray, others: list[np.ndarray]) -> np.ndarray:
    """[H_i, -H_j1, 0, ...; H_i, 0, -H_j2, ...; ...]."""
    rows = []
    for b in range(len(others)):
        blocks = [own] + [-h if k == b else np.zeros_like(h) for k, h in enumerate(others)]
        rows.append(np.hstack(blocks))
    return np.vstack(rows)


def relative_model(spec: Spec, agent_id: int) -> RelativeModel:
    """Build the relative model (2) of one agent of ``spec``."""
    own = spec.agent(agent_id)
    members: list[Agent] = [own] + [spec.agent(j) for j in own.neighbors]
    return RelativeModel(
        agent=agent_id,
        members=tuple(a.id for a in members),
        A=block_diag(*[a.A for a in members]),
        Bu=block_diag(*[a.B for a in members]),
        Bf=block_diag(*[a.Bf for a in members]),
        Bd=block_diag(*[a.Bd for a in members]),
        C=_relative_rows(own.C, [a.C for a in members[1:]]),
        Df=_relative_rows(own.Df, [a.Df for a in members[1:]]),
        Dd=_relative_rows(own.Dd, [a.Dd for a in members[1:]]),
        state_sizes=tuple(a.n for a in members),
        input_sizes=tuple(a.nu for a in members),
        fault_sizes=tuple(a.nf for a in members),
        ny=own.ny,
    )


def undetectable_modes(model: RelativeModel, tol: float = 1e-9) -> list[complex]:
    """Eigenvalues of A with Re >= 0 that C cannot see (PBH test); empty when detectable."""
    return _unseen(model.A, model.C, tol)


def _unseen(A: np.ndarray, C: np.ndarray, tol: float) -> list[complex]:
    bad = []
    for lam in np.linalg.eigvals(A):
        if lam.real < -tol:
            continue
        pencil = np.vstack([A - lam * np.eye(A.shape[0]), C])
        s = np.linalg.svd(pencil, compute_uv=False)
        if s[-1] <= tol * max(1.0, s[0]):
            bad.append(complex(lam))
    return bad


def undetectable_agents(spec, member_ids, tol: float = 1e-9) -> dict[int, list[complex]]:
    """The members whose own pair (A_j, C_j) has an unstable mode its outputs do not see: where a relative
    model's undetectable mode comes from, when one agent alone explains it."""
    out = {}
    for j in member_ids:
        a = spec.agent(j)
        bad = _unseen(a.A, a.C, tol)
        if bad:
            out[j] = bad
    return out
