"""Estimating the causal structure distribution from Integrated Gradients of a contribution model."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ..checks import as_dtype, check_finite, check_number, transition_fields
from .structure import CausalStructure

__all__ = ["integrated_gradients", "quadrature", "edge_probabilities", "detection_probabilities",
           "estimate_causal_structure", "shadow_copies", "shadow_names", "with_shadow_inputs", "ESTIMATORS"]

#: The maps from attributions to edge probabilities that :func:`estimate_causal_structure` offers.
ESTIMATORS = ("paper", "noise_floor", "shadow")

#: ``estimator="shadow"``: p = 0.5 where an input's attribution is this many times the strongest
#: shadow's, and the slope of the sigmoid in log r (chosen on linear4, trig8 and diff_drive with
#: 3 shadow copies, checked on product12 and cartpole: docs/structure_quality.md).
SHADOW_THRESHOLD, SHADOW_SHARPNESS = 3.0, 3.0

QUADRATURE_METHODS = ("gausslegendre", "riemann_trapezoid", "riemann_middle", "riemann_left", "riemann_right")


def quadrature(steps: int, method: str = "gausslegendre") -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes ``alpha`` in [0, 1] and weights (summing to 1) of a rule for ``integral_0^1 g``.

    The names are captum's, so results can be compared rule for rule.
    """
    check_number("steps", steps, low=1, integer=True)
    if steps < 1 or (method == "riemann_trapezoid" and steps < 2):
        raise ValueError(f"{method} needs more integration steps, got {steps}")
    if method == "gausslegendre":
        nodes, weights = np.polynomial.legendre.leggauss(steps)
        alphas, weights = (nodes + 1.0) / 2.0, weights / 2.0
    elif method == "riemann_trapezoid":
        alphas = np.linspace(0.0, 1.0, steps)
        weights = np.full(steps, 1.0 / (steps - 1))
        weights[[0, -1]] /= 2.0
    elif method in ("riemann_middle", "riemann_left", "riemann_right"):
        offset = {"riemann_middle": 0.5, "riemann_left": 0.0, "riemann_right": 1.0}[method]
        alphas = (np.arange(steps) + offset) / steps
        weights = np.full(steps, 1.0 / steps)
    else:
        raise ValueError(f"unknown quadrature {method!r}; choose from {QUADRATURE_METHODS}")
    return torch.as_tensor(alphas, dtype=torch.float32), torch.as_tensor(weights, dtype=torch.float32)


def _input_jacobian(fn, points: torch.Tensor) -> torch.Tensor:
    """``d fn_j / d x_i`` at every row, ``[P, n, d]``: one forward and one backward vectorised over
    the ``n`` outputs (``is_grads_batched``). Rows are independent, so the gradient of output
    ``j`` summed over rows is every row's own gradient. Measured 6x faster than
    ``vmap(jacrev(fn))`` on the Pusher preset, which also held about 2 MB per point."""
    with torch.enable_grad():
        points = points.detach().requires_grad_(True)
        out = fn(points)
        n = out.shape[-1]
        basis = torch.eye(n, dtype=out.dtype, device=out.device)[:, None, :].expand(n, *out.shape)
        (grads,) = torch.autograd.grad(out, points, grad_outputs=basis, is_grads_batched=True)
    return grads.transpose(0, 1)


