"""CADY: the causally-informed encoder-multidecoder Gaussian dynamics model."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from ..causal.structure import MASK_MODES, CausalStructure, _as_names
from .base import GaussianWorldModel
from .common import ACTIVATIONS, check_number, soft_clamp_logvar
from .rollout import check_propagation, check_rollout_shapes

__all__ = ["CADYWorldModel", "CADY_PRESETS", "default_hidden_sizes"]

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
    """``f^D(x) = decoders(encoder(x) * M)`` with a fresh mask ``M ~ Bernoulli(p)`` at every call.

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
            :data:`~torchrl_cady.causal.MASK_MODES`: ``"sample"`` (the paper: a fresh
            ``M ~ Bernoulli(p)`` per row and call, in fitting, :meth:`predict` and
            :meth:`rollout` alike), ``"most_likely"`` (the fixed graph ``p > 0.5``: the paper's
            fixed-graph ablation), ``"expected"`` (``p`` itself as soft gates, nothing drawn) or
            ``"full"`` (every edge). Read by fitting and by every planner, since both call the
            model; settable later (``model.mask_mode = "most_likely"``).
        mask_key: the TensorDict key of an explicit mask ``[..., n + p, n]``; when present it is
            used instead of the mask mode's (how :class:`~torchrl_cady.causal.CausalMaskSampler` plugs in).
        members: independently initialised copies of the whole model (encoder and decoders)
            held side by side and trained together, one batched product per layer for all of
            them; default 1, the paper's single model. With ``members > 1``,
            :meth:`normalized_forward` returns ``[..., members, n]`` (every member sees the same
            mask), the loss averages the members' losses, and :meth:`predict` returns their
            moment-matched Gaussian. :func:`~torchrl_cady.causal.estimate_causal_structure`
            attributes the members' mean prediction, which averages out the attributions any one
            fit picks up from its SGD noise.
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
        mask_mode: str = "sample",
        mask_key="causal_mask",
        members: int = 1,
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
        if any(int(h) < 1 for h in hidden_sizes):
            raise ValueError(f"hidden sizes must be positive, got {tuple(hidden_sizes)}")
        if isinstance(members, bool) or int(members) != members or members < 1:
            raise ValueError(f"members must be a positive integer, got {members!r}")
        min_logvar, max_logvar = float(check_number("min_logvar", min_logvar)), float(check_number("max_logvar", max_logvar))
        if not min_logvar < max_logvar:
            raise ValueError(f"min_logvar ({min_logvar}) must be below max_logvar ({max_logvar})")
        self.structure = structure
        self.mask_mode = mask_mode
        self.encoder_kind, self.activation_name, self.members = encoder, activation, int(members)
        self.hidden_sizes, self.logvar_bounds = tuple(int(h) for h in hidden_sizes), (min_logvar, max_logvar)
        names = state_names + action_names
        self.register_buffer("encoder_index", torch.as_tensor(self._resolve(encoder_inputs, names), dtype=torch.long))
        d, n = self.encoder_index.numel(), self.state_dim
        k = self.members  # member m owns latents [m * d, (m + 1) * d) and decoders [m * n, (m + 1) * n)
        if encoder == "dense":
            self.encoder = nn.Linear(d, k * d)
        else:
            self.encoder_weight = nn.Parameter(torch.empty(k * d).uniform_(-1.0, 1.0))
            self.encoder_bias = nn.Parameter(torch.zeros(k * d))
        sizes = [d, *map(int, hidden_sizes), 2]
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
    def mask_mode(self) -> str:
        """How masks are drawn when none is given (see the class docstring)."""
        return self._mask_mode

    @mask_mode.setter
    def mask_mode(self, value: str) -> None:
        if value not in MASK_MODES:
            raise ValueError(f"mask_mode must be one of {MASK_MODES}, got {value!r}")
        self._mask_mode = value

    def own_masks(self, batch_shape, dtype: torch.dtype) -> torch.Tensor:
        """The masks of :attr:`mask_mode` for ``batch_shape`` rows: ``[*batch_shape, n + p, n]`` drawn
        for ``"sample"``; one broadcastable ``[n + p, n]`` mask for the fixed modes."""
        return self.structure.masks(batch_shape, mode=self.mask_mode, dtype=dtype, expand=False)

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
        if self.members == 1:
            h = z.unsqueeze(-2) * gate
        else:
            h = (z.unflatten(-1, (self.members, -1)).unsqueeze(-2) * gate.unsqueeze(-3)).flatten(-3, -2)
        last = len(self.weights) - 1
        blocks = self._block_diagonal_decoders()
        if blocks is None:
            for k, (w, b) in enumerate(zip(self.weights, self.biases)):
                h = torch.einsum("...jd,jdo->...jo", h, w) + b
                if k < last:
                    h = self.act(h)
        else:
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
        go through :meth:`predict`, so gradients flow through the imagined states.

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
        masks = self.own_masks((horizon, rows), obs.dtype)
        fixed = masks.dim() == 2
        states = obs.new_empty(horizon + 1, *obs.shape)
        states[0] = obs
        step = None if torch.is_grad_enabled() else self.rollout_step(propagation)  # the fused step has no autograd
        if step is None:
            for t in range(horizon):
                states[t + 1] = self.predict_unchecked(states[t], actions[t], masks if fixed else masks[t])[index]
            return states
        noise = torch.randn(horizon, *obs.shape, dtype=obs.dtype, device=obs.device) if index == 0 else None
        for t in range(horizon):
            mask_t, noise_t = masks if fixed else masks[t], None if noise is None else noise[t]
            step(states[t], actions[t], mask_t, noise_t, states[t + 1])
        return states

    def rollout_step(self, propagation: str = "sample"):
        """The planners' step function for the current weights, or ``None`` where it does not pay.

        ``step(obs, action, mask, noise, out) -> out`` maps rows ``obs`` ``[R, n]``, ``action``
        ``[R, p]`` and masks ``[R, n + p, n]`` (or one mask ``[n + p, n]`` for every row) to the
        next states ``[R, n]``, written into ``out``:
        :meth:`predict`'s sample for the standard-normal ``noise`` ``[R, n]`` given
        (``propagation="sample"``), or its mean (``"mean"``, ``noise`` ignored). The numbers are
        :meth:`predict`'s, in about half the kernels and without per-call checks: the input
        normaliser is folded into the encoder (tiled once per decoder, so the mask gates a plain
        product), the output normaliser into the last decoder layer,
        the decoders run as block-diagonal products and the log-variance bound and its
        exponential share three kernels. The folded weights are cached and rebuilt when a
        parameter or buffer changes. ``None`` with ``members > 1`` or more than
        :attr:`BLOCK_DIAGONAL_MAX_OUTPUTS` outputs: use :meth:`predict` there.
        """
        check_propagation(propagation)
        if self.members > 1 or self.state_dim > self.BLOCK_DIAGONAL_MAX_OUTPUTS:
            return None
        tensors = (*self.parameters(), *self.buffers())
        key = (propagation, *((t._version, t.data_ptr(), t.device, t.dtype) for t in tensors))
        cached = self.__dict__.get("_rollout_step")
        if cached is None or cached[0] != key:
            with torch.no_grad():
                step = self._build_rollout_step(propagation)
            self.__dict__["_rollout_step"] = cached = (key, step)
        return cached[1]

    def _build_rollout_step(self, propagation: str):
        n, inp, out = self.state_dim, self.input_normalizer, self.output_normalizer
        index = self.encoder_index
        if self.encoder_kind == "dense":
            encoder_w, encoder_b = self.encoder.weight.T, self.encoder.bias
        else:
            encoder_w, encoder_b = torch.diag(self.encoder_weight), self.encoder_bias
        # z = ((x - mean) / std)[index] @ A + c  =  x @ W + b, computed tiled n times ([R, n * d],
        # one copy per decoder) so that gating by the mask is a plain product, not a broadcast one
        w = encoder_w.new_zeros(n + self.action_dim, index.numel())
        w[index] = encoder_w / inp.std[index, None]
        b = (encoder_b - inp.mean @ w).repeat(n)
        w = w.repeat(1, n)
        w_obs, w_act = w[:n].contiguous(), w[n:].contiguous()
        blocks = self._block_diagonal_decoders()
        # Last layer: columns reordered to [means | raw log-variances]; the means denormalised.
        order = torch.cat([torch.arange(0, 2 * n, 2), torch.arange(1, 2 * n, 2)]).to(index.device)
        last_w, last_b = blocks[-1][0][:, order], blocks[-1][1][order]
        last_w[:, :n] *= out.std
        last_b[:n] = last_b[:n] * out.std + out.mean
        hidden, act = blocks[:-1], self.act
        select = index if index.numel() != n + self.action_dim else None  # the mask rows the encoder reads
        # scale = std * exp(logvar / 2) with logvar = min + softplus(max - softplus(max - raw) - min)
        max_lv, span = self.max_logvar, self.max_logvar - self.min_logvar
        log_scale0 = 0.5 * self.min_logvar + out.std.log()

        def step(obs, action, mask, noise, out_):
            if select is not None:
                mask = mask.index_select(-2, select)
            gate = mask.transpose(-1, -2)
            gate = gate.reshape(-1) if gate.dim() == 2 else gate.reshape(obs.shape[0], -1)
            h = torch.addmm(b, obs, w_obs).addmm_(action, w_act).mul_(gate)
            for lw, lb in hidden:
                h = act(torch.addmm(lb, h, lw))
            y = torch.addmm(last_b, h, last_w)
            if propagation == "mean":
                return torch.add(obs, y[:, :n], out=out_)
            bounded = torch.nn.functional.softplus(torch.rsub(y[:, n:], max_lv))
            scale = torch.add(log_scale0, torch.nn.functional.softplus(torch.rsub(bounded, span)), alpha=0.5).exp_()
            return torch.addcmul(obs + y[:, :n], scale, noise, out=out_)

        return step

    #: Up to this many outputs, inference runs the decoders as one block-diagonal matrix product
    #: per layer (the same numbers; fewer, larger kernels beat n tiny ones, measured 230 -> 140 us
    #: for the cartpole preset on 500 states). Beyond it the zero blocks cost more than they save.
    BLOCK_DIAGONAL_MAX_OUTPUTS = 8

    def _block_diagonal_decoders(self):
        """``[(W, b)]`` per layer with ``W`` block-diagonal ``[n * fan_in, n * fan_out]``, or None.

        Only without autograd (planning, evaluation): cached, and rebuilt when a weight changes
        (an optimiser step or ``load_state_dict`` bumps the parameters' version counters).
        """
        if torch.is_grad_enabled() or self.members > 1 or self.state_dim > self.BLOCK_DIAGONAL_MAX_OUTPUTS:
            return None
        key = tuple((p._version, p.data_ptr(), p.device) for p in (*self.weights, *self.biases))
        cached = self.__dict__.get("_blocks")
        if cached is None or cached[0] != key:
            with torch.no_grad():
                blocks = [(torch.block_diag(*w.unbind(0)), b.reshape(-1)) for w, b in zip(self.weights, self.biases)]
            self.__dict__["_blocks"] = cached = (key, blocks)
        return cached[1]
