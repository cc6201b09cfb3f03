"""A distribution over bipartite causal graphs from (state, action) at t to the state at t + 1.

Every mask and probability matrix in this project is indexed ``[..., input, output]``: rows are
the inputs (the ``n`` state variables, then the ``p`` action variables) and columns are the ``n``
next-state variables (more precisely, their deltas). Entry ``[i, j]`` is the probability that
input ``i`` is a parent of output ``j``; edges are independent Bernoulli variables.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

__all__ = ["CausalStructure", "MASK_MODES", "auroc"]

#: How masks are drawn from a structure (:meth:`CausalStructure.masks`), the one place that says so:
#: ``"sample"``, a fresh ``M ~ Bernoulli(p)`` per mask (the paper); ``"most_likely"``, the fixed
#: graph ``p > threshold``; ``"expected"``, ``p`` itself as soft gates (floating dtypes only);
#: ``"full"``, every edge (the contribution model ``f^C``).
MASK_MODES = ("sample", "most_likely", "expected", "full")


def _random_bytes(device: torch.device, generator: torch.Generator | None):
    """A source ``draw(count) -> int8 [count]`` of uniformly random bytes, seeded once from torch's
    generator (so torch.manual_seed, or ``generator``, fixes every draw). On CPU one numpy PCG64:
    torch's CPU generator (mt19937) took 4-7 ns per 64-bit word on the development machine, PCG64
    about 2 ns (67,500 words: 280-495 us against 129 us). Elsewhere torch's generator on the device."""
    if device.type != "cpu":
        def draw_on_device(count: int) -> torch.Tensor:
            words = torch.empty((count + 7) // 8, dtype=torch.int64, device=device)
            return words.random_(-(2**63), None, generator=generator).view(torch.int8)[:count]

        return draw_on_device
    words = np.random.PCG64(int(torch.randint(0, 2**63 - 1, (), generator=generator))).random_raw

    def draw(count: int) -> torch.Tensor:
        if count == 0:  # (numpy's empty array comes with a stride torch cannot reinterpret)
            return torch.empty(0, dtype=torch.int8)
        return torch.from_numpy(words((count + 7) // 8).view(np.int8))[:count]

    return draw


def _random_words(count: int, device: torch.device, generator: torch.Generator | None) -> torch.Tensor:
    """``count`` uniformly random int64 words (64 random bits each) from a fresh :func:`_random_bytes`
    source: one draw per call, as :meth:`CausalStructure.sample` makes (a loop that draws many
    times keeps one source instead: reseeding costs about 15 us a draw)."""
    return _random_bytes(device, generator)(8 * count).view(torch.int64)


def _as_names(names: Sequence[str] | int, prefix: str) -> tuple[str, ...]:
    if isinstance(names, int):
        if names < 0:
            raise ValueError(f"the number of {prefix} variables must be >= 0, got {names}")
        return tuple(f"{prefix}{i}" for i in range(names))
    names = tuple(str(n) for n in names)
    if len(set(names)) != len(names):
        raise ValueError(f"variable names must be unique, got {names}")
    return names


def auroc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the ROC curve of ``scores`` for the boolean ``labels`` (ties count one half).

    This is the Mann-Whitney statistic: the probability that a random positive scores above a
    random negative.

    Args:
        scores: any shape; flattened.
        labels: boolean, same shape as ``scores``.

    Example:
        >>> auroc(torch.tensor([0.9, 0.8, 0.1]), torch.tensor([True, False, False]))
        1.0
    """
    scores = scores.detach().flatten().double()
    labels = labels.detach().flatten().bool()
    if scores.shape != labels.shape:
        raise ValueError(f"scores and labels differ in size: {scores.numel()} vs {labels.numel()}")
    pos, neg = scores[labels], scores[~labels]
    if pos.numel() == 0 or neg.numel() == 0:
        raise ValueError("AUROC needs at least one positive and one negative label")
    greater = (pos[:, None] > neg[None, :]).double().sum()
    ties = (pos[:, None] == neg[None, :]).double().sum()
    return float((greater + 0.5 * ties) / (pos.numel() * neg.numel()))


class CausalStructure(nn.Module):
    """Independent Bernoulli edge probabilities ``p`` of shape ``[n + p, n]``, with variable names.

    A module so that ``state_dict()`` / ``load_state_dict()`` carry the probabilities (a buffer)
    and the names (extra state), and so that ``.to(device)`` moves it with its world model.

    Args:
        probs: ``[n_inputs, n_outputs]`` probabilities in [0, 1], rows = state then action
            variables, columns = next-state variables.

    Keyword Args:
        state_names: the ``n`` state names (or ``n``, giving ``s0, s1, ...``).
        action_names: the ``p`` action names (or ``p``, giving ``a0, a1, ...``).

    Example:
        >>> s = CausalStructure.uniform(state_names=["x", "v"], action_names=["u"])
        >>> s.sample((7, 3)).shape
        torch.Size([7, 3, 3, 2])
        >>> s.most_likely().sum().item()  # 0.5 is not above the 0.5 threshold
        0
    """

    def __init__(
        self,
        probs: torch.Tensor,
        *,
        state_names: Sequence[str] | int,
        action_names: Sequence[str] | int,
    ) -> None:
        super().__init__()
        self.state_names = _as_names(state_names, "s")
        self.action_names = _as_names(action_names, "a")
        shared = sorted(set(self.state_names) & set(self.action_names))
        if shared:
            raise ValueError(f"a variable name must be a state or an action, not both: {shared} name both")
        self.register_buffer("probs", self._check(torch.as_tensor(probs)))

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def uniform(cls, *, state_names, action_names, value: float = 0.5) -> "CausalStructure":
        """Every edge with the same probability; ``value=0.5`` is the paper's initial structure."""
        n, p = len(_as_names(state_names, "s")), len(_as_names(action_names, "a"))
        return cls(torch.full((n + p, n), float(value)), state_names=state_names, action_names=action_names)

    @classmethod
    def full(cls, *, state_names, action_names) -> "CausalStructure":
        """All edges present with probability one: the fully wired contribution model f^C."""
        return cls.uniform(state_names=state_names, action_names=action_names, value=1.0)

    @classmethod
    def from_adjacency(cls, adjacency: torch.Tensor, *, state_names, action_names) -> "CausalStructure":
        """A deterministic structure from a known boolean ``[n + p, n]`` adjacency (a ground truth)."""
        return cls(torch.as_tensor(adjacency).bool().float(), state_names=state_names, action_names=action_names)

    def _check(self, probs: torch.Tensor) -> torch.Tensor:
        if not torch.is_floating_point(probs):
            probs = probs.float()
        expected = (self.n_inputs, self.n_outputs)
        if probs.dim() != 2 or tuple(probs.shape) != expected:
            raise ValueError(
                f"edge probabilities must have shape [n_states + n_actions, n_states] = {list(expected)} "
                f"for states {self.state_names} and actions {self.action_names}, got {list(probs.shape)}"
            )
        if not torch.isfinite(probs).all():
            raise ValueError("edge probabilities contain NaN or inf")
        if (probs < 0).any() or (probs > 1).any():
            raise ValueError(
                f"edge probabilities must lie in [0, 1], got values in "
                f"[{probs.min().item():.4g}, {probs.max().item():.4g}]"
            )
        return probs.detach().clone()

    def set_probs(self, probs: "torch.Tensor | CausalStructure") -> None:
        """Replace the probabilities in place, keeping device and dtype.

        ``probs`` is a ``[n + p, n]`` tensor (shape, range and NaN checked) or another
        :class:`CausalStructure`, whose variable names must also be this one's, in order.

        Example:
            >>> s = CausalStructure.uniform(state_names=["x"], action_names=["u"])
            >>> s.set_probs(CausalStructure.full(state_names=["y"], action_names=["u"]))
            Traceback (most recent call last):
            ...
            ValueError: the structure's variables ('y', 'u') are not this structure's ('x', 'u')
        """
        if isinstance(probs, CausalStructure):
            if probs.input_names != self.input_names or probs.n_states != self.n_states:
                raise ValueError(f"the structure's variables {probs.input_names} are not this structure's {self.input_names}")
            probs = probs.probs
        self.probs.copy_(self._check(torch.as_tensor(probs)).to(self.probs))

    # --- shape and names ------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def n_inputs(self) -> int:
        return self.n_states + self.n_actions

    @property
    def n_outputs(self) -> int:
        return self.n_states

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.state_names + self.action_names

    # --- sampling -------------------------------------------------------------------------------
    #: Bits of resolution of an edge draw. A mask edge is ``u < p`` for a ``u`` of this many random bits, so
    #: ``p`` acts as ``round(p * 2**16) / 2**16`` (exactly 0 and 1 where ``p`` is; otherwise within
    #: 8e-6). Four edges share one 64-bit random integer: measured 3-5x faster than one float
    #: uniform per edge (150,000 edges: 0.14 ms against 0.46-0.75 ms on one CPU thread), before
    #: the CPU's words came from numpy's PCG64 (see ``_random_words``). (The fused rollout of a
    #: many-output :class:`~torchrl_cady.world_models.CADYWorldModel` draws its own masks at 8 bits.)
    EDGE_BITS = 16

    def sample(
        self, batch_shape: Sequence[int] | torch.Size = (), *, generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.bool, layout: str = "mask", out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Masks ``[*batch_shape, n + p, n]``, every one drawn independently, in one call.

        Boolean by default; a floating ``dtype`` gives 0/1 masks of that dtype directly (the
        comparison writes into the output, no conversion: what planners use). Each edge is
        Bernoulli(p) at :attr:`EDGE_BITS` bits of resolution.

        ``layout`` is the memory order, never the indexing (always ``[..., input, output]``):
        ``"mask"``, each mask output-major in memory (a transposed view of ``[n, n + p]``, the order
        in which a decoder reads its column); ``"rows"``, the last batch dimension innermost (a
        view of ``[*batch_shape[:-1], n, n + p, batch_shape[-1]]``: one row per rollout, the
        layout the feature-major fused step of :class:`~torchrl_cady.world_models.CADYWorldModel`
        reads). Call ``.contiguous()`` for a plain layout. ``out``: a tensor of that shape, dtype
        and layout (e.g. a previous draw) to draw into, so that a loop allocates nothing.

        Example:
            >>> s = CausalStructure(torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]]), state_names=2, action_names=1)
            >>> masks = s.sample((1000,), layout="rows")
            >>> masks.shape, masks[:, 0].all(0).tolist(), masks[:, 2].any(0).tolist()
            (torch.Size([1000, 3, 2]), [True, False], [False, True])
        """
        floating = dtype.is_floating_point
        if not floating and dtype != torch.bool:
            raise ValueError(f"masks are bool or floating point, got dtype {dtype}")
        if layout not in ("mask", "rows"):
            raise ValueError(f"layout must be 'mask' or 'rows', got {layout!r}")
        batch_shape = tuple(batch_shape)
        n_out, n_in = self.n_outputs, self.n_inputs
        threshold = self._thresholds()  # [n, n + p]
        if layout == "rows" and batch_shape:
            shape = (*batch_shape[:-1], n_out, n_in, batch_shape[-1])
            threshold = threshold.unsqueeze(-1)
        else:
            shape = (*batch_shape, n_out, n_in)
        numel = torch.Size(shape).numel()
        bits = _random_words((numel + 3) // 4, self.probs.device, generator).view(torch.int16)[:numel].view(shape)
        if layout == "rows" and batch_shape:
            last = len(shape) - 1
            order = (*range(last - 2), last, last - 1, last - 2)  # its own inverse
        else:
            order = (*range(len(shape) - 2), len(shape) - 1, len(shape) - 2)
        if out is None:
            target = torch.empty(shape, dtype=dtype, device=self.probs.device)
        else:
            target = out.permute(*order)
            if tuple(target.shape) != shape or not target.is_contiguous() or out.dtype != dtype:
                raise ValueError(f"out must be a {dtype} mask batch [*batch_shape, n + p, n] in layout {layout!r}")
        return torch.lt(bits, threshold, out=target).permute(*order)

    def _thresholds(self) -> torch.Tensor:
        """``round(p * 2**16) - 2**15`` ``[n, n + p]`` (output-major), which a signed 16-bit uniform
        ``u`` stays below with probability ``p``: on CPU int16 where every value fits, else int32
        (some ``p`` rounds to 1); int32 on other devices, so that no draw waits for the device.
        Cached per change of ``probs``."""
        key = (self.probs._version, self.probs.data_ptr(), self.probs.device)
        cached = self.__dict__.get("_threshold_cache")
        if cached is None or cached[0] != key:
            scale = 2 ** self.EDGE_BITS
            threshold = (self.probs.T.double() * scale).round().sub_(scale // 2).to(torch.int32).contiguous()
            if threshold.device.type == "cpu" and int(threshold.max()) < scale // 2:
                threshold = threshold.to(torch.int16)
            self.__dict__["_threshold_cache"] = cached = (key, threshold)
        return cached[1]

    def masks(
        self, batch_shape: Sequence[int] | torch.Size = (), *, mode: str = "sample", dtype: torch.dtype = torch.bool,
        threshold: float = 0.5, expand: bool = True, layout: str = "mask",
    ) -> torch.Tensor:
        """Masks ``[*batch_shape, n + p, n]`` in one of the :data:`MASK_MODES`.

        ``"sample"`` is :meth:`sample` (with its ``layout``). The other modes are the same mask for every batch element:
        with ``expand=False`` it is returned once, ``[n + p, n]``, for the caller to broadcast (no
        copy per element, what a rollout wants); otherwise expanded to the batch shape.

        Example:
            >>> s = CausalStructure(torch.tensor([[0.9, 0.2], [0.6, 0.0], [0.3, 0.8]]), state_names=2, action_names=1)
            >>> s.masks(mode="most_likely").int().tolist()
            [[1, 0], [1, 0], [0, 1]]
            >>> s.masks((4,), mode="expected", dtype=torch.float32, expand=False).shape
            torch.Size([3, 2])
        """
        if mode not in MASK_MODES:
            raise ValueError(f"mask mode must be one of {MASK_MODES}, got {mode!r}")
        if dtype != torch.bool and not dtype.is_floating_point:
            raise ValueError(f"masks are bool or floating point, got dtype {dtype}")
        if mode == "sample":
            return self.sample(batch_shape, dtype=dtype, layout=layout)
        if mode == "expected":
            if dtype == torch.bool:
                raise ValueError("mask mode 'expected' gates with p itself: it needs a floating dtype, not bool")
            mask = self.probs.to(dtype)
        elif mode == "most_likely":
            mask = self.most_likely(threshold).to(dtype)
        else:
            mask = torch.ones(self.probs.shape, dtype=dtype, device=self.probs.device)
        return mask.expand(*batch_shape, *mask.shape).clone() if expand else mask

    def most_likely(self, threshold: float = 0.5) -> torch.Tensor:
        """The single most likely graph: the edges with probability above ``threshold``."""
        if not 0.0 <= threshold <= 1.0:  # also NaN, which would silently give the empty graph
            raise ValueError(f"threshold must lie in [0, 1], got {threshold}")
        return self.probs > threshold

    # --- metrics against a known truth ----------------------------------------------------------
    def _truth(self, truth: torch.Tensor) -> torch.Tensor:
        truth = torch.as_tensor(truth).to(self.probs.device).bool()
        if truth.shape != self.probs.shape:
            raise ValueError(f"truth has shape {list(truth.shape)}, expected {list(self.probs.shape)}")
        return truth

    def auroc(self, truth: torch.Tensor, edges: torch.Tensor | None = None) -> float:
        """AUROC of the probabilities as scores for the true edges; ``edges`` restricts to a subset.

        Args:
            truth: boolean ``[n + p, n]`` true adjacency.
            edges: optional boolean ``[n + p, n]``; only the entries where it is True are scored.
        """
        truth = self._truth(truth)
        keep = torch.ones_like(truth) if edges is None else self._truth(edges)
        return auroc(self.probs[keep], truth[keep])

    def shd(self, truth: torch.Tensor, threshold: float = 0.5) -> int:
        """Structural Hamming distance of the most likely graph to ``truth`` (bipartite: no reversals)."""
        return int((self.most_likely(threshold) != self._truth(truth)).sum())

    def precision_recall(self, truth: torch.Tensor, threshold: float = 0.5) -> tuple[float, float]:
        """Precision and recall of the most likely graph; an empty prediction has precision 1."""
        truth = self._truth(truth)
        pred = self.most_likely(threshold)
        tp = (pred & truth).sum().item()
        precision = tp / pred.sum().item() if pred.any() else 1.0
        recall = tp / truth.sum().item() if truth.any() else 1.0
        return precision, recall

    # --- persistence and display ----------------------------------------------------------------
    def get_extra_state(self):
        return {"state_names": list(self.state_names), "action_names": list(self.action_names)}

    def set_extra_state(self, state) -> None:
        state_names, action_names = tuple(state["state_names"]), tuple(state["action_names"])
        if (state_names, action_names) != (self.state_names, self.action_names):
            raise ValueError(
                f"checkpoint names {state_names + action_names} do not match this structure's {self.input_names}"
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "probs"
        if key in state_dict:
            self._check(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def __repr__(self) -> str:
        width = max(6, *(len(n) for n in self.input_names + self.state_names)) + 1
        head = "input \\ d".ljust(width) + "".join(("d" + n).rjust(width + 1) for n in self.state_names)
        rows = [
            name.ljust(width) + "".join(f"{v:>{width + 1}.3f}" for v in self.probs[i].tolist())
            for i, name in enumerate(self.input_names)
        ]
        return f"{type(self).__name__}(p[input, output])\n" + "\n".join([head, *rows])

    def plot(self, path: str | Path | None = None, *, truth: torch.Tensor | None = None, title: str | None = None):
        """A heatmap of ``p`` (and of ``truth`` beside it when given); saves a PNG when ``path`` is set.

        Returns the matplotlib figure (closed after saving when ``path`` is given).
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        panels = [("learned p", self.probs.detach().cpu())]
        if truth is not None:
            panels.append(("true graph", self._truth(truth).float().cpu()))
        size = (1.2 + 1.1 * self.n_outputs * len(panels) + 1.5, 1.0 + 0.5 * self.n_inputs)
        fig, axes = plt.subplots(1, len(panels), figsize=size)
        axes = [axes] if len(panels) == 1 else list(axes)
        for ax, (name, mat) in zip(axes, panels):
            im = ax.imshow(mat.numpy(), vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
            ax.set_xticks(range(self.n_outputs), [f"d{n}" for n in self.state_names], rotation=45, ha="right")
            ax.set_yticks(range(self.n_inputs), self.input_names)
            ax.set_xlabel("output (next-state delta)")
            ax.set_title(name)
            for i in range(mat.shape[0]):
                for j in range(mat.shape[1]):
                    ax.text(j, i, f"{mat[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if mat[i, j] < 0.6 else "black")
        axes[0].set_ylabel("input (state, action)")
        fig.colorbar(im, ax=axes, fraction=0.05)
        if title:
            fig.suptitle(title)
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=120, bbox_inches="tight")
            plt.close(fig)
        return fig