def integrated_gradients(
    fn: Callable[[torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    baseline: torch.Tensor | None = None,
    *,
    steps: int = 32,
    method: str = "gausslegendre",
    chunk_size: int = 4096,
) -> torch.Tensor:
    """Integrated Gradients of every output of ``fn`` w.r.t. every input, all outputs at once.

    ``IG[b, i, j] = (x_i - x'_i) * integral_0^1 d fn_j(x' + a (x - x')) / d x_i da``, indexed
    ``[sample, input, output]`` like the masks. One backward pass vectorised over the outputs
    (``is_grads_batched``) per chunk of path points replaces ``n`` separate backward passes.
    Completeness: ``IG[b].sum(0)`` approximates
    ``fn(x_b) - fn(x')``.

    Args:
        fn: maps a batch ``[B, d]`` to ``[B, n]`` and treats rows independently.
        x: inputs ``[B, d]``.
        baseline: the null input ``x'`` ``[d]`` (zeros by default).

    Keyword Args:
        steps: number of quadrature nodes on the path.
        method: quadrature rule, see :func:`quadrature`.
        chunk_size: path points per forward/backward pass (bounds memory).

    Example:
        >>> w = torch.tensor([[1.0, 0.0], [2.0, 3.0]])  # f(x) = x @ w: input 0 feeds both outputs
        >>> integrated_gradients(lambda x: x @ w, torch.ones(1, 2))[0].round(decimals=4)
        tensor([[1., 0.],
                [2., 3.]])
    """
    if x.dim() != 2:
        raise ValueError(f"x must be [batch, features], got shape {list(x.shape)}")
    check_finite("x", x)
    baseline = torch.zeros_like(x[0]) if baseline is None else baseline.to(x)
    if baseline.shape != x.shape[1:]:
        raise ValueError(f"baseline must have shape {list(x.shape[1:])}, got {list(baseline.shape)}")
    alphas, weights = (t.to(x) for t in quadrature(steps, method))
    diff = x - baseline
    points = (baseline + alphas[:, None, None] * diff).reshape(-1, x.shape[1])  # [steps * B, d]
    grads = torch.cat([_input_jacobian(fn, chunk) for chunk in points.split(chunk_size)])
    grads = grads.reshape(steps, x.shape[0], -1, x.shape[1])  # [steps, B, n, d]
    avg = torch.einsum("s,sbnd->bdn", weights, grads)
    return diff.unsqueeze(-1) * avg


def edge_probabilities(attributions: torch.Tensor, *, rho_min: float = 0.02, smoothing: str = "cbrt") -> torch.Tensor:
    """The paper's map from aggregated attributions ``[n + p, n]`` to edge probabilities.

    ``p_ij = clip(s(|A_ij|) / max_i s(|A_:j|), rho_min, 1 - rho_min)``: the maximum is over the
    candidate parents ``i`` of each output ``j`` (the paper writes ``max_j``; this per-output
    reading is the one that makes each column's strongest parent 1 - rho_min). An output with no
    attribution at all (a constant delta) has no evidence of any parent: its column is ``rho_min``.

    Args:
        attributions: non-negative aggregated attributions, ``[input, output]``.

    Keyword Args:
        rho_min: the clip bound, in (0, 0.5).
        smoothing: ``"cbrt"`` (the paper's cube root) or ``"none"``.

    Example:
        >>> edge_probabilities(torch.tensor([[8.0, 0.0], [1.0, 0.0]]))
        tensor([[0.9800, 0.0200],
                [0.5000, 0.0200]])
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    if attributions.dim() != 2:
        raise ValueError(f"attributions must be [inputs, outputs], got shape {list(attributions.shape)}")
    if not torch.isfinite(attributions).all():
        raise ValueError("attributions contain NaN or inf")
    a = attributions.abs()
    if smoothing == "cbrt":
        a = a.pow(1.0 / 3.0)
    elif smoothing != "none":
        raise ValueError(f"unknown smoothing {smoothing!r}; choose 'cbrt' or 'none'")
    top = a.amax(0, keepdim=True)
    ratio = torch.where(top > 0, a / top.clamp_min(torch.finfo(a.dtype).tiny), torch.zeros_like(a))
    return ratio.clamp(rho_min, 1.0 - rho_min)


def detection_probabilities(
    attributions: torch.Tensor, noise: torch.Tensor, *, threshold: float = 1.0, sharpness: float = 2.0,
    rho_min: float = 0.02,
) -> torch.Tensor:
    """Edge probabilities that say whether an edge exists: its attribution against the fit's noise.

    ``p_ij = clip(sigmoid(sharpness * log(r_ij / threshold)), rho_min, 1 - rho_min)`` with
    ``r_ij = |A_ij| / noise_j``: an input's mean attribution to output ``j`` over the noise level of
    that output (the contribution model's own predictive standard deviation, in the same
    normalised units). A fitted model's dependence on a non-parent is part of its error, so it
    stays below the error's scale; a parent whose effect is several times the model's noise is
    there, however much stronger the output's other parents are. Nothing is divided by the
    column's strongest parent, so every parent that clears the noise gets ``1 - rho_min``.

    Args:
        attributions: non-negative aggregated attributions, ``[input, output]``.
        noise: the noise level of each output, ``[output]`` (positive).

    Keyword Args:
        threshold: the ratio ``r`` at which ``p = 0.5``.
        sharpness: slope of the sigmoid in ``log r``; 2 puts ``p = 0.98`` at ``r = 7 threshold``
            and ``p = 0.02`` at ``r = threshold / 7``.
        rho_min: the clip bound, in (0, 0.5).

    Example:
        >>> a = torch.tensor([[8.0, 0.001], [0.5, 0.002]])  # input 1 -> output 0 is 16x weaker, but real
        >>> detection_probabilities(a, torch.tensor([0.05, 0.01]))
        tensor([[0.9800, 0.0200],
                [0.9800, 0.0385]])
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    if attributions.dim() != 2 or noise.shape != attributions.shape[1:]:
        raise ValueError(f"attributions must be [inputs, outputs] and noise [outputs], got shapes "
                         f"{list(attributions.shape)} and {list(noise.shape)}")
    if not (torch.isfinite(attributions).all() and torch.isfinite(noise).all()) or not bool((noise > 0).all()):
        raise ValueError("attributions must be finite and the noise levels finite and positive")
    if threshold <= 0 or sharpness <= 0:
        raise ValueError(f"threshold and sharpness must be positive, got {threshold} and {sharpness}")
    ratio = attributions.abs() / (threshold * noise)
    logit = sharpness * ratio.clamp_min(torch.finfo(ratio.dtype).tiny).log()
    return torch.sigmoid(logit).clamp(rho_min, 1.0 - rho_min)


def _observations_and_actions(data) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, action)`` of a TensorDict or replay buffer of transitions."""
    if isinstance(data, torch.Tensor):
        raise TypeError(
            "estimate_causal_structure(model, obs, action): pass the actions too, or a TensorDict / replay buffer"
        )
    return transition_fields(data, ("observation", "action"))


def _noise_level(model, x: torch.Tensor) -> torch.Tensor:
    """The model's predictive std of each normalised output, ``[n]``, averaged over the rows of ``x``
    (and over side-by-side members)."""
    with torch.no_grad():
        ones = torch.ones(model.structure.probs.shape, dtype=x.dtype, device=x.device)
        logvar = model.normalized_forward(x, ones)[1]
    return logvar.mul(0.5).exp().reshape(-1, logvar.shape[-1]).mean(0)


def shadow_names(state_names, action_names, copies: int = 3) -> tuple[str, ...]:
    """Names of the shadow inputs :func:`with_shadow_inputs` appends: ``shadow<c>:<name>`` for copy
    ``c`` of every state and action variable, in input order.

        >>> shadow_names(["x"], ["u"], copies=2)
        ('shadow0:x', 'shadow0:u', 'shadow1:x', 'shadow1:u')
    """
    check_number("copies", copies, low=1, integer=True)
    return tuple(f"shadow{c}:{name}" for c in range(copies) for name in (*state_names, *action_names))


def _shadows(obs: torch.Tensor, action: torch.Tensor, copies: int, generator, observation_index=None) -> torch.Tensor:
    """``copies`` blocks of every state and action column (the states: ``obs[..., observation_index]``,
    default all of ``obs``), each block the rows of one permutation: ``[N, copies * (n + p)]``."""
    if observation_index is not None:
        obs = obs[..., torch.as_tensor(observation_index, device=obs.device).long()]
    x = torch.cat([obs, action], -1)
    return torch.cat([x[torch.randperm(x.shape[0], generator=generator).to(x.device)] for _ in range(copies)], -1)


def with_shadow_inputs(data, *, copies: int = 3, generator: torch.Generator | None = None,
                       observation_index=None):
    """The transitions with shadow inputs appended to ``action``, for a contribution model that
    ``estimate_causal_structure(..., estimator="shadow")`` reads (Boruta's shadow features).

    A shadow copy is the state and action row of another transition: each copy permutes the
    transitions once, so its columns have the inputs' joint distribution (their correlations
    included) but no relation to the real inputs or the targets. Whatever a fitted model
    attributes to a shadow is the fit's own spurious dependence on an input that cannot matter,
    per output and in this data's units, collinear inputs' cancelling weights included (a
    column permuted on its own has no partner to cancel with). Build ``f^C`` over
    ``action_names=(*actions, *shadow_names(states, actions, copies))`` and fit it on the
    returned transitions; the observations, the next observations and every other entry are the
    given ones.

    Args:
        data: transitions, a TensorDict or torchrl replay buffer with ``observation``, ``action``
            and ``("next", "observation")``.

    Keyword Args:
        copies: shadow copies of each variable (the estimator's threshold was chosen with 3).
        generator: RNG of the permutations.
        observation_index: the observation entries that are state variables (a
            :class:`~torchrl_cady.world_models.PartialStateModel`'s ``modelled_index``); default
            every entry. Only those, and the actions, get shadows.

    Returns:
        A flat ``[N]`` TensorDict: ``observation``, ``action`` ``[N, p + copies * (n + p)]`` and
        ``("next", "observation")``.

    Example:
        >>> from tensordict import TensorDict
        >>> obs, act = torch.arange(8.0).reshape(4, 2), torch.ones(4, 1)
        >>> data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs}, [4])
        >>> shadowed = with_shadow_inputs(data, copies=2, generator=torch.Generator().manual_seed(0))
        >>> shadowed["action"].shape  # u, then two shadows of each of x, v, u
        torch.Size([4, 7])
        >>> sorted(shadowed["action"][:, 1].tolist()) == obs[:, 0].tolist()  # x's values, reordered
        True
        >>> rows = torch.cat([obs, act], -1).tolist()  # and each shadow row is one transition's (x, v, u)
        >>> all(row in rows for row in shadowed["action"][:, 1:4].tolist())
        True
    """
    from tensordict import TensorDict

    check_number("copies", copies, low=1, integer=True)
    obs, action, next_obs = transition_fields(data, ("observation", "action", ("next", "observation")))
    if not (obs.shape[0] == action.shape[0] == next_obs.shape[0]):
        raise ValueError(f"observation, action and next observation disagree on the number of transitions: "
                         f"{obs.shape[0]}, {action.shape[0]}, {next_obs.shape[0]}")
    action = action.to(obs.dtype)
    shadowed = torch.cat([action, _shadows(obs, action, copies, generator, observation_index)], -1)
    return TensorDict({"observation": obs, "action": shadowed, ("next", "observation"): next_obs}, [obs.shape[0]])


def _shadow_split(structure) -> tuple[tuple[str, ...], int]:
    """``(real action names, copies)`` of an f^C built over :func:`with_shadow_inputs` transitions."""
    states, actions = tuple(structure.state_names), tuple(structure.action_names)
    for p in range(len(actions)):
        copies, rest = divmod(len(actions) - p, len(states) + p)
        if copies >= 1 and rest == 0 and actions[p:] == shadow_names(states, actions[:p], copies):
            return actions[:p], copies
    raise ValueError(
        "estimator='shadow' needs a contribution model fitted with shadow inputs: build it with "
        "action_names=(*actions, *shadow_names(states, actions, copies)) and fit it on "
        f"with_shadow_inputs(data); this one's action names are {list(actions)}")


def shadow_copies(structure) -> int:
    """How many shadow copies of each variable a structure's inputs hold (its trailing action
    names, :func:`shadow_names`); a ``ValueError`` that says how to build one for a structure
    without shadows."""
    return _shadow_split(structure)[1]


def attributions_and_null(contribution_model, obs, action=None, *, estimator: str = "paper", steps: int = 32,
                          method: str = "gausslegendre", max_samples: int | None = None,
                          generator: torch.Generator | None = None):
    """What :func:`estimate_causal_structure` maps to p, before the map: ``(A, null, action_names)``.

    ``A[i, j]`` is the mean ``|IG|`` of input ``i`` to output ``j`` over the (subsampled)
    transitions, for the real inputs only; ``null[j]`` is the scale an estimator compares it with:
    ``None`` for ``"paper"`` (it divides by the column's strongest parent itself), f^C's predictive
    std of output ``j`` for ``"noise_floor"``, the strongest shadow's attribution to output ``j``
    for ``"shadow"``. ``A / null`` is the ratio ``r`` the "does it exist" estimators threshold,
    which benchmarks record to choose thresholds with. Arguments as for
    :func:`estimate_causal_structure`.
    """
    if max_samples is not None:
        check_number("max_samples", max_samples, low=1, integer=True)
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose from {ESTIMATORS}")
    if action is None:
        obs, action = _observations_and_actions(obs)
    # The input policy of torchrl_cady.checks: cast, and every row checked (not only
    # the subsample attributed below, or a NaN row would pass or fail by the luck of the draw).
    dtype = getattr(contribution_model, "dtype", torch.float32)
    obs, action = as_dtype("observation", obs, dtype), as_dtype("action", action, dtype)
    if obs.shape[0] == 0 or action.shape[0] == 0:
        raise ValueError(f"no transitions to attribute: observation {list(obs.shape)}, action {list(action.shape)}")
    check_finite("observation", obs)
    check_finite("action", action)
    structure = contribution_model.structure
    if not bool((structure.probs == 1).all()):
        raise ValueError("the contribution model must be fully wired: build it with CausalStructure.full(...)")
    action_names = structure.action_names
    if estimator == "shadow":
        action_names, copies = _shadow_split(structure)
        if action.shape[-1] == len(action_names):  # the real actions: draw the shadows afresh
            index = getattr(contribution_model, "modelled_index", None)  # a PartialStateModel's states
            action = torch.cat([action, _shadows(obs, action, copies, generator, index)], -1)
        elif action.shape[-1] != len(structure.action_names):
            raise ValueError(f"action has {action.shape[-1]} columns; the shadow model takes {len(action_names)} "
                             f"(the real actions) or {len(structure.action_names)} (with_shadow_inputs' data)")
    x = contribution_model.inputs(obs, action).detach()
    if max_samples is not None and x.shape[0] > max_samples:
        x = x[torch.randperm(x.shape[0], generator=generator)[:max_samples].to(x.device)]
    was_training = contribution_model.training
    contribution_model.eval()
    try:
        attributions = integrated_gradients(contribution_model.attributed_mean, x, steps=steps, method=method)
        attributions = attributions.abs().mean(0).detach()
        null = None
        if estimator == "noise_floor":
            null = _noise_level(contribution_model, x)
        elif estimator == "shadow":
            real = len(structure.state_names) + len(action_names)
            null = attributions[real:].amax(0).clamp_min(torch.finfo(attributions.dtype).tiny)
            attributions = attributions[:real]
    finally:
        contribution_model.train(was_training)
    return attributions, null, action_names


def estimate_causal_structure(
    contribution_model,
    obs,
    action: torch.Tensor | None = None,
    *,
    steps: int = 32,
    method: str = "gausslegendre",
    rho_min: float = 0.02,
    smoothing: str = "cbrt",
    max_samples: int | None = 2000,
    generator: torch.Generator | None = None,
    estimator: str = "paper",
) -> CausalStructure:
    """Edge probabilities ``p^D`` from Integrated Gradients of a fitted contribution model ``f^C``.

    The second phase of the paper's procedure (the first is fitting ``f^C``, a
    :class:`~torchrl_cady.world_models.CADYWorldModel` with a ``CausalStructure.full`` structure,
    with :func:`~torchrl_cady.world_models.fit_world_model`). Attributions are of ``f^C``'s
    predicted mean (not its variance) in normalised input space with the null input 0, under an
    explicit all-ones mask: the model's ``attributed_mean``. The mean ``|IG|`` over samples
    (signed values would cancel) goes through :func:`edge_probabilities`. For an ``f^C`` with
    several members (``CADYWorldModel(..., members=K)``) the attributed function is the members'
    mean prediction: by linearity its IG is the mean of the members' signed IGs, so attributions
    that only one fit's SGD noise put on a non-edge tend to cancel, while the true edges, on which
    all agree, remain.

    What ``p`` means depends on ``estimator``, the map from the mean ``|IG|`` ``A`` to ``p``:

    - ``"paper"`` (the paper's Eq. 5, :func:`edge_probabilities`; the default): how strong an
      edge is *relative to the output's strongest parent*, ``cbrt(A_ij) / max_i cbrt(A_ij)``
      clipped to ``[rho_min, 1 - rho_min]``. The strongest parent of every output gets
      ``1 - rho_min``; a real parent 10x weaker than it gets about 0.46, so a mask drawn from
      ``p`` drops it about half the time, and one 1000x weaker still about 0.1. The default
      because it keeps weak parents in f^D: on Pusher, whose joints move the fingertip with
      strengths that change with the arm's pose, CADY with it plans as well as the fully wired
      model (3 seeds, docs/recipes.md), where ``"noise_floor"`` plans no better than zero torques.
    - ``"noise_floor"`` (:func:`detection_probabilities`): whether the edge *exists*, judged
      against the fit's noise: ``r_ij = A_ij / sigma_j``, with ``sigma_j`` the contribution
      model's own predictive standard deviation of output ``j`` averaged over the attributed
      samples (a fit's dependence on a non-parent is part of its error, so stays below that
      scale), and ``p = clip(r^2 / (1 + r^2), rho_min, 1 - rho_min)``: ``p = 0.5`` where the
      attribution equals the noise, ``1 - rho_min`` from 7x the noise up, ``rho_min`` below a
      seventh of it, whatever the other parents' strength. Use it to *read* the structure: on the
      systems with a known graph its p is calibrated where the paper's is not
      (docs/structure_quality.md), and in the Cartpole recipe (5 seeds) it keeps gravity's edge
      ``theta -> d theta_dot``, which the paper's map puts at about 0.55, so runs fall less after
      first reaching 200 (docs/cartpole_ablation.md). But an edge weaker than a noisy fit's error
      gets ``rho_min``: on Pusher most joint outputs keep 2-3 parents (the fingertip 3-6), f^D cannot
      model the arm, and CADY plans no better than zero torques (docs/recipes.md).
    - ``"shadow"``: whether the edge *exists*, judged against inputs known to be irrelevant.
      ``f^C`` must have been fitted on :func:`with_shadow_inputs` transitions (``copies`` times
      the state and action rows of other transitions, appended to the actions; names from
      :func:`shadow_names`). ``r_ij = A_ij / max_s A_sj``, the input's attribution over the
      largest any shadow ``s`` gets for the same output (the fit's spurious dependence on an
      input it could only overfit, measured in the same fit), and
      ``p = clip(sigmoid(3 log(r / 3)), rho_min, 1 - rho_min)``: 0.5 at 3x the strongest
      shadow, 0.9 from 6.2x, 0.1 below 1.4x. Unlike ``"noise_floor"`` it does not rest on the
      predicted variance, which sits at its floor on an accurate fit. Each shadow copy is whole
      rows of other transitions, as collinear as the real inputs, so a fit's cancelling weights
      on a collinear pair (x_dot and theta_dot on Cartpole's random-action data, correlation
      about -0.9) fall on the shadows' pair too: Cartpole's non-edges average 0.045 over 12
      seeds, against 0.089 with columns permuted one by one (docs/structure_quality.md). An edge
      no stronger than the fit's spurious dependences stays under 0.5: Cartpole's
      ``theta -> d x_dot``, 1% of the force's effect on the same output, gets 0.08-0.66. Pass
      the real transitions (fresh shadows are drawn with ``generator``) or
      ``with_shadow_inputs``' own; ``p`` is over the real variables.

    Args:
        contribution_model: the fitted, fully wired ``f^C``.
        obs: the transitions' observations ``[N, n]``, or the transitions themselves: a
            TensorDict or a torchrl replay buffer with ``observation`` and ``action`` (what
            :func:`~torchrl_cady.world_models.fit_world_model` takes).
        action: the actions ``[N, p]`` when ``obs`` is a tensor.

    Keyword Args:
        steps, method: IG quadrature (defaults: 32-node Gauss-Legendre, exact for polynomials of
            degree 63 along the path).
        rho_min: the clip bound of ``p``, every estimator.
        smoothing: the paper's ``s`` (``"paper"`` only), see :func:`edge_probabilities`.
        max_samples: a random subset of at most this many transitions is attributed.
        generator: RNG of that subset (and of ``"shadow"``'s fresh shadows).
        estimator: ``"paper"``, ``"noise_floor"`` or ``"shadow"`` (:data:`ESTIMATORS`), see above.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cady.world_models import CADYWorldModel, fit_world_model
        >>> g = torch.Generator().manual_seed(0)
        >>> obs, act = torch.rand(600, 2, generator=g) * 2 - 1, torch.rand(600, 1, generator=g) * 2 - 1
        >>> delta = torch.stack([0.1 * obs[:, 1] + 0.01 * act[:, 0], 0.1 * act[:, 0]], -1)  # u -> x is weak
        >>> data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + delta}, [600])
        >>> names = dict(state_names=["x", "v"], action_names=["u"])
        >>> _ = torch.manual_seed(0)
        >>> f_c = CADYWorldModel(**names, structure=CausalStructure.full(**names), hidden_sizes=(16, 16))
        >>> _ = fit_world_model(f_c, data, epochs=16, batch_size=32, progress=False, generator=g)
        >>> ig = dict(max_samples=200, steps=8)  # a small, quick estimate
        >>> p = estimate_causal_structure(f_c, data, estimator="noise_floor", **ig).probs  # exists?
        >>> (p > 0.5).int()  # rows x, v, u; columns x', v': exactly the true graph
        tensor([[0, 0],
                [1, 0],
                [1, 1]], dtype=torch.int32)
        >>> bool(p[2, 0] > 0.85)  # u -> x, 10x weaker than v -> x, is there (0.90 here)
        True
        >>> estimate_causal_structure(f_c, data, **ig).probs[2, 0] < 0.9  # the paper's map: weaker than v, so lower
        tensor(True)

    Returns:
        A :class:`CausalStructure` with ``f^C``'s variable names.
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    attributions, null, action_names = attributions_and_null(
        contribution_model, obs, action, estimator=estimator, steps=steps, method=method,
        max_samples=max_samples, generator=generator)
    if estimator == "paper":
        probs = edge_probabilities(attributions, rho_min=rho_min, smoothing=smoothing)
    elif estimator == "noise_floor":
        probs = detection_probabilities(attributions, null, rho_min=rho_min)
    else:
        probs = detection_probabilities(attributions, null, threshold=SHADOW_THRESHOLD,
                                        sharpness=SHADOW_SHARPNESS, rho_min=rho_min)
    structure = contribution_model.structure
    return CausalStructure(probs.detach(), state_names=structure.state_names, action_names=action_names)
