"""A change detector on the stream of real transitions: a CUSUM test on the world model's surprise.

Conventions, said once
----------------------
- **Score.** Each transition ``(s, a, s')`` is scored by the negative log-likelihood of ``s'``
  under the model's predictive Gaussian, ``sum_i [0.5 ((s'_i - mu_i) / sigma_i)^2 + log sigma_i]``,
  standardised by the mean and standard deviation of the same score on in-distribution data
  (:meth:`ChangeDetector.calibrate`) and clipped above at ``clip``. The NLL is the quantity the
  model was fitted to minimise, so a change anywhere in the dynamics the model predicts raises
  it, and its own in-distribution spread gives the scale.
- **Test.** One-sided CUSUM: ``S_t = max(0, S_{t-1} + z_t - drift)``, an alarm when
  ``S_t > threshold``, after which ``S`` restarts from 0. The change's onset is estimated as
  the first step of the excursion that ended in the alarm (the classical CUSUM estimate).
- **Threshold from a false-alarm rate.** :func:`cusum_threshold` calibrates it on the model's
  own in-distribution scores: it runs the test on block-bootstrap resamples of them (blocks keep
  the scores' serial correlation) and takes the smallest threshold whose average run length to a
  false alarm is at least ``1 / false_alarm_rate`` steps, i.e. at most ``false_alarm_rate``
  false alarms per step on data like the calibration data.
- **State.** Running statistic, alarm flag, steps since the alarm and counters are registered
  buffers, so the detector checkpoints and resumes with ``state_dict``.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_cady.world_models import as_transitions

__all__ = ["ChangeDetector", "cusum_threshold", "transition_nll"]


def _check_rate(false_alarm_rate: float) -> float:
    if isinstance(false_alarm_rate, bool) or not isinstance(false_alarm_rate, (int, float)) or not (
            0.0 < false_alarm_rate < 1.0):
        raise ValueError(f"false_alarm_rate must lie in (0, 1) (false alarms per step), got {false_alarm_rate!r}")
    return float(false_alarm_rate)


def _check_positive(name: str, value, *, integer: bool = False, zero: bool = False) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (value >= 0 if zero else value > 0) and (not integer or int(value) == value)
    if not ok:
        kind = "an integer" if integer else "a finite number"
        raise ValueError(f"{name} must be {kind} {'>= 0' if zero else '> 0'}, got {value!r}")
    return int(value) if integer else float(value)


def _check_scores(scores: torch.Tensor, what: str) -> torch.Tensor:
    scores = torch.as_tensor(scores, dtype=torch.float32).reshape(-1)
    bad = ~torch.isfinite(scores)
    if bad.any():
        raise ValueError(f"{what} contain {int(bad.sum())} NaN or inf value(s) (first at step "
                         f"{int(bad.nonzero()[0])}): check the transitions scored")
    return scores


@torch.no_grad()
def transition_nll(model, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood ``[...]`` of ``next_obs`` under ``model``'s predictive Gaussian.

    ``sum_i [0.5 ((s'_i - mu_i) / sigma_i)^2 + log sigma_i]`` (constants dropped) in raw units,
    with ``mu`` and ``sigma`` from ``model.predict``.

    Args:
        model: a Gaussian world model (:class:`~torchrl_cady.world_models.CADYWorldModel`, PETS).
        obs, action, next_obs: ``[..., n]``, ``[..., p]``, ``[..., n]``.

    Returns:
        the score per transition, a float tensor ``[...]``.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> model = CADYWorldModel(2, 1)
        >>> model.fit_normalizers(torch.zeros(4, 2), torch.zeros(4, 1), torch.ones(4, 2))
        >>> transition_nll(model, torch.zeros(3, 2), torch.zeros(3, 1), torch.zeros(3, 2)).shape
        torch.Size([3])
    """
    _, loc, scale = model.predict(obs, action)
    next_obs = next_obs.to(loc)
    return (0.5 * ((next_obs - loc) / scale).square() + scale.log()).sum(-1)


def _cusum(z: torch.Tensor, drift: float, statistic: torch.Tensor) -> torch.Tensor:
    """The CUSUM path without alarms (``[streams, steps]``), started from ``statistic`` ``[streams]``."""
    path = torch.empty_like(z)
    s = statistic.clone()
    for t in range(z.shape[-1]):
        s = (s + z[..., t] - drift).clamp_min_(0.0)
        path[..., t] = s
    return path


