"""The hand-fused CPU kernel of a single-member :class:`~torchrl_cady.world_models.CADYWorldModel`.

Private: the model calls it from ``rollout``, ``rollout_step`` and ``normalized_forward`` without
autograd, and its numbers are ``predict``'s (tested to 1e-5) in about half the kernels.

How the step is fused (weights folded once, cached, rebuilt when a parameter or buffer changes:
its autograd version counter, which an optimiser step, ``load_state_dict`` or an in-place write
under ``torch.no_grad`` bumps; a fused optimiser does not, see
:func:`~torchrl_cady.world_models.make_optimizer`):

- Feature-major: every product is ``W^T @ x^T`` on rows of ``R`` contiguous values, so every bias,
  gate and activation runs along long contiguous vectors; a rollout holds states, actions, noise
  and masks with the rows as the contiguous axis, and its states come back as a ``[H + 1, R, n]``
  (transposed) view of one ``[H + 1, n + p + 1, R]`` buffer.
- The input normaliser and the encoder bias are folded into one encoder matrix (the input carries
  a constant 1); the output normaliser into the means of the last layer; the log-variance bound
  ``min + softplus(max - softplus(max - raw) - min)`` and ``std * exp(logvar / 2)`` into
  ``scale = c * sqrt(1 + exp(max - min) * sigmoid(raw - max))`` (the same function), with the
  constant ``c`` folded into the horizon's noise and ``raw - max`` into the last layer.
- Block-diagonal layout (up to ``BLOCK_DIAGONAL_MAX_OUTPUTS`` outputs on CPU, and in a rollout up
  to ``BLOCK_DIAGONAL_MAX_ROWS`` rows): the latent is computed tiled once per decoder (so the mask
  gates a plain product) and the decoders run as one block-diagonal product per layer.
- Batched layout (otherwise): one ``bmm`` per layer, decoder-major ``[n, fan, R]``, each layer's
  bias folded into its matrix and each hidden layer's output carrying its own constant-1 row (a
  matrix row ``[0 ... 0 1]``), so that no layer needs a bias or a copy. The latent is gated by a
  broadcast product into ``[n, d + 1, R]``, or, for one mask for every row (the fixed mask modes),
  the mask is folded into the first layer's columns and nothing is gated. In mask mode
  ``"sample"`` a rollout draws each step's masks into that gate buffer at 8 bits an edge, ``p``
  acting as ``round(256 p) / 256`` (0 and 1 exact; ``CausalStructure.sample`` and the
  block-diagonal path keep 16 bits).
"""
from __future__ import annotations

import contextlib

import torch

from ..causal.structure import _random_bytes
from .common import ACTIVATIONS

# Up to this many outputs, inference on CPU runs the decoders as one block-diagonal matrix product
# per layer (the same numbers; fewer, larger kernels beat n tiny ones: 230 -> 140 us for the
# cartpole preset on 500 states). Beyond it the zero blocks cost more than they save.
BLOCK_DIAGONAL_MAX_OUTPUTS = 8
# The block-diagonal products multiply n - 1 zero blocks for every block they need, which pays
# while kernel launches dominate, not beyond (cartpole preset, 15-step rollout, one CPU thread,
# block-diagonal against batched: 1.36 and 1.39 ms on 500 rows, 6.0 and 5.9 on 4,000, 152 and 100
# on 64,000). Off the CPU (large batches, launches expensive) the batched layout is used at any size.
BLOCK_DIAGONAL_MAX_ROWS = 4096


def state_key(model) -> tuple:
    """What the inference caches (fused step, members apart) are keyed on: every parameter's and
    buffer's version counter, storage, device and dtype, so any change rebuilds them."""
    return tuple((t._version, t.data_ptr(), t.device, t.dtype) for t in (*model.parameters(), *model.buffers()))


def block_diagonal(model, rows: int | None) -> bool:
    """Whether inference on ``rows`` rows (``None``: any) uses the block-diagonal decoder layout."""
    return (model.state_dim <= model.BLOCK_DIAGONAL_MAX_OUTPUTS and model.weights[0].device.type == "cpu"
            and (rows is None or rows <= model.BLOCK_DIAGONAL_MAX_ROWS))


