"""Synthetic dynamical systems with known sparse bipartite causal graphs, for tests and benchmarks.

Each system is a sum of terms per state delta, ``delta_j = dt * sum_k c_k * g_k(parents_k)``, so its
graph (indexed ``[input, output]`` over ``(s_t, a_t) -> delta s``) is exactly the set of parents
its terms read: an input that no term of output ``j`` reads has no effect on it at all. Terms are
``lin`` (``x``), ``sin`` (``sin(2x)``), ``tanh`` (``tanh(2x)``), ``square`` (``x^2 - 1/3``) and
``prod`` (``x_a * x_b``). Transitions are i.i.d.: states and actions uniform in ``[-1, 1]``, as
random-action data that covers the state space.

Some terms are *minor*: a coefficient several times below the output's strongest term, real and
well above a fit's noise. A calibrated estimator must find them (p near ``1 - rho_min``); the paper's
normalised map gives them a middling p. ``weak_edges`` (edges too small to identify) is empty for
every system here.

Tests (``tests/test_estimation.py``) and benchmarks (``benchmarks/structure_quality.py``) import it
from here.

Example:
    >>> system = SYSTEMS["linear4"]
    >>> system.graph.shape, int(system.graph.sum())
    (torch.Size([5, 4]), 7)
    >>> data = system.transitions(16, generator=torch.Generator().manual_seed(0))
    >>> data["next", "observation"].shape
    torch.Size([16, 4])
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

__all__ = ["Term", "SyntheticSystem", "SYSTEMS", "random_system"]

TERM_KINDS = ("lin", "sin", "tanh", "square", "prod")


@dataclass(frozen=True)
class Term:
    """``coef * g(x[parents])`` added to the delta of ``output``; ``minor`` marks a weak-but-real term."""

    output: int
    kind: str
    parents: tuple[int, ...]
    coef: float
    minor: bool = False

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        a = x[..., self.parents[0]]
        if self.kind == "lin":
            g = a
        elif self.kind == "sin":
            g = torch.sin(2.0 * a)
        elif self.kind == "tanh":
            g = torch.tanh(2.0 * a)
        elif self.kind == "square":
            g = a.square() - 1.0 / 3.0
        elif self.kind == "prod":
            g = a * x[..., self.parents[1]]
        else:
            raise ValueError(f"unknown term kind {self.kind!r}; choose from {TERM_KINDS}")
        return self.coef * g


@dataclass(frozen=True)
class SyntheticSystem:
    """A system ``s' = s + dt * f(s, a)`` given by its terms; ``graph`` is bool ``[n + p, n]``."""

    name: str
    n_states: int
    n_actions: int
    terms: tuple[Term, ...]
    dt: float = 0.1
    noise_std: float = 0.0
    weak_edges: tuple[tuple[int, int], ...] = ()

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(f"s{i}" for i in range(self.n_states))

    @property
    def action_names(self) -> tuple[str, ...]:
        return tuple(f"a{i}" for i in range(self.n_actions))

    @property
    def graph(self) -> torch.Tensor:
        graph = torch.zeros(self.n_states + self.n_actions, self.n_states, dtype=torch.bool)
        for term in self.terms:
            graph[list(term.parents), term.output] = True
        return graph

    @property
    def minor_edges(self) -> tuple[tuple[int, int], ...]:
        """Edges that only minor terms create (weak relative to the output's other parents, but real)."""
        major = {(i, t.output) for t in self.terms if not t.minor for i in t.parents}
        return tuple(sorted({(i, t.output) for t in self.terms if t.minor for i in t.parents} - major))

    def delta(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], -1)
        out = torch.zeros_like(obs)
        for term in self.terms:
            out[..., term.output] += term(x)
        return self.dt * out

    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return obs + self.delta(obs, action)

    def transitions(self, count: int, *, generator: torch.Generator | None = None) -> TensorDict:
        """``count`` i.i.d. transitions: ``observation``, ``action``, ``("next", "observation")``."""
        obs = torch.rand(count, self.n_states, generator=generator) * 2 - 1
        action = torch.rand(count, self.n_actions, generator=generator) * 2 - 1
        next_obs = self.step(obs, action)
        if self.noise_std:
            next_obs = next_obs + self.dt * self.noise_std * torch.randn(next_obs.shape, generator=generator)
        return TensorDict({"observation": obs, "action": action, ("next", "observation"): next_obs}, [count])


def random_system(name: str, n_states: int, n_actions: int, kinds: tuple[str, ...], *, seed: int,
                  max_parents: int = 2, minor: int = 1, minor_coef: float = 0.15, **kwargs) -> SyntheticSystem:
    """A random sparse system: every output gets 1 to ``max_parents`` major terms of ``kinds``
    (coefficients of magnitude 0.5 to 1.5), every action drives at least one output, and ``minor``
    outputs get one extra term with coefficient ``minor_coef`` on an input that is not yet a parent.

    Example:
        >>> system = random_system("toy", 3, 1, ("lin",), seed=0)
        >>> bool(system.graph.any(0).all()), bool(system.graph[3].any())  # every output has a parent; the action acts
        (True, True)
    """
    g = torch.Generator().manual_seed(seed)
    d = n_states + n_actions

    def draw(high: int) -> int:
        return int(torch.randint(high, (1,), generator=g))

    def coef(low: float = 0.5, high: float = 1.5) -> float:
        sign = 1.0 if draw(2) else -1.0
        return sign * (low + (high - low) * float(torch.rand(1, generator=g)))

    terms = []
    for j in range(n_states):
        for _ in range(1 + draw(max_parents)):
            kind = kinds[draw(len(kinds))]
            parents = (draw(d), draw(d)) if kind == "prod" else (draw(d),)
            if kind == "prod" and parents[0] == parents[1]:
                parents = (parents[0], (parents[0] + 1 + draw(d - 1)) % d)
            terms.append(Term(j, kind, parents, coef()))
    for a in range(n_states, d):  # each action drives some output
        if not any(a in t.parents for t in terms):
            terms.append(Term(draw(n_states), "lin", (a,), coef()))
    for j in torch.randperm(n_states, generator=g)[:minor].tolist():
        parents = {i for t in terms if t.output == j for i in t.parents}
        free = [i for i in range(d) if i not in parents]
        terms.append(Term(j, "lin", (free[draw(len(free))],), minor_coef * (1 if draw(2) else -1), minor=True))
    return SyntheticSystem(name, n_states, n_actions, tuple(terms), **kwargs)


#: The benchmark's systems: sizes 4+1, 8+2 and 12+3, from near-linear to products.
SYSTEMS: dict[str, SyntheticSystem] = {
    system.name: system
    for system in (
        random_system("linear4", 4, 1, ("lin", "lin", "tanh"), seed=0),
        random_system("trig8", 8, 2, ("sin", "tanh", "lin"), seed=1, minor=2),
        random_system("product12", 12, 3, ("prod", "lin", "square"), seed=2, minor=2),
    )
}