def cusum_threshold(
    scores: torch.Tensor,
    false_alarm_rate: float,
    *,
    drift: float = 0.5,
    block: int = 20,
    streams: int = 32,
    generator: torch.Generator | None = None,
) -> float:
    """The CUSUM threshold that gives ``false_alarm_rate`` false alarms per step on ``scores``.

    The test runs on ``streams`` block-bootstrap series drawn from ``scores`` (blocks of
    ``block`` consecutive scores, so serial correlation stays), each ``ceil(20 / rate)`` steps
    long; the average run length to a first alarm, ``ARL(h)``, is read off each series' running
    maximum for every threshold ``h`` at once, and the smallest ``h`` with
    ``ARL(h) >= 1 / false_alarm_rate`` is returned (a series that never alarms counts its full
    length, which underestimates ``ARL`` and errs towards fewer false alarms). After an alarm
    the statistic restarts, so by renewal the false alarms per step are ``1 / ARL``.

    Args:
        scores: standardised in-distribution scores, in time order ``[T]`` (``T >= block``).
        false_alarm_rate: false alarms per step, in ``(0, 1)``.

    Keyword Args:
        drift: the CUSUM allowance subtracted from every score.
        block: block length of the bootstrap.
        streams: bootstrap series.
        generator: RNG of the bootstrap.

    Returns:
        the threshold ``h``.

    Raises:
        ValueError: a rate outside ``(0, 1)``, NaN scores, fewer scores than ``block``.

    Example:
        >>> z = torch.randn(5000, generator=torch.Generator().manual_seed(0))
        >>> h = cusum_threshold(z, 1e-3, drift=0.5, block=1, generator=torch.Generator().manual_seed(0))
        >>> 4.8 < h < 5.6  # Siegmund's approximation for N(0, 1) scores gives 5.07
        True
    """
    rate = _check_rate(false_alarm_rate)
    drift = _check_positive("drift", drift, zero=True)
    block = _check_positive("block", block, integer=True)
    streams = _check_positive("streams", streams, integer=True)
    scores = _check_scores(scores, "calibration scores")
    if scores.numel() < block:
        raise ValueError(f"cusum_threshold needs at least block={block} scores, got {scores.numel()}")
    steps = math.ceil(20.0 / rate)
    blocks = math.ceil(steps / block)
    starts = torch.randint(0, scores.numel() - block + 1, (streams, blocks), generator=generator)
    z = scores[starts.unsqueeze(-1) + torch.arange(block)].reshape(streams, -1)[:, :steps]
    running_max = _cusum(z, drift, z.new_zeros(streams)).cummax(-1).values  # sorted per series

    def arl(h: float) -> float:  # first step with S > h, counted from 1; ``steps`` when never
        first = torch.searchsorted(running_max, torch.full((streams, 1), h), right=True).squeeze(-1) + 1
        return first.clamp_max(steps).float().mean().item()

    target = 1.0 / rate
    low, high = 0.0, max(running_max[:, -1].max().item(), 1e-6)
    if arl(high) < target:  # no series long enough to tell; the largest statistic seen bounds it from below
        return high
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if arl(mid) < target else (low, mid)
    return high