def fused_step(model, rows: int | None = None) -> "FusedStep | None":
    """The fused step in the decoder layout for ``rows`` rows on the model's device, cached per
    layout until a parameter or buffer changes; ``None`` for side-by-side members."""
    if model.members > 1:
        return None
    key = state_key(model)
    cached = model.__dict__.get("_fused")
    if cached is None or cached[0] != key:
        model.__dict__["_fused"] = cached = (key, {})
    blocked = block_diagonal(model, rows)
    if blocked not in cached[1]:
        with torch.no_grad():
            cached[1][blocked] = FusedStep(model, blocked)
    return cached[1][blocked]


def block_diagonal_decoders(model, rows: int | None = None):
    """``[(W, b)]`` per layer with ``W`` block-diagonal ``[n * fan_in, n * fan_out]``, or None where
    the layout is not used (:func:`block_diagonal`).

    Only without autograd (planning, evaluation): cached, and rebuilt when a weight changes (an
    optimiser step or ``load_state_dict`` bumps the parameters' version counters).
    """
    if torch.is_grad_enabled() or model.members > 1 or not block_diagonal(model, rows):
        return None
    key = tuple((p._version, p.data_ptr(), p.device) for p in (*model.weights, *model.biases))
    cached = model.__dict__.get("_blocks")
    if cached is None or cached[0] != key:
        with torch.no_grad():
            blocks = [(torch.block_diag(*w.unbind(0)), b.reshape(-1)) for w, b in zip(model.weights, model.biases)]
        model.__dict__["_blocks"] = cached = (key, blocks)
    return cached[1]


def fused_rollout(model, fused: "FusedStep", obs: torch.Tensor, actions: torch.Tensor, index: int) -> torch.Tensor:
    """Imagined states ``[H + 1, R, n]`` through ``fused``: ``index`` 0 steps to the sample, 1 to the mean.

    The horizon's masks are drawn in one call in the model's mask mode (``layout="rows"``), except
    in the batched layout under ``"sample"``, where each step's masks are drawn into the step's own
    gate buffer, which stays in cache (:meth:`FusedStep.sampled_gates`); then the horizon's noise.
    """
    horizon, rows = actions.shape[:2]
    per_step = not fused.blocked and model.drawn_mode == "sample"
    masks = None if per_step else model.own_masks((horizon, rows), obs.dtype, layout="rows")
    fixed = masks is not None and masks.dim() == 2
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
    with denormals_flushed(obs.device):
        for t in range(horizon):
            gate = draw() if per_step else gates if fixed else gates[t]
            fused.step(xs[t], gate, None if noise is None else noise[t], nexts[t], ws)
    return inputs[:, :n].transpose(1, 2)


def row_major_step(fused: "FusedStep", index: int):
    """``step(obs, action, mask, noise, out) -> out`` on row-major ``[R, ...]`` tensors (see
    ``CADYWorldModel.rollout_step``)."""

    def step(obs, action, mask, noise, out):
        x = torch.cat([obs.T, action.T, obs.new_ones(1, obs.shape[0])])
        noise = None if index == 1 else noise.T * fused.noise_scale
        fused.step(x, fused.gates(mask), noise, out.T, fused.workspace(obs.shape[0], obs))
        return out

    return step


@contextlib.contextmanager
def denormals_flushed(device: torch.device):
    """Flush denormal floats to zero on this CPU thread for the block, then restore the mode.

    Diverging imagined trajectories saturate the activations (SiLU of a large negative input is
    a denormal), and x86 CPUs compute on denormals many times slower (a Pusher rollout of 25 steps
    on 500 rows of an untrained model: 37.7 ms, 29.9 ms flushed). Values below 1.2e-38 become 0,
    far below anything the model resolves."""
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


class FusedStep:
    """The folded weights of a single-member :class:`CADYWorldModel` and its feature-major step
    (see the module docstring for what is folded where).

    Block-diagonal layout: every layer's bias is the last column of its matrix, and each layer
    reads a workspace buffer whose last row is a constant 1, so a layer is one ``mm`` written into
    the next layer's buffer and one in-place activation: no bias broadcast, no allocation per step
    (the buffers are made once per rollout by :meth:`workspace`)."""

    def __init__(self, model, blocked: bool) -> None:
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
