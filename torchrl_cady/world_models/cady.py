"""CADY: the causally-informed encoder-multidecoder Gaussian dynamics model."""
from __future__ import annotations

import copy
import math
from typing import Sequence

import torch
from torch import nn

from ..causal.structure import MASK_MODES, CausalStructure, _as_names
from ..checks import check_sizes
from . import _fused
from .base import GaussianWorldModel
from .common import ACTIVATIONS, Choice, check_number, soft_clamp_logvar
from .rollout import check_propagation, check_rollout_shapes

__all__ = ["CADYWorldModel", "CADY_PRESETS", "CADY_MASK_MODES", "default_hidden_sizes"]

#: :class:`CADYWorldModel`'s mask modes: the structure's :data:`~torchrl_cady.causal.MASK_MODES`
#: and ``"dropout"``, which draws as ``"sample"`` while the model is in training mode (fitting) and
#: uses the fixed ``"most_likely"`` graph otherwise (prediction, attribution, planning).
CADY_MASK_MODES = (*MASK_MODES, "dropout")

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
    within [16, 256], because the paper's Cartpole width (3, 3, 3) fits only Cartpole's near-linear
    dynamics (docs/structure_quality.md).

    Args:
        n_inputs: the inputs the encoder reads.
        n_outputs: the state variables predicted.

    Returns:
        the two widths.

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
      guarantee zero effect.

    ``"dense"`` stays the default because the structure estimated from a ``"per_feature"`` f^C
    regresses (docs/structure_quality.md, section 0).

    Args:
        state_names: names of the ``n`` state variables, or ``n``.
        action_names: names of the ``p`` action variables, or ``p``.

    Keyword Args:
        structure: the :class:`~torchrl_cady.causal.CausalStructure` masks are drawn from; default
            all edges at 0.5 (the paper's initial structure). ``CausalStructure.full`` gives the
            contribution model ``f^C``.
        hidden_sizes: decoder hidden widths (the paper's: :data:`CADY_PRESETS`); by default
            :func:`default_hidden_sizes` of the encoder's inputs and the outputs.
        activation: ``"silu"`` (the default), ``"relu"``, ``"tanh"``, ``"leaky_relu"`` or ``"elu"``.
        encoder: ``"dense"`` or ``"per_feature"``, see above.
        encoder_inputs: names (or indices) of the inputs the encoder reads; all by default. The
            model still predicts every state variable.
        min_logvar, max_logvar: fixed bounds of the normalised log-variance (buffers, not
            trainable). Default -10 and 0.5.
        mask_mode: how the model draws its own masks when none is given, one of
            :data:`CADY_MASK_MODES`: ``"expected"`` (the default: ``p`` itself as soft gates),
            ``"sample"`` (a fresh ``M ~ Bernoulli(p)`` per row and call), ``"most_likely"`` (the
            fixed graph ``p > 0.5``), ``"full"`` (every edge) or ``"dropout"`` (``"sample"`` in
            training mode, ``"most_likely"`` in eval mode, which a fit leaves the model in). Read
            by fitting and by every planner; settable later. ``"expected"`` is the default because
            it planned as well or better than ``"sample"`` and faster (docs/concepts.md, "Which
            mask mode").
        mask_key: the TensorDict key of an explicit mask ``[..., n + p, n]``, used instead of the
            mask mode's when present (how :class:`~torchrl_cady.causal.CausalMaskSampler` plugs in).
        members: independently initialised copies of the whole model held side by side and
            trained together, one batched product per layer for all of them; default 1 (the
            paper's). With ``members > 1`` :meth:`normalized_forward` returns ``[..., members, n]``
            (every member sees the same mask), the loss averages the members' losses,
            :meth:`predict` combines them as ``member_propagation`` says and
            :func:`~torchrl_cady.causal.estimate_causal_structure` attributes their mean.
        member_propagation: how :meth:`predict` and :meth:`rollout` combine the members, one of
            :attr:`member_propagations`: ``"moment"`` (the default) or ``"tsinf"`` (see
            :data:`~torchrl_cady.world_models.MEMBER_PROPAGATIONS`). Settable later; not saved
            with the weights. Ignored with one member.
        **kwargs: keys and the normaliser's ``std_floor``, see :class:`GaussianWorldModel`.

    Raises:
        ValueError: a structure over other variables, an unknown activation, encoder, mask mode or
            member propagation, bad widths, ``members < 1`` or ``min_logvar >= max_logvar``.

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
    #: The :data:`~torchrl_cady.world_models.MEMBER_PROPAGATIONS` this model implements.
    member_propagations = ("moment", "tsinf")
    member_propagation = Choice(member_propagations,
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
        key = _fused.state_key(self)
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

        The horizon's masks are drawn in the :attr:`mask_mode` (one independent mask per row and
        step for ``"sample"``, one fixed mask otherwise), and so is the horizon's noise for
        ``propagation="sample"``; ``propagation`` only says what a step moves to, never which
        masks are drawn. Without autograd the steps run through the fused CPU kernel
        (:meth:`rollout_step`; in mask mode ``"sample"`` beyond :attr:`BLOCK_DIAGONAL_MAX_OUTPUTS`
        outputs ``p`` then acts as ``round(256 p) / 256``), with autograd through :meth:`predict`,
        so gradients flow through the imagined states. Under ``member_propagation="tsinf"`` each
        member rolls out its own rows (``i % members``) as a model of its own (:meth:`member`).

        Args:
            obs: start states ``[R, n]``.
            actions: the actions ``[H, R, p]``, time-major.

        Keyword Args:
            propagation: ``"sample"`` or ``"mean"`` (:data:`~torchrl_cady.world_models.STATE_PROPAGATIONS`).

        Returns:
            the states ``[H + 1, R, n]``, ``states[0]`` being ``obs``.

        Raises:
            ValueError: an unknown ``propagation``, or shapes that do not match.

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
        if fused is not None:
            return _fused.fused_rollout(self, fused, obs, actions, index)
        masks = self.own_masks((horizon, rows), obs.dtype, layout="mask")
        fixed = masks.dim() == 2
        states = obs.new_empty(horizon + 1, *obs.shape)
        states[0] = obs
        for t in range(horizon):
            states[t + 1] = self.predict_unchecked(states[t], actions[t], masks if fixed else masks[t])[index]
        return states

    def rollout_step(self, propagation: str = "sample"):
        """One fused step for the current weights, or ``None`` where there is none (``members > 1``:
        use :meth:`predict` there).

        Args:
            propagation: ``"sample"`` (the step moves to :meth:`predict`'s sample for the
                standard-normal ``noise`` given) or ``"mean"`` (its mean; ``noise`` ignored).

        Returns:
            ``step(obs, action, mask, noise, out) -> out``, mapping rows ``obs`` ``[R, n]``,
            ``action`` ``[R, p]`` and masks ``[R, n + p, n]`` (or one mask ``[n + p, n]`` for every
            row) to the next states ``[R, n]``, written into ``out``, or ``None``. The numbers are
            :meth:`predict`'s (tested to 1e-5) without per-call checks; :meth:`rollout` calls the
            feature-major core directly, with no copy per step.

        Raises:
            ValueError: an unknown ``propagation``.

        Example:
            >>> model = CADYWorldModel.from_preset("cartpole", 4, 1).eval()
            >>> step = model.rollout_step("mean")
            >>> with torch.no_grad():
            ...     out = step(torch.zeros(5, 4), torch.zeros(5, 1), torch.ones(5, 4), None, torch.empty(5, 4))
            >>> out.shape
            torch.Size([5, 4])
        """
        index = check_propagation(propagation)
        fused = self._fused_step()
        return None if fused is None else _fused.row_major_step(fused, index)

    #: Inference on CPU runs the decoders as one block-diagonal product per layer up to this many
    #: outputs (the private ``world_models/_fused.py`` has the measurement).
    BLOCK_DIAGONAL_MAX_OUTPUTS = _fused.BLOCK_DIAGONAL_MAX_OUTPUTS
    #: ... and, in :meth:`rollout`, up to this many rows.
    BLOCK_DIAGONAL_MAX_ROWS = _fused.BLOCK_DIAGONAL_MAX_ROWS

    def _fused_step(self, rows: int | None = None):
        return _fused.fused_step(self, rows)

    def _block_diagonal_decoders(self, rows: int | None = None):
        return _fused.block_diagonal_decoders(self, rows)
