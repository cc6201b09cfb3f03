"""The TensorDict boundary shared by the Gaussian world models (CADY and the PETS baseline)."""
from __future__ import annotations

import warnings
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from .common import Normalizer, UnfittedModelWarning, as_dtype, check_finite, gaussian_nll
from .rollout import RolloutMixin

__all__ = ["GaussianWorldModel", "WorldModelBase"]


class WorldModelBase(RolloutMixin, TensorDictModuleBase):
    """The TensorDict boundary over a tensor-level ``predict`` (and ``rollout``, see
    :mod:`torchrl_cady.world_models.rollout`).

    ``forward`` reads ``obs_key``, ``action_key`` and, when the model has a ``mask_key`` and the
    tensordict holds it, an explicit causal mask; it writes the three outputs of ``predict``
    (sample, predictive mean, predictive std) under ``out_keys``. Subclasses set those attributes
    and ``in_keys`` / ``out_keys`` and implement ``predict``.
    """

    mask_key: NestedKey | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(
                f"{type(self).__name__} needs keys {missing}, the tensordict has {list(tensordict.keys(True, True))}"
            )
        obs, action = tensordict.get(self.obs_key), tensordict.get(self.action_key)
        mask = tensordict.get(self.mask_key, None) if self.mask_key is not None else None
        sample, loc, scale = self.predict(obs, action, mask)
        for key, value in zip(self.out_keys, (sample, loc, scale)):
            tensordict.set(key, value)
        return tensordict


