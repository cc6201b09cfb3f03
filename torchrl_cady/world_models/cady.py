"""CADY: the causally-informed encoder-multidecoder Gaussian dynamics model."""
from __future__ import annotations

import contextlib
import copy
import math
from typing import Sequence

import torch
from torch import nn

from ..causal.structure import MASK_MODES, CausalStructure, _as_names, _random_bytes
from ..checks import check_sizes
from .base import GaussianWorldModel
from .common import ACTIVATIONS, Choice, check_number, soft_clamp_logvar
from .rollout import check_propagation, check_rollout_shapes

__all__ = ["CADYWorldModel", "CADY_PRESETS", "CADY_MASK_MODES", "MEMBER_PROPAGATIONS", "default_hidden_sizes"]

#: :class:`CADYWorldModel`'s mask modes: the structure's :data:`~torchrl_cady.causal.MASK_MODES`
#: and ``"dropout"``, which draws as ``"sample"`` while the model is in training mode (fitting) and
#: uses the fixed ``"most_likely"`` graph otherwise (prediction, attribution, planning).
CADY_MASK_MODES = (*MASK_MODES, "dropout")

#: How side-by-side members (``members > 1``) make one prediction: ``"moment"`` (their mixture's
#: moment-matched Gaussian, for every row) or ``"tsinf"`` (row ``i`` of a batch is predicted by
#: member ``i % members`` alone, PETS's TS-infinity: a planner's particle ``k`` keeps member
#: ``k % members`` over the whole rollout when ``particles`` is a multiple of ``members``).
MEMBER_PROPAGATIONS = ("moment", "tsinf")

#: Architectures of the paper's experiments. Dimensions and names come from the env, not from here.
CADY_PRESETS: dict[str, dict] = {
    # 30 (encoder 5x5 + 5) + 4 decoders x 50 (5-3-3-3-2) = 230 trainable parameters.
    "cartpole": {"hidden_sizes": (3, 3, 3)},
    # The paper's decoder width for Pusher; its 23,756 count fits no variant of the architecture.
    "pusher": {"hidden_sizes": (13, 13, 13)},
    # Position dropped from the inputs for translation invariance: 12 + 3 x (80 + 420 + 42) = 1,638.
    "diff_drive": {"hidden_sizes": (20, 20), "encoder_inputs": ("theta", "v", "omega")},
}


