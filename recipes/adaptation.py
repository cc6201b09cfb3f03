"""``adapt.enabled``: follow a change within a planner trial (the ``adapt:`` block of base.yaml).

A :class:`~torchrl_cady.adaptation.ChangeDetector` on f^D, calibrated on the buffer's latest
transitions, scores each real transition as the collector hands it over. After an alarm, once
``adapt.window`` transitions since the change's estimated onset are in, the model is adapted on
the last ``window`` transitions: ``adapt.method=reestimate`` (CADY) refits f^C, re-estimates p
and refits f^D (:func:`~torchrl_cady.adaptation.adapt_cady`); ``finetune`` refits f^D alone
with its structure kept (the paper's Q3, and the way PETS adapts); ``detect`` only logs the
alarms. The first two change f^D in place, so
the planner, which only calls its ``rollout``, plans with the new model at its next action.
The collector waits while the model refits (``adapt/fit_seconds``); no env step is skipped.
Results: docs/adaptation.md.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from torchrl_cady.adaptation import ADAPT_FIT, ChangeDetector, adapt_cady
from torchrl_cady.world_models import fit_world_model

METHODS = ("reestimate", "finetune", "detect")
_TRANSITION_KEYS = ("observation", "action", ("next", "observation"))


def _rule(default, **rule):
    """A field of :class:`AdaptConfig` whose value the recipe's schema checks against ``rule``."""
    return field(default=default, metadata=rule)


@dataclass
class AdaptConfig:
    """The ``adapt:`` block of the recipe's config schema (``config_schema.RecipeConfig``); a run
    made before it had these defaults: adaptation off."""

    enabled: bool = False
    method: str = _rule("reestimate", choices=METHODS)
    window: int = _rule(30, low=1, integer=True)
    false_alarm_rate: float = _rule(1e-3, low=0.0, high=1.0, low_open=True, high_open=True)
    drift: float = _rule(0.5, low=0.0)
    clip: float = _rule(5.0, low=0.0, low_open=True)
    block: int = _rule(20, low=1, integer=True)
    calibration_steps: int = _rule(600, low=1, integer=True)
    epochs: int = _rule(ADAPT_FIT["epochs"], low=1, integer=True)
    lr: float = _rule(ADAPT_FIT["lr"], low=0.0, low_open=True)
    history_fraction: float = _rule(0.0, low=0.0, high=1.0, high_open=True)


def settings(cfg) -> dict:
    """The ``adapt`` block as plain values (an older config's absent keys: their defaults), with the
    rules that span keys or the model checked; the schema checks each key on its own.

    Raises:
        ValueError: naming each key that breaks a rule.
    """
    values = dataclasses.asdict(AdaptConfig(**dict(cfg.get("adapt") or {})))
    problems = []
    if values["clip"] <= values["drift"]:
        problems.append(f"adapt.clip: must be above adapt.drift ({values['drift']!r}), got {values['clip']!r}")
    if values["enabled"] and values["method"] == "reestimate" and cfg.model.name != "cady":
        problems.append(f"adapt.method: reestimate needs CADY's f^C; model {cfg.model.name!r} adapts with "
                        "adapt.method=finetune")
    if problems:
        raise ValueError("invalid adapt settings (nothing was written):\n  " + "\n  ".join(problems))
    return values


