"""CADY: the causally-informed encoder-multidecoder Gaussian dynamics model."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from ..causal.structure import CausalStructure, _as_names
from .base import GaussianWorldModel
from .common import ACTIVATIONS, soft_clamp_logvar

__all__ = ["CADYWorldModel", "CADY_PRESETS"]

#: Architectures of the paper's experiments. Dimensions and names come from the env, not from here.
CADY_PRESETS: dict[str, dict] = {
    # 30 (encoder 5x5 + 5) + 4 decoders x 50 (5-3-3-3-2) = 230 trainable parameters.
    "cartpole": {"hidden_sizes": (3, 3, 3)},
    # The paper's decoder width for Pusher; its 23,756 count fits no variant of the architecture.
    "pusher": {"hidden_sizes": (13, 13, 13)},
    # Position dropped from the inputs for translation invariance: 12 + 3 x (80 + 420 + 42) = 1,638.
    "diff_drive": {"hidden_sizes": (20, 20), "encoder_inputs": ("theta", "v", "omega")},
}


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
        structure: the :class:`CausalStructure` masks are drawn from; default all edges at 0.5
            (the paper's initial structure). Use ``CausalStructure.full`` for the contribution
            model ``f^C``.
        hidden_sizes: decoder hidden widths (the paper: three layers of 3 / 13 / 20).
        activation: ``"silu"`` by default (the paper names none; SiLU is PETS's choice in
            mbrl-lib); also ``relu``, ``tanh``, ``leaky_relu``, ``elu``.
        encoder: ``"dense"`` or ``"per_feature"``, see above.
        encoder_inputs: names (or indices) of the inputs the encoder reads; all by default. The
            model still predicts every state variable.
        min_logvar, max_logvar: fixed bounds of the normalised log-variance (PETS: -10, 0.5),
            stored as buffers, so they are not trainable parameters.
        mask_key: the TensorDict key of an explicit mask ``[..., n + p, n]``; when present it is
            used instead of a sample (how :class:`CausalMaskSampler` and the fixed-graph ablation
            plug in).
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
        hidden_sizes: Sequence[int] = (3, 3, 3),
        activation: str = "silu",
        encoder: str = "dense",
        encoder_inputs: Sequence[str | int] | None = None,
        min_logvar: float = -10.0,
        max_logvar: float = 0.5,
        mask_key="causal_mask",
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
        if any(int(h) < 1 for h in hidden_sizes):
            raise ValueError(f"hidden sizes must be positive, got {tuple(hidden_sizes)}")
        if not min_logvar < max_logvar:
            raise ValueError(f"min_logvar ({min_logvar}) must be below max_logvar ({max_logvar})")
        self.structure = structure
        self.encoder_kind, self.activation_name = encoder, activation
        names = state_names + action_names
        self.register_buffer("encoder_index", torch.as_tensor(self._resolve(encoder_inputs, names), dtype=torch.long))
        d, n = self.encoder_index.numel(), self.state_dim
        if encoder == "dense":
            self.encoder = nn.Linear(d, d)
        else:
            self.encoder_weight = nn.Parameter(torch.empty(d).uniform_(-1.0, 1.0))
            self.encoder_bias = nn.Parameter(torch.zeros(d))
        sizes = [d, *map(int, hidden_sizes), 2]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per decoder
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, fan_out).uniform_(-bound, bound)))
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
    def state_names(self) -> tuple[str, ...]:
        return self.structure.state_names

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.structure.action_names

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        if self.encoder_index.numel() != x.shape[-1]:
            x = x.index_select(-1, self.encoder_index)
        if self.encoder_kind == "dense":
            return self.encoder(x)
        return x * self.encoder_weight + self.encoder_bias

    def normalized_forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance of the normalised delta; ``mask`` ``[..., n + p, n]`` or a fresh sample."""
        batch = x.shape[:-1]
        if mask is None:
            mask = self.structure.sample(batch)
        elif mask.shape[-2:] != self.structure.probs.shape:
            raise ValueError(
                f"causal mask must end in [n_inputs, n_outputs] = {list(self.structure.probs.shape)}, got {list(mask.shape)}"
            )
        if self.encoder_index.numel() != self.structure.n_inputs:  # a copy, so only when needed
            mask = mask.index_select(-2, self.encoder_index)
        z = self.encode(x)
        # One latent copy per output j, gated by column j of the mask: [..., n, d].
        h = z.unsqueeze(-2) * mask.transpose(-1, -2).to(z.dtype)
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
        mean, raw = h.unbind(-1)
        return mean, soft_clamp_logvar(raw, self.min_logvar, self.max_logvar)

    #: Up to this many outputs, inference runs the decoders as one block-diagonal matrix product
    #: per layer (the same numbers; fewer, larger kernels beat n tiny ones, measured 230 -> 140 us
    #: for the cartpole preset on 500 states). Beyond it the zero blocks cost more than they save.
    BLOCK_DIAGONAL_MAX_OUTPUTS = 8

    def _block_diagonal_decoders(self):
        """``[(W, b)]`` per layer with ``W`` block-diagonal ``[n * fan_in, n * fan_out]``, or None.

        Only without autograd (planning, evaluation): cached, and rebuilt when a weight changes
        (an optimiser step or ``load_state_dict`` bumps the parameters' version counters).
        """
        if torch.is_grad_enabled() or self.state_dim > self.BLOCK_DIAGONAL_MAX_OUTPUTS:
            return None
        key = tuple((p._version, p.data_ptr(), p.device) for p in (*self.weights, *self.biases))
        cached = self.__dict__.get("_blocks")
        if cached is None or cached[0] != key:
            with torch.no_grad():
                blocks = [(torch.block_diag(*w.unbind(0)), b.reshape(-1)) for w, b in zip(self.weights, self.biases)]
            self.__dict__["_blocks"] = cached = (key, blocks)
        return cached[1]
