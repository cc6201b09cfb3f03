"""A torchrl transform that writes a causal mask drawn from a :class:`CausalStructure` at every step."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Composite
from torchrl.envs.transforms import Transform

from .structure import MASK_MODES, CausalStructure

__all__ = ["CausalMaskSampler"]



class CausalMaskSampler(Transform):
    """Write a causal mask ``[*batch, n + p, n]`` (indexed ``[input, output]``) into the TensorDict.

    A fresh mask is written on every reset and every step, one per batch element, under
    ``out_key`` (declared in the observation spec). A world model that reads that key
    (:class:`~torchrl_cady.world_models.CADYWorldModel` reads ``"causal_mask"``) then uses it
    instead of drawing its own, so the transform decides which graph drives the model:

    - ``"sample"`` (default): independent Bernoulli edges from ``structure.probs``, resampled
      at every call (what CADY does internally);
    - ``"most_likely"``: the fixed most likely graph, ``probs > threshold`` (the paper's
      fixed-graph ablation);
    - ``"expected"``: ``p`` itself as soft gates (a floating ``dtype`` only);
    - ``"full"``: all edges present (the contribution model ``f^C``).

    These are :data:`~torchrl_cady.causal.MASK_MODES`, the same modes as ``CADYWorldModel(mask_mode=)``.

    The structure is shared, not copied: a structure learned later is picked up at the next
    call. It works in a ``TransformedEnv`` (e.g. around :class:`~torchrl_cady.envs.ModelEnv`),
    as a replay-buffer transform (one mask per sampled transition) and as a plain module.

    Args:
        structure: the :class:`CausalStructure` the masks come from.

    Keyword Args:
        mode: one of :data:`~torchrl_cady.causal.MASK_MODES`.
        out_key: where the mask is written. Default ``"causal_mask"``.
        dtype: ``torch.bool`` (default) or a floating dtype (0/1 values).
        threshold: edge threshold of ``"most_likely"``. Default 0.5.

    Example:
        >>> from tensordict import TensorDict
        >>> structure = CausalStructure.uniform(state_names=["x", "v"], action_names=["u"], value=0.9)
        >>> sampler = CausalMaskSampler(structure, mode="most_likely")
        >>> sampler(TensorDict(batch_size=[5]))["causal_mask"].shape
        torch.Size([5, 3, 2])
        >>> bool(sampler(TensorDict())["causal_mask"].all())
        True
    """

    def __init__(
        self,
        structure: CausalStructure,
        *,
        mode: str = "sample",
        out_key: NestedKey = "causal_mask",
        dtype: torch.dtype = torch.bool,
        threshold: float = 0.5,
    ) -> None:
        if not isinstance(structure, CausalStructure):
            raise TypeError(f"structure must be a CausalStructure, got {type(structure).__name__}")
        if mode not in MASK_MODES:
            raise ValueError(f"mode must be one of {MASK_MODES}, got {mode!r}")
        if mode == "expected" and dtype == torch.bool:
            raise ValueError("mode 'expected' writes p itself as soft gates: pass a floating dtype")
        if dtype != torch.bool and not dtype.is_floating_point:
            raise ValueError(f"dtype must be torch.bool or a floating dtype, got {dtype}")
        super().__init__(in_keys=[], out_keys=[out_key])
        self.structure, self.mode, self.dtype, self.threshold = structure, mode, dtype, float(threshold)

    @property
    def out_key(self) -> NestedKey:
        return self.out_keys[0]

    def mask(self, batch_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        """A mask ``[*batch_shape, n + p, n]`` of this transform's mode and dtype."""
        return self.structure.masks(batch_shape, mode=self.mode, dtype=self.dtype, threshold=self.threshold)

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = self.mask(tensordict.batch_size)
        if tensordict.device is not None:
            mask = mask.to(tensordict.device)
        tensordict.set(self.out_key, mask)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, *self.structure.probs.shape)
        device = observation_spec.device
        if self.dtype == torch.bool:
            spec = Binary(shape=shape, dtype=torch.bool, device=device)
        else:
            spec = Bounded(0.0, 1.0, shape=shape, dtype=self.dtype, device=device)
        observation_spec[self.out_key] = spec
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(mode={self.mode!r}, out_key={self.out_key!r}, dtype={self.dtype}, "
            f"shape={list(self.structure.probs.shape)})"
        )