class EpisodeAdapter:
    """Watches one episode's transitions (a collector's batches, in order) and adapts ``f_d`` after an alarm.

    Transitions with a NaN or inf entry (faults of the world) are skipped: steps count the rest.

    Args:
        detector: a calibrated :class:`~torchrl_cady.adaptation.ChangeDetector` on ``f_d``.
        f_c: CADY's contribution model (``method="reestimate"``), else ``None``.
        f_d: the planner's model, changed in place.

    Keyword Args:
        method: ``"reestimate"``, ``"finetune"`` or ``"detect"`` (alarms recorded, the model kept).
        window: transitions the adaptation fits on (the last ones when it runs).
        fit: keyword arguments of the refits (``fit_world_model``'s).
        estimate: those of the structure estimate.
        history, history_fraction: older transitions mixed into the refits, and their share.
        generator: RNG of the refits.
    """

    def __init__(self, detector: ChangeDetector, f_c, f_d, *, method: str, window: int, fit: dict,
                 estimate: dict | None = None, history: TensorDictBase | None = None, history_fraction: float = 0.0,
                 generator: torch.Generator | None = None) -> None:
        if method == "reestimate" and f_c is None:
            raise ValueError("method='reestimate' needs f^C (CADY); use method='finetune'")
        self.detector, self.f_c, self.f_d = detector, f_c, f_d
        self.method, self.window, self.fit, self.estimate = method, window, fit, dict(estimate or {})
        self.history, self.history_fraction, self.generator = history, history_fraction, generator
        self.seen: list[TensorDictBase] = []
        self.steps, self.due = 0, None  # steps seen; the step count at which to adapt (None: nothing pending)
        self.alarm_steps: list[int] = []  # episode steps of the alarms (0-based)
        self.adaptations: list[dict] = []  # per adaptation: step, seconds, p after (reestimate)
        detector.reset()

    def __call__(self, batch: TensorDictBase) -> None:
        batch = batch.reshape(-1).select(*_TRANSITION_KEYS)
        finite = torch.stack([torch.isfinite(batch.get(k)).reshape(batch.numel(), -1).all(-1) for k in _TRANSITION_KEYS])
        batch = batch[finite.all(0)]  # a fault of the world (world_faults.py) says nothing about the dynamics
        if batch.numel() == 0:
            return
        out = self.detector(batch.clone())
        for t in out["change_alarm"].nonzero().flatten().tolist():
            self.alarm_steps.append(self.steps + t)
            if self.due is None:  # the window starts at the change's estimated onset
                onset = self.steps + t - int(out["change_onset"][t])
                self.due = max(self.steps + t + 1, onset + self.window)
        self.seen.append(batch)
        self.steps += batch.numel()
        if self.due is not None and self.steps >= self.due:
            if self.method == "detect":
                self.due = None
                self.detector.reset_statistic()
            else:
                self.adapt()

    @torch.enable_grad()  # the watcher may be called from a loop under no_grad
    def adapt(self) -> None:
        window = torch.cat(self.seen)[-self.window:]
        t0 = time.perf_counter()
        if self.method == "reestimate":
            result = adapt_cady(self.f_c, self.f_d, window, history=self.history, history_fraction=self.history_fraction,
                                fit=self.fit, estimate=self.estimate, generator=self.generator)
            seconds, probs = result.seconds, result.structure.probs.tolist()
        else:
            fit_world_model(self.f_d, window, fit_normalizers=False, generator=self.generator, progress=False,
                            **{**ADAPT_FIT, **self.fit})
            seconds, probs = {"fit_d": time.perf_counter() - t0}, None
        self.adaptations.append({"step": self.steps, "seconds": time.perf_counter() - t0, "phases": seconds,
                                 "probs": probs})
        self.due = None
        self.detector.reset_statistic()

    def metrics(self) -> dict:
        """``adapt/alarms``, ``adapt/adaptations`` and ``adapt/fit_seconds`` (the collector's wait) of the episode."""
        return {"adapt/alarms": len(self.alarm_steps), "adapt/adaptations": len(self.adaptations),
                "adapt/fit_seconds": sum(a["seconds"] for a in self.adaptations)}


def episode_adapter(cfg, f_c, f_d, buffer, generator: torch.Generator) -> EpisodeAdapter | None:
    """The recipe's adapter for one planner trial (``None`` unless ``adapt.enabled``), its detector
    calibrated on the buffer's last ``adapt.calibration_steps`` transitions."""
    a = settings(cfg)
    if not a["enabled"]:
        return None
    detector = ChangeDetector(f_d, false_alarm_rate=a["false_alarm_rate"], drift=a["drift"], clip=a["clip"],
                              block=min(a["block"], a["calibration_steps"]))
    detector.calibrate(buffer[max(0, len(buffer) - a["calibration_steps"]):], generator=generator)
    estimate = dict(steps=cfg.model.ig_steps, rho_min=cfg.model.rho_min, max_samples=cfg.model.ig_samples,
                    estimator=cfg.model.get("estimator", "paper")) if cfg.model.name == "cady" else None
    return EpisodeAdapter(detector, f_c if a["method"] == "reestimate" else None, f_d, method=a["method"],
                          window=a["window"], fit=dict(epochs=a["epochs"], lr=a["lr"]), estimate=estimate,
                          history=buffer[:] if a["history_fraction"] > 0 else None,
                          history_fraction=a["history_fraction"], generator=generator)