class GaussianWorldModel(WorldModelBase):
    """Base of the world models: a Gaussian over the next state, learned as a normalised delta.

    Subclasses implement :meth:`normalized_forward`, a plain-tensor function from normalised
    inputs to the mean and bounded log-variance of the normalised delta. This class adds the
    normalisers, the tensor-level :meth:`predict` (one step), ``rollout`` (many steps: a loop
    over :meth:`predict` unless a subclass does better) and the TensorDict boundary.

    TensorDict keys (all configurable):

    - reads ``observation`` ``[..., n]``, ``action`` ``[..., p]`` and, when present and the model
      uses one, ``causal_mask`` ``[..., n + p, n]``;
    - writes ``("next", "observation")`` (a sample of the next state), ``("next",
      "observation_loc")`` (its predictive mean) and ``("next", "observation_scale")`` (its
      predictive standard deviation). Pass ``out_keys=["observation", "observation_loc",
      "observation_scale"]`` to write at the root, as torchrl's ``ModelBasedEnvBase`` expects.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        obs_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        mask_key: NestedKey | None = None,
        out_keys: Sequence[NestedKey] = (
            ("next", "observation"), ("next", "observation_loc"), ("next", "observation_scale")
        ),
        std_floor: float = 1e-5,
    ) -> None:
        super().__init__()
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.obs_key, self.action_key, self.mask_key = obs_key, action_key, mask_key
        out_keys = list(out_keys)
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must name (sample, loc, scale), got {out_keys}")
        self.in_keys = [obs_key, action_key]
        self.out_keys = out_keys
        self.input_normalizer = Normalizer(self.state_dim + self.action_dim, std_floor=std_floor)
        self.output_normalizer = Normalizer(self.state_dim, std_floor=std_floor)

    # --- to implement ---------------------------------------------------------------------------
    def normalized_forward(
        self, x: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance ``[..., n]`` of the normalised delta from normalised inputs ``[..., n + p]``."""
        raise NotImplementedError

    def bound_penalty(self) -> torch.Tensor:
        """Extra loss on learnable log-variance bounds (zero when the bounds are fixed)."""
        return self.input_normalizer.mean.new_zeros(())

    # --- data handling --------------------------------------------------------------------------
    def _check_inputs(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor | None = None) -> None:
        if obs.shape[-1:] != (self.state_dim,):
            raise ValueError(f"observation must end in dimension {self.state_dim}, got shape {list(obs.shape)}")
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(f"action must end in dimension {self.action_dim}, got shape {list(action.shape)}")
        if obs.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"observation {list(obs.shape)} and action {list(action.shape)} batch shapes differ")
        if next_obs is not None and next_obs.shape != obs.shape:
            raise ValueError(f"next observation must have the observation's shape {list(obs.shape)}, got {list(next_obs.shape)}")

    @property
    def dtype(self) -> torch.dtype:
        """The dtype the model computes in (that of its normalisers); inputs are cast to it."""
        return self.input_normalizer.mean.dtype

    def _warn_if_unfitted(self) -> None:
        # A Python flag, read without touching a tensor: free in the hot loop.
        if not self.__dict__.get("_unfitted_warned") and not (self.input_normalizer.fitted or self.output_normalizer.fitted):
            self.__dict__["_unfitted_warned"] = True
            warnings.warn(
                f"{type(self).__name__} is used with normalisers that were never fitted (identity statistics): fit it "
                "(fit_world_model) or load a fitted state dict first; silence this with "
                "warnings.filterwarnings('ignore', category=UnfittedModelWarning) where it is meant",
                UnfittedModelWarning, stacklevel=3)

    def inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The normalised model input ``[..., n + p]``."""
        self._check_inputs(obs, action)
        self._warn_if_unfitted()
        return self.input_normalizer.normalize(torch.cat([obs, action.to(obs.dtype)], -1))

    def checked_inputs(self, obs, action) -> tuple[torch.Tensor, torch.Tensor]:
        """``(obs, action)`` as the boundary takes them (see :mod:`~torchrl_cady.checks`):
        cast to :attr:`dtype`, shapes checked, NaN or inf refused with the tensor named."""
        obs, action = as_dtype("observation", obs, self.dtype), as_dtype("action", action, self.dtype)
        self._check_inputs(obs, action)
        check_finite("observation", obs)
        check_finite("action", action)
        return obs, action

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Fit input and output statistics on transitions (the delta ``next_obs - obs`` is the target)."""
        self._check_inputs(obs, action, next_obs)
        for name, t in (("observation", obs), ("action", action), ("next observation", next_obs)):
            check_finite(name, t)
        self.input_normalizer.fit(torch.cat([obs, action.to(obs.dtype)], -1))
        self.output_normalizer.fit(next_obs - obs)

    def loss(self, obs, action, next_obs, mask=None) -> torch.Tensor:
        """Mean Gaussian NLL of the normalised delta, plus the bound penalty: the training loss."""
        self._check_inputs(obs, action, next_obs)
        mean, logvar = self.normalized_forward(self.inputs(obs, action), mask)
        target = self.output_normalizer.normalize(next_obs - obs)
        if mean.dim() > target.dim():  # side-by-side members (CADY's ``members``): every one fits the target
            target = target.unsqueeze(-2)
        return gaussian_nll(mean, logvar, target).mean() + self.bound_penalty()

    # --- prediction -----------------------------------------------------------------------------
    def predict(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None, *,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step in raw units: ``(next_obs sample, predictive mean, predictive std)``, each ``[..., n]``.

        Plain tensors in and out, no TensorDict. Inputs of any real dtype are cast to the model's;
        NaN or inf in them is refused (:mod:`~torchrl_cady.checks`'s policy). Rollouts
        call :meth:`predict_unchecked`, the same step without these checks.

        Example:
            >>> from torchrl_cady.world_models import CADYWorldModel
            >>> model = CADYWorldModel(2, 1)
            >>> model.predict(torch.tensor([[0.0, float("nan")]]), torch.zeros(1, 1))
            Traceback (most recent call last):
            ...
            ValueError: observation contains 1 NaN or inf value(s) (first at flat index 1)
        """
        obs, action = self.checked_inputs(obs, action)
        return self.predict_unchecked(obs, action, mask, generator=generator)

    def predict_unchecked(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None, *, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`predict` without its casts and value checks (shapes are still checked): the step
        that rollouts and imagined envs take, where a diverging state is not an error."""
        mean, logvar = self.normalized_forward(self.inputs(obs, action), mask)
        if mean.dim() > obs.dim():  # side-by-side members [..., members, n]
            mean, logvar = self.combine_members(mean, logvar)
        out = self.output_normalizer
        loc = torch.addcmul(obs + out.mean, mean, out.std)  # obs + denormalised delta
        scale = torch.exp(0.5 * logvar).mul_(out.std)
        noise = torch.randn(mean.shape, device=mean.device, dtype=mean.dtype, generator=generator)
        return torch.addcmul(loc, scale, noise), loc, scale

    @staticmethod
    def combine_members(mean: torch.Tensor, logvar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One Gaussian ``[..., n]`` from side-by-side members' ``[..., members, n]``: their mixture's
        moment-matched mean and log-variance (a model with another rule overrides this)."""
        var = logvar.exp() + mean.square()
        mean = mean.mean(-2)
        return mean, (var.mean(-2) - mean.square()).clamp_min(torch.finfo(var.dtype).tiny).log()

    def num_parameters(self) -> int:
        """Trainable parameters (buffers such as normalisers and fixed bounds do not count)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # --- settings saved with the weights --------------------------------------------------------
    def settings(self) -> dict:
        """The construction settings a state dict must agree with to load into this model (plain
        data: str, int, float, lists). ``state_dict()`` saves them; ``load_state_dict`` refuses a
        state dict saved with other settings, naming each, before it changes anything."""
        return {}

    #: Old name -> new name of a setting renamed since state dicts were saved with it.
    _renamed_settings: dict[str, str] = {}

    def get_extra_state(self) -> dict:
        return {"settings": self.settings()}

    def set_extra_state(self, state) -> None:
        pass  # compared in _load_from_state_dict, before any tensor is copied

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        key = prefix + "_extra_state"
        if key in state_dict:
            saved, mine = dict(state_dict[key].get("settings", {})), self.settings()
            saved = {self._renamed_settings.get(k, k): v for k, v in saved.items()}
            differ = [f"{k}: {saved.get(k, '(absent)')!r} in the state dict, {mine.get(k, '(absent)')!r} in this model"
                      for k in sorted(saved.keys() | mine.keys()) if saved.get(k) != mine.get(k)]
            if differ:
                raise ValueError(f"this {type(self).__name__} was built with other settings than the state dict "
                                 f"({prefix or 'root'}): " + "; ".join(differ) + ". Build it with the state dict's settings")
        # A state dict without settings (saved before they were) is torch's "Missing key(s): ..._extra_state" when
        # strict; load_state_dict(strict=False) takes it, trusting the caller built the model as it was saved.
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