def default_hidden_sizes(n_inputs: int, n_outputs: int) -> tuple[int, int]:
    """Decoder widths of a :class:`CADYWorldModel` built without ``hidden_sizes`` (nor a preset).

    Two hidden layers of ``2 * (n_inputs + n_outputs)``, rounded up to a multiple of 8 and kept
    within [16, 256]: a decoder reads up to ``n_inputs`` latents and the system has ``n_outputs``
    of them to get right, so its capacity grows with both. The paper's Cartpole width (3, 3, 3)
    fits f^C and f^D alike only on Cartpole's near-linear dynamics; docs/structure_quality.md
    has the measurement behind this rule.

    Example:
        >>> default_hidden_sizes(5, 4), default_hidden_sizes(15, 12), default_hidden_sizes(200, 100)
        ((24, 24), (56, 56), (256, 256))
    """
    width = 2 * (int(n_inputs) + int(n_outputs))
    width = min(256, max(16, -(-width // 8) * 8))
    return (width, width)


class CADYWorldModel(GaussianWorldModel):
    """``f^D(x) = decoders(encoder(x) * M)``: ``M = p`` (soft gates) by default, or the paper's fresh
    mask ``M ~ Bernoulli(p)`` at every call with ``mask_mode="sample"``.

    The encoder maps the ``d`` encoder inputs (all ``n + p`` by default) to a latent of the same
    size, latent ``i`` standing for input ``i``. Output ``j`` reads the latent through column
    ``j`` of the mask, ``z * M[:, j]``, and its own decoder, which outputs the mean and the bounded
    log-variance of the normalised delta of state ``j``. The ``n`` decoders have stacked weights
    and run as one batched matrix product per layer.

    Where a masked edge has *zero* effect:

    - ``encoder="per_feature"`` (latent ``i`` depends on input ``i`` only): ``M[i, j] = 0``
      removes every influence of input ``i`` on output ``j``; the Jacobian entry is exactly 0.
    - ``encoder="dense"`` (the paper's ``Linear(n + p, n + p)``, the default): the mask removes a
      latent channel, but the other channels still mix input ``i`` in, so masking alone does not
      guarantee zero effect. The learned structure shapes what each decoder may rely on.

    Why ``"dense"`` stays the default, presets or not (docs/structure_quality.md, section 0):
    ``"per_feature"`` closes f^D's accuracy gap (f^D with the true graph within 1.05x of f^C on the
    synthetic systems, where dense misses it by up to 225x), but a fully wired f^C with it can
    fail to fit some outputs (seen with the per-input scales of several inputs driven to about
    0 in the fit), and the structure estimated from it regresses (product12: AUROC below 0.98 on
    three seeds of four, down to 0.81, against 0.979-1.0 dense). A class default would set both
    f^C and f^D.

    Args:
        state_names: names of the ``n`` state variables, or ``n``.
        action_names: names of the ``p`` action variables, or ``p``.

    Keyword Args:
        structure: the :class:`~torchrl_cady.causal.CausalStructure` masks are drawn from; default all edges at 0.5
            (the paper's initial structure). Use ``CausalStructure.full`` for the contribution
            model ``f^C``.
        hidden_sizes: decoder hidden widths (the paper: three layers of 3 / 13 / 20, see
            :data:`CADY_PRESETS`); by default :func:`default_hidden_sizes` of the encoder's inputs
            and the outputs, which grows with the system.
        activation: ``"silu"`` by default (the paper names none; SiLU is PETS's choice in
            mbrl-lib); also ``relu``, ``tanh``, ``leaky_relu``, ``elu``.
        encoder: ``"dense"`` or ``"per_feature"``, see above.
        encoder_inputs: names (or indices) of the inputs the encoder reads; all by default. The
            model still predicts every state variable.
        min_logvar, max_logvar: fixed bounds of the normalised log-variance (PETS: -10, 0.5),
            stored as buffers, so they are not trainable parameters.
        mask_mode: how the model draws its own masks when none is given, one of
            :data:`CADY_MASK_MODES`: ``"expected"`` (the default: ``p`` itself as soft gates,
            ``encoder(x) * p``, nothing drawn), ``"sample"`` (the paper: a fresh
            ``M ~ Bernoulli(p)`` per row and call, in fitting, :meth:`predict` and
            :meth:`rollout` alike), ``"most_likely"`` (the fixed graph ``p > 0.5``: the paper's
            fixed-graph ablation),
            ``"full"`` (every edge) or ``"dropout"`` (``"sample"`` in training mode, as
            :func:`~torchrl_cady.world_models.fit_world_model` sets it, ``"most_likely"`` in
            eval mode, which the fit leaves the model in: the decoders learn under sampled
            structures and planning uses the single most likely one). Read by fitting and by
            every planner, since both call the model; settable later (``model.mask_mode = "sample"``).
            Why ``"expected"`` is the default (docs/concepts.md, "Which mask mode"): measured
            against ``"sample"`` with the same estimate, it learned Cartpole steadier and as fast,
            planned Pusher as well, InvertedPendulum's ``steady`` objective far better (the
            paper's map leaves most parents of a dense graph below 0.5, so sampled masks drop
            them in most steps), was as robust to frozen sensors and observation noise, and
            plans about 30% faster (nothing to draw).
        mask_key: the TensorDict key of an explicit mask ``[..., n + p, n]``; when present it is
            used instead of the mask mode's (how :class:`~torchrl_cady.causal.CausalMaskSampler` plugs in).
        members: independently initialised copies of the whole model (encoder and decoders)
            held side by side and trained together, one batched product per layer for all of
            them; default 1, the paper's single model. With ``members > 1``,
            :meth:`normalized_forward` returns ``[..., members, n]`` (every member sees the same
            mask), the loss averages the members' losses, and :meth:`predict` combines them as
            ``member_propagation`` says. :func:`~torchrl_cady.causal.estimate_causal_structure`
            attributes the members' mean prediction, which averages out the attributions any one
            fit picks up from its SGD noise.
        member_propagation: how :meth:`predict` and :meth:`rollout` combine the members, one of
            :data:`MEMBER_PROPAGATIONS`: ``"moment"`` (the default: the mixture's moment-matched
            Gaussian for every row) or ``"tsinf"`` (row ``i`` by member ``i % members`` alone;
            with a planner's ``particles`` a multiple of ``members`` each particle keeps its
            member, so the particles' returns are the members' and a planner's
            ``particle_reduction="max"`` plans on the most optimistic member). Settable later;
            not a weight setting, so it is not saved with them. Ignored with one member.
        **kwargs: keys and the normaliser's ``std_floor``, see :class:`GaussianWorldModel`.

    Example:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> model = CADYWorldModel.from_preset("cartpole", ["x", "x_dot", "theta", "theta_dot"], ["force"])
        >>> model.num_parameters()
        230
        >>> next_obs, loc, scale = model.predict(torch.zeros(8, 4), torch.zeros(8, 1))
        >>> next_obs.shape, bool((scale > 0).all())
        (torch.Size([8, 4]), True)
    """

    mask_mode = Choice(CADY_MASK_MODES, "How masks are drawn when none is given (see the class docstring).")
    member_propagation = Choice(MEMBER_PROPAGATIONS,
                                "How side-by-side members make one prediction (see the class docstring).")

    def __init__(
        self,
        state_names: Sequence[str] | int,
        action_names: Sequence[str] | int,
        *,
        structure: CausalStructure | None = None,
        hidden_sizes: Sequence[int] | None = None,
        activation: str = "silu",
        encoder: str = "dense",
        encoder_inputs: Sequence[str | int] | None = None,
        min_logvar: float = -10.0,
        max_logvar: float = 0.5,
        mask_mode: str = "expected",
        mask_key="causal_mask",
        members: int = 1,
        member_propagation: str = "moment",
        **kwargs,
    ) -> None:
        state_names, action_names = _as_names(state_names, "s"), _as_names(action_names, "a")
        super().__init__(len(state_names), len(action_names), mask_key=mask_key, **kwargs)
        if structure is None:
            structure = CausalStructure.uniform(state_names=state_names, action_names=action_names)
        if (structure.state_names, structure.action_names) != (state_names, action_names):
            raise ValueError(
                f"structure variables {structure.input_names} do not match the model's {state_names + action_names}"
            )
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}")
        if encoder not in ("dense", "per_feature"):
            raise ValueError(f"encoder must be 'dense' or 'per_feature', got {encoder!r}")
        if hidden_sizes is None:
            n_encoded = len(state_names) + len(action_names) if encoder_inputs is None else len(encoder_inputs)
            hidden_sizes = default_hidden_sizes(n_encoded, len(state_names))
        hidden_sizes = check_sizes("hidden_sizes", hidden_sizes)
        if isinstance(members, bool) or int(members) != members or members < 1:
            raise ValueError(f"members must be a positive integer, got {members!r}")
        min_logvar, max_logvar = float(check_number("min_logvar", min_logvar)), float(check_number("max_logvar", max_logvar))
        if not min_logvar < max_logvar:
            raise ValueError(f"min_logvar ({min_logvar}) must be below max_logvar ({max_logvar})")
        self.structure = structure
        self.mask_mode = mask_mode
        self.member_propagation = member_propagation
        self.encoder_kind, self.activation_name, self.members = encoder, activation, int(members)
        self.hidden_sizes, self.logvar_bounds = hidden_sizes, (min_logvar, max_logvar)
        names = state_names + action_names
        self.register_buffer("encoder_index", torch.as_tensor(self._resolve(encoder_inputs, names), dtype=torch.long))
        d, n = self.encoder_index.numel(), self.state_dim
        k = self.members  # member m owns latents [m * d, (m + 1) * d) and decoders [m * n, (m + 1) * n)
        if encoder == "dense":
            self.encoder = nn.Linear(d, k * d)
        else:
            self.encoder_weight = nn.Parameter(torch.empty(k * d).uniform_(-1.0, 1.0))
            self.encoder_bias = nn.Parameter(torch.zeros(k * d))
        sizes = [d, *hidden_sizes, 2]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per decoder
            self.weights.append(nn.Parameter(torch.empty(k * n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(k * n, fan_out).uniform_(-bound, bound)))
        self.act = ACTIVATIONS[activation]()
        self.register_buffer("min_logvar", torch.full((n,), float(min_logvar)))
        self.register_buffer("max_logvar", torch.full((n,), float(max_logvar)))

    @staticmethod
    def _resolve(selection, names: tuple[str, ...]) -> list[int]:
        if selection is None:
            return list(range(len(names)))
        index = []
        for item in selection:
            if isinstance(item, str):
                if item not in names:
                    raise ValueError(f"encoder input {item!r} is not one of the variables {names}")
                index.append(names.index(item))
            elif not 0 <= int(item) < len(names):
                raise ValueError(f"encoder input index {item} out of range for {len(names)} inputs")
            else:
                index.append(int(item))
        if not index or len(set(index)) != len(index):
            raise ValueError(f"encoder inputs must be a non-empty selection without repeats, got {selection}")
        return sorted(index)

    @classmethod
    def from_preset(cls, preset: str, state_names, action_names, **overrides) -> "CADYWorldModel":
        """A model with one of the paper's architectures (:data:`CADY_PRESETS`); keyword overrides win."""
        if preset not in CADY_PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {sorted(CADY_PRESETS)}")
        return cls(state_names, action_names, **{**CADY_PRESETS[preset], **overrides})

    @property
    def drawn_mode(self) -> str:
        """The structure's mask mode that :attr:`mask_mode` draws now (``"dropout"`` resolved by
        :attr:`training`)."""
        if self.mask_mode == "dropout":
            return "sample" if self.training else "most_likely"
        return self.mask_mode

    def own_masks(self, batch_shape, dtype: torch.dtype, layout: str = "mask") -> torch.Tensor:
        """The masks of :attr:`mask_mode` for ``batch_shape`` rows: ``[*batch_shape, n + p, n]`` drawn
        for ``"sample"`` (in the memory ``layout`` of :meth:`~torchrl_cady.causal.CausalStructure.sample`); one
        broadcastable ``[n + p, n]`` mask for the fixed modes."""
        return self.structure.masks(batch_shape, mode=self.drawn_mode, dtype=dtype, expand=False, layout=layout)

    def settings(self) -> dict:
        """Saved with the weights and compared on load (the variable names by the structure)."""
        names = self.structure.input_names
        return {"activation": self.activation_name, "encoder": self.encoder_kind,
                "encoder_inputs": [names[i] for i in self.encoder_index.tolist()],
                "hidden_sizes": list(self.hidden_sizes), "members": self.members,
                "min_logvar": self.logvar_bounds[0], "max_logvar": self.logvar_bounds[1], "mask_mode": self.mask_mode}

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.structure.state_names

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.structure.action_names

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The latent ``[..., members * d]`` of normalised inputs ``[..., n + p]``."""
        if self.encoder_index.numel() != x.shape[-1]:
            x = x.index_select(-1, self.encoder_index)
        if self.encoder_kind == "dense":
            return self.encoder(x)
        if self.members > 1:
            x = x.repeat(*([1] * (x.dim() - 1)), self.members)
        return x * self.encoder_weight + self.encoder_bias

    def normalized_forward(
        self, x: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance of the normalised delta; ``mask`` ``[..., n + p, n]`` or the mask mode's."""
        batch = x.shape[:-1]
        if mask is None:
            mask = self.own_masks(batch, x.dtype)
        elif mask.shape[-2:] != self.structure.probs.shape:
            raise ValueError(
                f"causal mask must end in [n_inputs, n_outputs] = {list(self.structure.probs.shape)}, "
                f"got {list(mask.shape)}"
            )
        if self.encoder_index.numel() != self.structure.n_inputs:  # a copy, so only when needed
            mask = mask.index_select(-2, self.encoder_index)
        z = self.encode(x)
        # One latent copy per output j, gated by column j of the mask: [..., n, d] (a bool mask
        # is promoted inside the product; per member [..., members * n, d]).
        gate = mask.transpose(-1, -2)
        if gate.is_floating_point() and gate.dtype != z.dtype:
            gate = gate.to(z.dtype)
        last = len(self.weights) - 1
        blocks = self._block_diagonal_decoders(math.prod(batch))
        if blocks is None:
            # Decoder-major [members * n, rows, d]: one batched product per layer with its bias
            # (baddbmm), and one transpose back at the end (a third of the kernels of a per-layer
            # einsum, forward and backward; the same numbers).
            if self.members == 1 and gate.dim() == 2:  # one mask for every row: gate it in place
                h = z.reshape(1, -1, z.shape[-1]) * gate.unsqueeze(1)
                lead = batch
            else:
                if self.members == 1:
                    h = z.unsqueeze(-2) * gate
                else:
                    h = (z.unflatten(-1, (self.members, -1)).unsqueeze(-2) * gate.unsqueeze(-3)).flatten(-3, -2)
                lead = h.shape[:-2]
                h = h.reshape(-1, *h.shape[-2:]).transpose(0, 1)
            for k, (w, b) in enumerate(zip(self.weights, self.biases)):
                h = torch.baddbmm(b.unsqueeze(1), h, w)
                if k < last:
                    h = self.act(h)
            h = h.transpose(0, 1).reshape(*lead, h.shape[0], 2)
        else:
            h = z.unsqueeze(-2) * gate
            h = h.reshape(-1, h.shape[-2] * h.shape[-1])
            for k, (w, b) in enumerate(blocks):
                h = torch.addmm(b, h, w)
                if k < last:
                    h = self.act(h)
            h = h.view(*batch, self.state_dim, 2)
        if self.members > 1:
            h = h.unflatten(-2, (self.members, self.state_dim))
        mean, raw = h.unbind(-1)
        return mean, soft_clamp_logvar(raw, self.min_logvar, self.max_logvar)

    def combine_members(self, mean: torch.Tensor, logvar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One Gaussian ``[..., n]`` from the members' ``[..., members, n]``, as :attr:`member_propagation`
        says: the moment-matched mixture, or (``"tsinf"``) member ``i % members`` for row ``i`` of the
        flattened batch."""
        if self.member_propagation == "moment":
            return super().combine_members(mean, logvar)
        batch, (members, n) = mean.shape[:-2], mean.shape[-2:]
        rows = math.prod(batch)
        pick = (torch.arange(rows, device=mean.device) % members).view(rows, 1, 1).expand(rows, 1, n)
        mean, logvar = (t.reshape(rows, members, n).gather(1, pick).view(*batch, n) for t in (mean, logvar))
        return mean, logvar

    def member(self, index: int) -> "CADYWorldModel":
        """Member ``index`` of side-by-side members as a model of its own (``members=1``): a copy with
        that member's encoder rows and decoders, the same structure probabilities, normalisers,
        bounds and mask mode. Its predictions are the member's own (what ``"tsinf"`` gives its rows).

        Example:
            >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
            <torch._C.Generator object at ...>
            >>> model = CADYWorldModel(3, 1, members=4, member_propagation="tsinf")
            >>> x = torch.randn(8, 4)
            >>> one = model.member(2)
            >>> one.members, torch.allclose(one.normalized_forward(x)[0], model.normalized_forward(x)[0][:, 2])
            (1, True)
        """
        if isinstance(index, bool) or int(index) != index or not 0 <= index < self.members:
            raise IndexError(f"member index must lie in [0, {self.members}), got {index!r}")
        d, n = self.encoder_index.numel(), self.state_dim
        latents, decoders = slice(index * d, (index + 1) * d), slice(index * n, (index + 1) * n)
        caches = {k: self.__dict__.pop(k) for k in ("_fused", "_blocks", "_apart") if k in self.__dict__}
        # normal tensors even when called under inference mode (a planner's): the member's own fused
        # step reads their version counters
        with torch.inference_mode(False), torch.no_grad():
            try:  # the caches are not copied: the member builds its own
                one = copy.deepcopy(self)
            finally:
                self.__dict__.update(caches)
            if self.encoder_kind == "dense":
                one.encoder.weight = nn.Parameter(self.encoder.weight[latents].clone())
                one.encoder.bias = nn.Parameter(self.encoder.bias[latents].clone())
                one.encoder.out_features = d
            else:
                one.encoder_weight = nn.Parameter(self.encoder_weight[latents].clone())
                one.encoder_bias = nn.Parameter(self.encoder_bias[latents].clone())
            for k in range(len(self.weights)):
                one.weights[k] = nn.Parameter(self.weights[k][decoders].clone())
                one.biases[k] = nn.Parameter(self.biases[k][decoders].clone())
        one.members = 1
        return one

    def _members_apart(self) -> "list[CADYWorldModel]":
        """:meth:`member` of every member, cached until a parameter or buffer changes (as the fused step)."""
        key = self._state_key()
        cached = self.__dict__.get("_apart")
        if cached is None or cached[0] != key:
            self.__dict__["_apart"] = cached = (key, [self.member(m) for m in range(self.members)])
        for one in cached[1]:  # settable attributes follow the model's
            one.mask_mode = self.mask_mode
            one.train(self.training)
        return cached[1]

    def attributed_mean(self, x: torch.Tensor) -> torch.Tensor:
        """What Integrated Gradients attributes: the normalised mean delta ``[B, n]`` from normalised
        inputs ``[B, n + p]`` with every edge present (side-by-side members: their mean)."""
        ones = torch.ones(self.structure.probs.shape, dtype=x.dtype, device=x.device)
        mean = self.normalized_forward(x, ones)[0]
        return mean.mean(-2) if self.members > 1 else mean

    def rollout(self, obs: torch.Tensor, actions: torch.Tensor, *, propagation: str = "sample") -> torch.Tensor:
        """Imagined states ``[H + 1, R, n]`` from ``obs`` ``[R, n]`` under ``actions`` ``[H, R, p]``.

        The horizon's masks are drawn in one call in the :attr:`mask_mode` (one independent mask
        per row and step for ``"sample"``, one fixed mask otherwise), and so is the horizon's
        noise for ``propagation="sample"``; the steps run through :meth:`rollout_step` where it
        pays, else through :meth:`predict`. ``propagation`` only says what a step moves to (the
        sample or the mean): it never changes which masks are drawn. With autograd on, the steps
        go through :meth:`predict`, so gradients flow through the imagined states. With members
        under ``member_propagation="tsinf"``, each member rolls out its own rows (``i % members``)
        as a model of its own (:meth:`member`), so a row costs one member's step.

        The fused steps run feature-major: states, actions, noise and masks are held with the
        rows (rollouts) as the contiguous axis (masks drawn in ``layout="rows"``, or beyond
        :attr:`BLOCK_DIAGONAL_MAX_OUTPUTS` outputs, off the CPU or beyond :attr:`BLOCK_DIAGONAL_MAX_ROWS`
        rows, in mask mode ``"sample"`` one step at a time at
        8 bits an edge: ``p`` acts as ``round(256 p) / 256``, see :meth:`rollout_step`), so that every
        bias, gate and activation is a long contiguous vector; the states come back as a
        ``[H + 1, R, n]`` (transposed) view of that buffer.

        Example:
            >>> model = CADYWorldModel.from_preset("cartpole", 4, 1)
            >>> with torch.no_grad():
            ...     states = model.rollout(torch.zeros(6, 4), torch.zeros(3, 6, 1))
            >>> states.shape
            torch.Size([4, 6, 4])
        """
        index = check_propagation(propagation)
        check_rollout_shapes(obs, actions)
        self._warn_if_unfitted()
        horizon, rows = actions.shape[:2]
        if rows == 0:  # nothing to roll out (a member's share of fewer rows than members, say)
            return obs.new_empty(horizon + 1, *obs.shape)
        if self.members > 1 and self.member_propagation == "tsinf" and not torch.is_grad_enabled():
            # Each member rolls out its own rows (i % members) on its own fused step: one member's
            # cost per row, the numbers of predict's "tsinf".
            states = obs.new_empty(horizon + 1, *obs.shape)
            for m, one in enumerate(self._members_apart()):
                states[:, m::self.members] = one.rollout(obs[m::self.members], actions[:, m::self.members],
                                                         propagation=propagation)
            return states
        fused = None if torch.is_grad_enabled() else self._fused_step(rows)  # the fused step has no autograd
        # Batched layout: one step's masks at a time, at 8 bits an edge, into the step's own gate
        # buffer, which stays in cache (see _FusedStep.sampled_gates); few: the horizon's in one call.
        per_step = fused is not None and not fused.blocked and self.drawn_mode == "sample"
        layout = "mask" if fused is None else "rows"
        masks = None if per_step else self.own_masks((horizon, rows), obs.dtype, layout=layout)
        fixed = masks is not None and masks.dim() == 2
        if fused is None:
            states = obs.new_empty(horizon + 1, *obs.shape)
            states[0] = obs
            for t in range(horizon):
                states[t + 1] = self.predict_unchecked(states[t], actions[t], masks if fixed else masks[t])[index]
            return states
        # One feature-major buffer [H + 1, n + p + 1, R]: step t reads its rows (state, action, a
        # constant 1 that carries the encoder bias) and writes the next state into step t + 1's.
        n, p = obs.shape[1], actions.shape[2]
        inputs = obs.new_empty(horizon + 1, n + p + 1, rows)
        inputs[0, :n] = obs.T
        inputs[:horizon, n : n + p] = actions.transpose(1, 2)
        inputs[:, n + p] = 1.0
        noise = None
        if index == 0:
            noise = torch.randn(horizon, n, rows, dtype=obs.dtype, device=obs.device).mul_(fused.noise_scale)
        ws = fused.workspace(rows, obs)
        draw = fused.sampled_gates(ws) if per_step else None
        gates = None if per_step else fused.gates(masks)
        xs, nexts = inputs.unbind(0), inputs[1:, :n].unbind(0)
        with _denormals_flushed(obs.device):
            for t in range(horizon):
                gate = draw() if per_step else gates if fixed else gates[t]
                fused.step(xs[t], gate, None if noise is None else noise[t], nexts[t], ws)
        return inputs[:, :n].transpose(1, 2)

    def rollout_step(self, propagation: str = "sample"):
        """One fused step for the current weights, as :meth:`rollout` takes it, or ``None`` where
        there is none (``members > 1``: use :meth:`predict` there).

        ``step(obs, action, mask, noise, out) -> out`` maps rows ``obs`` ``[R, n]``, ``action``
        ``[R, p]`` and masks ``[R, n + p, n]`` (or one mask ``[n + p, n]`` for every row) to the
        next states ``[R, n]``, written into ``out``: :meth:`predict`'s sample for the
        standard-normal ``noise`` ``[R, n]`` given (``propagation="sample"``), or its mean
        (``"mean"``, ``noise`` ignored). The numbers are :meth:`predict`'s (tested to 1e-5), in
        about half the kernels and without per-call checks. This row-major entry point is for
        tests and measurements: :meth:`rollout` calls the feature-major core directly, on its
        horizon buffer, with no copy per step.

        How the step is fused (weights folded once, cached, rebuilt when a parameter or buffer
        changes: its autograd version counter, which an optimiser step, ``load_state_dict`` or an
        in-place write under ``torch.no_grad`` bumps; a fused optimiser does not, see
        :func:`~torchrl_cady.world_models.make_optimizer`). Feature-major: every product is ``W^T @ x^T`` on rows of ``R`` contiguous
        values, so every bias, gate and activation runs along long contiguous vectors. The input
        normaliser and the encoder bias are folded into one encoder matrix (the input carries a
        constant 1); the output normaliser into the means of the last layer; the log-variance
        bound ``min + softplus(max - softplus(max - raw) - min)`` and ``std * exp(logvar / 2)``
        into ``scale = c * sqrt(1 + exp(max - min) * sigmoid(raw - max))`` (the same function),
        with the constant ``c`` folded into the horizon's noise and ``raw - max`` into the last
        layer. Up to :attr:`BLOCK_DIAGONAL_MAX_OUTPUTS` outputs on CPU (and in :meth:`rollout`, up to
        :attr:`BLOCK_DIAGONAL_MAX_ROWS` rows) the latent is computed tiled
        once per decoder (so the mask gates a plain product) and the decoders run as one
        block-diagonal product per layer; beyond it the decoders run as one batched product
        (``bmm``) per layer, decoder-major ``[n, fan, R]``, each layer's bias folded into its
        matrix as in the block-diagonal layout and each hidden layer's output carrying its own
        constant-1 row (a matrix row ``[0 ... 0 1]``), so that no layer needs a bias or a copy.
        There the latent is gated by a broadcast product into ``[n, d + 1, R]``, or, for one mask
        for every row (the fixed mask modes), the mask is folded into the first layer's columns
        and nothing is gated. In mask mode ``"sample"`` the rollout draws each step's masks into
        that gate buffer at 8 bits an edge, ``p`` acting as ``round(256 p) / 256`` (0 and 1
        exact; :meth:`~torchrl_cady.causal.CausalStructure.sample` and the block-diagonal path keep
        16 bits).
        """
        index = check_propagation(propagation)
        fused = self._fused_step()
        if fused is None:
            return None

        def step(obs, action, mask, noise, out):
            x = torch.cat([obs.T, action.T, obs.new_ones(1, obs.shape[0])])
            noise = None if index == 1 else noise.T * fused.noise_scale
            fused.step(x, fused.gates(mask), noise, out.T, fused.workspace(obs.shape[0], obs))
            return out

        return step

    def _state_key(self) -> tuple:
        """What the inference caches (fused step, members apart) are keyed on: every parameter's and
        buffer's version counter, storage, device and dtype, so any change rebuilds them."""
        return tuple((t._version, t.data_ptr(), t.device, t.dtype) for t in (*self.parameters(), *self.buffers()))

    def _fused_step(self, rows: int | None = None) -> "_FusedStep | None":
        """The fused step in the decoder layout for ``rows`` rows on this device (see
        :meth:`_block_diagonal`), cached per layout until a parameter or buffer changes."""
        if self.members > 1:
            return None
        key = self._state_key()
        cached = self.__dict__.get("_fused")
        if cached is None or cached[0] != key:
            self.__dict__["_fused"] = cached = (key, {})
        blocked = self._block_diagonal(rows)
        if blocked not in cached[1]:
            with torch.no_grad():
                cached[1][blocked] = _FusedStep(self, blocked)
        return cached[1][blocked]

    #: Up to this many outputs, inference on CPU runs the decoders as one block-diagonal matrix
    #: product per layer (the same numbers; fewer, larger kernels beat n tiny ones, measured
    #: 230 -> 140 us for the cartpole preset on 500 states). Beyond it the zero blocks cost more
    #: than they save, and the decoders run as one batched product per layer.
    BLOCK_DIAGONAL_MAX_OUTPUTS = 8
    #: The block-diagonal layout is used up to this many rows too. Its products multiply ``n - 1``
    #: zero blocks for every block they need, which pays while kernel launches dominate, not beyond
    #: (cartpole preset, 15-step rollout, one CPU thread, block-diagonal against batched: 1.36 and
    #: 1.39 ms on 500 rows, 6.0 and 5.9 on 4,000, 152 and 100 on 64,000). Off the CPU (large
    #: batches, launches expensive) the batched layout is used at any size.
    BLOCK_DIAGONAL_MAX_ROWS = 4096

    def _block_diagonal(self, rows: int | None) -> bool:
        """Whether inference on ``rows`` rows (``None``: any) uses the block-diagonal decoder layout."""
        return (self.state_dim <= self.BLOCK_DIAGONAL_MAX_OUTPUTS and self.weights[0].device.type == "cpu"
                and (rows is None or rows <= self.BLOCK_DIAGONAL_MAX_ROWS))

    def _block_diagonal_decoders(self, rows: int | None = None):
        """``[(W, b)]`` per layer with ``W`` block-diagonal ``[n * fan_in, n * fan_out]``, or None
        where the layout is not used (:meth:`_block_diagonal`).

        Only without autograd (planning, evaluation): cached, and rebuilt when a weight changes
        (an optimiser step or ``load_state_dict`` bumps the parameters' version counters).
        """
        if torch.is_grad_enabled() or self.members > 1 or not self._block_diagonal(rows):
            return None
        key = tuple((p._version, p.data_ptr(), p.device) for p in (*self.weights, *self.biases))
        cached = self.__dict__.get("_blocks")
        if cached is None or cached[0] != key:
            with torch.no_grad():
                blocks = [(torch.block_diag(*w.unbind(0)), b.reshape(-1)) for w, b in zip(self.weights, self.biases)]
            self.__dict__["_blocks"] = cached = (key, blocks)
        return cached[1]


@contextlib.contextmanager
def _denormals_flushed(device: torch.device):
    """Flush denormal floats to zero on this CPU thread for the block, then restore the mode.

    Diverging imagined trajectories saturate the activations (SiLU of a large negative input is
    a denormal), and x86 CPUs compute on denormals many times slower: a Pusher rollout of 25
    steps on 500 rows of an untrained model took 37.7 ms, 29.9 ms flushed. Values below 1.2e-38
    become 0, far below anything the model resolves."""
    if device.type != "cpu":
        yield
        return
    already = bool(torch.full((), 1e-39).mul(1.0) == 0)  # torch has no getter for the mode
    if not already:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if not already:
            torch.set_flush_denormal(False)


class _FusedStep:
    """The folded weights of a single-member :class:`CADYWorldModel` and its feature-major step
    (see :meth:`CADYWorldModel.rollout_step` for what is folded where).

    Block-diagonal layout: every layer's bias is the last column of its matrix, and each layer
    reads a workspace buffer whose last row is a constant 1, so a layer is one ``mm`` written into
    the next layer's buffer and one in-place activation: no bias broadcast, no allocation per step
    (the buffers are made once per rollout by :meth:`workspace`)."""

    def __init__(self, model: CADYWorldModel, blocked: bool) -> None:
        n, p, inp, out = model.state_dim, model.action_dim, model.input_normalizer, model.output_normalizer
        index, d = model.encoder_index, model.encoder_index.numel()
        if model.encoder_kind == "dense":
            encoder_w, encoder_b = model.encoder.weight.T, model.encoder.bias
        else:
            encoder_w, encoder_b = torch.diag(model.encoder_weight), model.encoder_bias
        # z = ((x - mean) / std)[index] @ A + c = [x, 1] @ [W; b], transposed: z^T = [W; b]^T [x, 1]^T
        w = encoder_w.new_zeros(n + p + 1, d)
        w[index] = encoder_w / inp.std[index, None]
        w[-1] = encoder_b - inp.mean @ w[:-1]
        self.blocked, self.n, self.d = blocked, n, d
        # Last layer, per decoder: [mean (denormalised), raw - max_logvar].
        last_w, last_b = model.weights[-1].clone(), model.biases[-1].clone()  # [n, h, 2], [n, 2]
        last_w[:, :, 0] *= out.std[:, None]
        last_b[:, 0] = last_b[:, 0] * out.std + out.mean
        last_b[:, 1] -= model.max_logvar
        weights, biases = [*model.weights[:-1], last_w], [*model.biases[:-1], last_b]
        if self.blocked:  # latent tiled n times [n * d, R]; block-diagonal decoders [W^T | b]
            w = w.repeat(1, n)
            layers = [torch.cat([torch.block_diag(*lw.unbind(0)).T, lb.reshape(-1, 1)], 1)
                      for lw, lb in zip(weights, biases)]
            order = torch.cat([torch.arange(0, 2 * n, 2), torch.arange(1, 2 * n, 2)]).to(index.device)
            layers[-1] = layers[-1][order]  # rows: means, then bounds
            self.layers = [layer.contiguous() for layer in layers]
            self.sizes = [w.shape[1], *(layer.shape[0] for layer in self.layers)]
        else:  # latent [d + 1, R], gated per decoder into [n, d + 1, R]; batched decoders [n, fan_out + 1, R]
            self.layers = []
            for k, (lw, lb) in enumerate(zip(weights, biases)):
                layer = torch.cat([lw.transpose(1, 2), lb.unsqueeze(-1)], 2)  # [n, fan_out, fan_in + 1]
                if k < len(weights) - 1:  # the output's constant row: 0 . h + 1 . 1 = 1
                    one = layer.new_zeros(n, 1, layer.shape[2])
                    one[:, :, -1] = 1.0
                    layer = torch.cat([layer, one], 1)
                self.layers.append(layer.contiguous())
            # 8-bit edges for the rollout's draws: u <= t for a uniform signed byte u is true with
            # probability (t + 129) / 256, so t = round(256 p) - 129 makes p act as round(256 p) / 256
            # for every level but 0, which t cannot reach (-129): those edges are zeroed in the first
            # layer instead, so that it never reads them. The constant row is always present (t = 127).
            level = (model.structure.probs[index].T.double() * 256).round()  # [n, d]
            threshold = torch.cat([level - 129, level.new_full((n, 1), 127.0)], 1).clamp_(min=-128)
            self.byte_threshold = threshold.to(torch.int8).unsqueeze(-1)  # [n, d + 1, 1]
            self.sampled_first = self._folded(level.T > 0)
        self.encoder = w.T.contiguous()  # [(n *) d, n + p + 1]
        self.select = index if d != n + p else None  # the mask rows the encoder reads
        # scale = std * exp(logvar / 2), logvar = min + softplus(max - softplus(max - raw) - min)
        #       = c * sqrt(1 + exp(max - min) * sigmoid(raw - max)),  c = std * exp(min / 2)
        self.noise_scale = (out.std * torch.exp(0.5 * model.min_logvar)).unsqueeze(-1)  # [n, 1]
        self.span_exp = torch.exp(model.max_logvar - model.min_logvar).unsqueeze(-1)
        self.one = torch.ones((), dtype=w.dtype, device=w.device)
        name = model.activation_name
        self.act = torch.tanh_ if name == "tanh" else ACTIVATIONS[name](inplace=True)

    def gates(self, mask: torch.Tensor):
        """The gates of masks ``[..., n + p, n]`` (any leading shape) or of one mask ``[n + p, n]``.

        Block-diagonal: ``[..., n * d, R]`` (a view for masks drawn in ``layout="rows"``) or
        ``[n * d, 1]``. Batched: ``(first layer, gate)``, the first layer's matrix and the gates
        ``[..., n, d + 1, R]`` (a copy, with the constant row), or for one mask the first layer
        with the mask folded into its columns and ``None``: one plain product, nothing gated."""
        if self.select is not None:
            mask = mask.index_select(-2, self.select)
        if self.blocked:
            if mask.dim() == 2:
                return mask.T.reshape(-1, 1)
            return mask.movedim(-3, -1).transpose(-3, -2).flatten(-3, -2)  # [..., n * d, R]
        if mask.dim() == 2:
            return self._folded(mask), None
        gate = mask.movedim(-3, -1).transpose(-3, -2).to(self.encoder.dtype)  # [..., n, d, R]
        return self.layers[0], torch.cat([gate, torch.ones_like(gate[..., :1, :])], -2)

    def _folded(self, mask: torch.Tensor) -> torch.Tensor:
        """The batched first layer ``[n, fan_out + 1, d + 1]`` reading the latent through one mask
        ``[d, n]``: ``W_j (z * m_j) = (W_j * m_j) z``."""
        first = self.layers[0]
        gate = torch.cat([mask.T.to(first.dtype), first.new_ones(self.n, 1)], 1)
        return first * gate.unsqueeze(1)

    def sampled_gates(self, ws: tuple):
        """``draw() -> (first layer, gate)``: a fresh mask ``M ~ Bernoulli(p)`` per row and edge at
        8 bits an edge (see ``byte_threshold``), written into the gate buffer of the batched
        workspace ``ws``, one step at a time. (One step's 0/1 gates straight from a compare of
        random bytes: 25 Pusher steps on 500 rows took half the time of 16-bit edges.)"""
        gate = ws[2]
        random_bytes, count, shape = _random_bytes(gate.device, None), gate.numel(), gate.shape

        def draw():
            torch.le(random_bytes(count).view(shape), self.byte_threshold, out=gate)
            return self.sampled_first, gate

        return draw

    def workspace(self, rows: int, like: torch.Tensor) -> tuple:
        """The step's buffers for ``rows`` rows, as the views the step writes: the gated latent,
        each layer's ``(matrix, input, output)``, the last layer's means and bounds, and the scale
        (block-diagonal layout; each input has its constant-1 row). Batched layout: the latent
        ``[d + 1, R]`` with its constant-1 row, the gated latent ``[n, d + 1, R]``, each layer's
        output ``[n, fan_out + 1, R]`` (the last ``[n, 2, R]``), the views the step reads (the latent's
        rows, the hidden outputs' rows, the last layer's means and bounds) and the scale."""
        if not self.blocked:
            latent = like.new_empty(self.d + 1, rows)
            latent[-1] = 1.0
            outputs = [like.new_empty(self.n, layer.shape[1], rows) for layer in self.layers]
            hidden = [h[:, :-1] for h in outputs[:-1]]  # the activations' views, made once (each view costs ~2 us)
            last = outputs[-1]
            return (latent, latent[:-1], like.new_empty(self.n, self.d + 1, rows), outputs, hidden,
                    last[:, 0], last[:, 1], like.new_empty(self.n, rows))
        inputs = [like.new_empty(size + 1, rows) for size in self.sizes[:-1]]
        for buffer in inputs:
            buffer[-1] = 1.0
        y = like.new_empty(self.sizes[-1], rows)
        layers = tuple(zip(self.layers, inputs, [*(h[:-1] for h in inputs[1:]), y]))
        return inputs[0][:-1], layers, y[: self.n], y[self.n :], like.new_empty(self.n, rows)

    def step(
        self, x: torch.Tensor, gate: torch.Tensor, noise: torch.Tensor | None, out: torch.Tensor, ws: tuple
    ) -> torch.Tensor:
        """``out`` ``[n, R]`` = the next state from ``x`` = [state; action; 1] ``[n + p + 1, R]``;
        ``noise`` ``[n, R]`` already scaled by :attr:`noise_scale` (None: the mean); ``ws`` from
        :meth:`workspace`."""
        state = x[: self.n]
        if self.blocked:
            latent, layers, mean, bound, scale = ws
            torch.mm(self.encoder, x, out=latent).mul_(gate)
            for layer, h, h_next in layers[:-1]:
                self.act(torch.mm(layer, h, out=h_next))
            layer, h, y = layers[-1]
            torch.mm(layer, h, out=y)
        else:
            latent, latent_rows, gated, outputs, hidden, mean, bound, scale = ws
            first, gate = gate
            torch.mm(self.encoder, x, out=latent_rows)
            if gate is None:  # one mask, folded into the first layer
                torch.mm(first.view(-1, first.shape[-1]), latent, out=outputs[0].view(-1, latent.shape[1]))
            else:
                torch.bmm(first, torch.mul(gate, latent, out=gated), out=outputs[0])
            for layer, h, rows, h_next in zip(self.layers[1:], outputs, hidden, outputs[1:]):
                self.act(rows)
                torch.bmm(layer, h, out=h_next)
        if noise is None:
            return torch.add(state, mean, out=out)
        scale = torch.addcmul(self.one, bound.sigmoid_(), self.span_exp, out=scale).sqrt_()
        return torch.addcmul(mean.add_(state), scale, noise, out=out)