class ChangeDetector(TensorDictModuleBase):
    """CUSUM on a world model's standardised surprise at each real transition; raises an alarm.

    A TensorDict-in, TensorDict-out module over one stream of transitions in time order (a
    collector's batch ``[T]``, or one transition ``[]``): it reads ``observation``, ``action``
    and ``("next", "observation")`` and writes per step ``change_score`` (the standardised
    score), ``change_statistic`` (the CUSUM statistic after the step), ``change_alarm``
    (``True`` at an alarm) and ``change_onset`` (at an alarm, the estimated onset in steps
    before it; ``-1`` elsewhere). Call :meth:`calibrate` on in-distribution transitions first (it sets
    the standardisation and the threshold), and :meth:`reset` at an episode's start.

    Buffers (saved by ``state_dict``): ``score_mean``, ``score_std``, ``threshold``,
    ``statistic``, ``excursion`` (steps since the statistic was last 0), ``alarmed`` (any alarm
    since :meth:`reset`), ``steps_since_alarm`` (``-1``: none), ``onset_steps_ago`` (the last
    alarm's estimated change onset, in steps before the alarm), ``alarms`` and ``steps``
    (counters since :meth:`reset`).

    Args:
        model: the world model whose surprise is scored (``f^D``); it may be refitted in place,
            after which :meth:`calibrate` may be called again. Not part of the detector's state.
            ``None``: a test on raw scores only (:meth:`calibrate_scores`, :meth:`update`).

    Keyword Args:
        false_alarm_rate: false alarms per step on in-distribution data, in ``(0, 1)``. Default
            ``1e-3`` (one per 1,000 steps).
        drift: the CUSUM allowance, in standard deviations of the score. Default 0.5 (tuned to
            a shift of one standard deviation).
        clip: upper clip of the standardised score, so one outlier cannot raise an alarm alone
            (``threshold / (clip - drift)`` steps at least). Default 5.
        block: block length of the calibration bootstrap (:func:`cusum_threshold`). Default 20.
        obs_key, action_key, next_obs_key: the transition's keys.
        prefix: the written keys are ``prefix + "_score"``, ``"_statistic"``, ``"_alarm"``, ``"_onset"``.
            Default ``"change"``.

    Raises:
        ValueError: a rate outside ``(0, 1)``; a negative drift; a clip not above the drift;
            NaN or inf scores (at :meth:`calibrate` or in a stream); a stream that is not
            ``[]`` or ``[T]``; use before :meth:`calibrate`.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cady.world_models import CADYWorldModel, fit_world_model
        >>> g = torch.Generator().manual_seed(0)
        >>> obs, act = torch.randn(400, 2, generator=g), torch.randn(400, 1, generator=g)
        >>> data = TensorDict({"observation": obs, "action": act,
        ...                    ("next", "observation"): obs + 0.1 * act}, [400])
        >>> model = CADYWorldModel(2, 1)
        >>> _ = fit_world_model(model, data, epochs=5, progress=False, generator=g)
        >>> detector = ChangeDetector(model, false_alarm_rate=1e-2)
        >>> _ = detector.calibrate(data, generator=g)
        >>> changed = data.clone().set(("next", "observation"), obs - 0.3 * act)  # the gain reversed
        >>> out = detector(changed[:50])
        >>> bool(detector.alarmed), out["change_alarm"].shape
        (True, torch.Size([50]))
    """

    def __init__(
        self,
        model,
        *,
        false_alarm_rate: float = 1e-3,
        drift: float = 0.5,
        clip: float = 5.0,
        block: int = 20,
        obs_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_obs_key: NestedKey = ("next", "observation"),
        prefix: str = "change",
    ) -> None:
        super().__init__()
        self.false_alarm_rate = _check_rate(false_alarm_rate)
        self.drift = _check_positive("drift", drift, zero=True)
        self.clip = _check_positive("clip", clip)
        if self.clip <= self.drift:
            raise ValueError(f"clip ({clip}) must exceed drift ({drift}): no score could then raise the statistic")
        self.block = _check_positive("block", block, integer=True)
        object.__setattr__(self, "model", model)  # not a submodule: the model's weights are not the detector's state
        self.obs_key, self.action_key, self.next_obs_key = obs_key, action_key, next_obs_key
        self.in_keys = [obs_key, action_key, next_obs_key]
        self.out_keys = [f"{prefix}_score", f"{prefix}_statistic", f"{prefix}_alarm", f"{prefix}_onset"]
        for name, value, dtype in (
                ("score_mean", 0.0, torch.float32), ("score_std", 1.0, torch.float32),
                ("threshold", float("nan"), torch.float32), ("statistic", 0.0, torch.float32),
                ("excursion", 0, torch.int64), ("alarmed", False, torch.bool), ("steps_since_alarm", -1, torch.int64),
                ("onset_steps_ago", -1, torch.int64), ("alarms", 0, torch.int64), ("steps", 0, torch.int64)):
            self.register_buffer(name, torch.tensor(value, dtype=dtype))

    # --- calibration ----------------------------------------------------------------------------
    def raw_scores(self, data) -> torch.Tensor:
        """The unstandardised score :func:`transition_nll` of each transition of ``data`` ``[T]``."""
        if self.model is None:
            raise RuntimeError("this ChangeDetector has no model to score transitions with: build it with one "
                               "(or feed raw scores to update)")
        obs, action, next_obs = as_transitions(data, obs_key=self.obs_key, action_key=self.action_key,
                                               next_obs_key=self.next_obs_key)
        return transition_nll(self.model, obs, action, next_obs).float().cpu()

    def calibrate(self, data, *, streams: int = 32, generator: torch.Generator | None = None) -> float:
        """Set the standardisation and the threshold from in-distribution transitions ``data``
        (time-ordered, e.g. an unchanged episode); resets the test. Returns the threshold.

        Data the model was fitted on scores lower than new data from the same system, so
        in-sample calibration errs towards more false alarms than the rate says.
        """
        return self.calibrate_scores(self.raw_scores(data), streams=streams, generator=generator)

    def calibrate_scores(self, raw: torch.Tensor, *, streams: int = 32, generator: torch.Generator | None = None) -> float:
        """:meth:`calibrate` from raw in-distribution scores ``[T]`` in time order."""
        raw = _check_scores(raw, "calibration scores")
        if raw.numel() < max(self.block, 2):
            raise ValueError(f"calibration needs at least max(block, 2) = {max(self.block, 2)} transitions, "
                             f"got {raw.numel()}")
        self.score_mean.fill_(raw.mean())
        self.score_std.fill_(raw.std().clamp_min(1e-6))
        z = self.standardise(raw)
        self.threshold.fill_(cusum_threshold(z, self.false_alarm_rate, drift=self.drift, block=self.block,
                                             streams=streams, generator=generator))
        self.reset()
        return self.threshold.item()

    def reset(self) -> None:
        """Start a new stream: statistic, alarm state and counters to zero (calibration kept)."""
        for name, value in (("statistic", 0), ("excursion", 0), ("alarmed", False), ("steps_since_alarm", -1),
                            ("onset_steps_ago", -1), ("alarms", 0), ("steps", 0)):
            getattr(self, name).fill_(value)

    def reset_statistic(self) -> None:
        """Restart the test from 0 (e.g. after the model was adapted), keeping alarms and counters."""
        self.statistic.zero_()
        self.excursion.zero_()

    # --- the test -------------------------------------------------------------------------------
    def standardise(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw scores to the standardised, clipped ``z`` the test adds up."""
        return ((raw - self.score_mean.cpu()) / self.score_std.cpu()).clamp_max(self.clip)

    @torch.no_grad()
    def update(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Run the test over raw scores ``[T]`` in time order; returns ``(z, statistic, alarm,
        onset)``, each ``[T]``: ``onset`` is, at an alarm, the estimated change onset in steps
        before that step (``-1`` elsewhere). The plain-tensor step under :meth:`forward`."""
        if not torch.isfinite(self.threshold):
            raise RuntimeError("the detector has no threshold yet: call calibrate(in-distribution data) first")
        z = self.standardise(_check_scores(raw, "change scores"))
        statistic, alarm = torch.empty_like(z), torch.zeros(z.shape, dtype=torch.bool)
        onsets = torch.full(z.shape, -1, dtype=torch.int64)
        s, excursion, h = self.statistic.item(), int(self.excursion), self.threshold.item()
        since, onset, alarms = int(self.steps_since_alarm), int(self.onset_steps_ago), int(self.alarms)
        for t, value in enumerate(z.tolist()):
            s = max(0.0, s + value - self.drift)
            excursion = excursion + 1 if s > 0 else 0
            since = since + 1 if since >= 0 else since
            if s > h:
                alarm[t], alarms, since, onset = True, alarms + 1, 0, excursion - 1
                onsets[t] = onset
                s, excursion = 0.0, 0
            statistic[t] = s
        self.statistic.fill_(s)
        self.excursion.fill_(excursion)
        self.steps_since_alarm.fill_(since)
        self.onset_steps_ago.fill_(onset)
        self.alarms.fill_(alarms)
        self.alarmed.fill_(alarms > 0)
        self.steps.add_(z.numel())
        return z, statistic, alarm, onsets

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1:
            raise ValueError(f"ChangeDetector follows one stream in time order: batch size [] or [T], got "
                             f"{list(tensordict.batch_size)} (one detector per env)")
        flat = tensordict.reshape(-1)
        device = flat.device
        for key, value in zip(self.out_keys, self.update(self.raw_scores(flat))):
            tensordict.set(key, value.to(device).reshape(tensordict.batch_size))
        return tensordict

    def extra_repr(self) -> str:
        return (f"false_alarm_rate={self.false_alarm_rate}, drift={self.drift}, clip={self.clip}, "
                f"threshold={self.threshold.item():.3g}")
