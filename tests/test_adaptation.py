"""The change detector on streams with a known change point, and the online re-estimation on a
system whose graph changes."""
import math
import statistics

import pytest
import torch
from tensordict import TensorDict

from torchrl_cady import CADYWorldModel, CausalStructure, fit_cady, fit_world_model
from torchrl_cady.adaptation import ChangeDetector, adapt_cady, cusum_threshold, window_with_history

NAMES = dict(state_names=["x", "v"], action_names=["u"])


def stream(steps: int, change_at: int | None, shift: float, generator: torch.Generator) -> torch.Tensor:
    """N(0, 1) scores, ``+ shift`` from ``change_at`` on (a mean change of ``shift`` standard deviations)."""
    z = torch.randn(steps, generator=generator)
    if change_at is not None:
        z[change_at:] += shift
    return z


def calibrated(rate: float, seed: int = 0, **kwargs) -> ChangeDetector:
    detector = ChangeDetector(None, false_alarm_rate=rate, **kwargs)
    g = torch.Generator().manual_seed(seed)
    detector.calibrate_scores(torch.randn(20_000, generator=g), generator=g)
    return detector


def test_threshold_matches_the_gaussian_arl_approximation():
    # Siegmund's approximation of CUSUM's in-control ARL for N(0, 1) scores and drift k = 0.5:
    # ARL(h) = 2 (exp(b) - b - 1), b = h + 1.166; ARL 1,000 at h = 5.07, 5,000 at h = 6.67
    for rate, h in ((1e-3, 5.07), (2e-4, 6.67)):
        g = torch.Generator().manual_seed(0)
        found = cusum_threshold(torch.randn(20_000, generator=g), rate, drift=0.5, block=1, generator=g)
        assert found == pytest.approx(h, abs=0.25)


@pytest.mark.parametrize("rate", [1e-2, 1e-3])
def test_false_alarms_per_step_are_the_rate_set(rate):
    detector = calibrated(rate, block=1)
    g = torch.Generator().manual_seed(1)
    steps = round(200 / rate)  # about 200 false alarms expected
    detector.update(stream(steps, None, 0.0, g))
    measured = detector.alarms.item() / steps
    assert 0.6 * rate <= measured <= 1.4 * rate, measured


def test_delay_after_a_one_sigma_shift_is_short_and_before_it_alarms_are_rare():
    detector = calibrated(1e-3, block=1)
    g = torch.Generator().manual_seed(2)
    delays, early = [], 0
    for _ in range(40):
        detector.reset()
        _, _, alarm, _ = detector.update(stream(700, 500, 1.0, g))
        early += int(alarm[:500].sum())
        after = alarm[500:].nonzero()
        delays.append(int(after[0]) + 1 if after.numel() else math.inf)
        assert detector.alarmed == bool(alarm.any())
    # CUSUM with drift 0.5 and h = 5.1 on a one-sigma shift: about 10 steps (Siegmund: ARL1 = 10.5)
    assert 5 <= statistics.median(delays) <= 16, delays
    assert early <= 80  # 40 x 500 steps at 1e-3: 20 expected
    assert max(delays) < 60


def test_the_onset_estimate_is_the_change_point():
    detector = calibrated(1e-3, block=1)
    g = torch.Generator().manual_seed(5)
    errors = []
    for _ in range(20):
        detector.reset()
        _, _, alarm, onset = detector.update(stream(700, 500, 2.0, g))
        t = int(alarm[500:].nonzero()[0]) + 500
        errors.append(t - int(onset[t]) - 500)
    assert len(errors) == 20 and statistics.median(abs(e) for e in errors) <= 2, errors


def test_a_single_outlier_cannot_raise_an_alarm_alone():
    detector = calibrated(1e-3, block=1)
    z = torch.zeros(50)
    z[10] = 1e6  # clipped to 5 standard deviations
    _, statistic, alarm, _ = detector.update(z)
    assert not alarm.any() and statistic.max().item() == pytest.approx(4.5)


def test_state_round_trips_through_state_dict():
    g = torch.Generator().manual_seed(3)
    z = stream(600, 300, 1.0, g)
    whole = calibrated(1e-3)
    _, stat_whole, alarm_whole, _ = whole.update(z)
    first = calibrated(1e-3)
    first.update(z[:320])
    second = ChangeDetector(None, false_alarm_rate=1e-3)
    second.load_state_dict(first.state_dict())
    _, stat_rest, alarm_rest, _ = second.update(z[320:])
    torch.testing.assert_close(stat_rest, stat_whole[320:])
    assert torch.equal(alarm_rest, alarm_whole[320:])
    assert second.alarms == whole.alarms and second.steps_since_alarm == whole.steps_since_alarm
    assert set(first.state_dict()) >= {"statistic", "alarmed", "steps_since_alarm", "threshold", "onset_steps_ago"}


@pytest.mark.parametrize("kwargs, match", [
    (dict(false_alarm_rate=0.0), r"false_alarm_rate must lie in \(0, 1\)"),
    (dict(false_alarm_rate=1.0), r"false_alarm_rate must lie in \(0, 1\)"),
    (dict(false_alarm_rate=float("nan")), r"false_alarm_rate must lie in \(0, 1\)"),
    (dict(drift=-0.1), "drift must be"),
    (dict(drift=1.0, clip=0.5), "clip .* must exceed drift"),
    (dict(block=0), "block must be an integer"),
])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ChangeDetector(None, **kwargs)


def test_nan_scores_and_an_uncalibrated_detector_are_refused():
    detector = ChangeDetector(None)
    with pytest.raises(RuntimeError, match="call calibrate"):
        detector.update(torch.zeros(3))
    with pytest.raises(ValueError, match="calibration scores contain 1 NaN"):
        detector.calibrate_scores(torch.tensor([0.0, float("nan"), *range(30)]))
    detector = calibrated(1e-2)
    with pytest.raises(ValueError, match=r"change scores contain 1 NaN or inf value\(s\) \(first at step 2\)"):
        detector.update(torch.tensor([0.0, 1.0, float("nan")]))


# --- on a real model ---------------------------------------------------------------------------
def linear_system(n: int, gain: float, generator: torch.Generator, u_moves_v: float = 0.1) -> TensorDict:
    """x' = x + 0.1 gain u;  v' = v + 0.1 x + u_moves_v gain u; noise 0.01."""
    obs, act = torch.randn(n, 2, generator=generator), torch.randn(n, 1, generator=generator)
    delta = torch.cat([0.1 * gain * act, 0.1 * obs[:, :1] + u_moves_v * gain * act], -1)
    next_obs = obs + delta + 0.01 * torch.randn(n, 2, generator=generator)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): next_obs}, [n])


@pytest.fixture(scope="module")
def fitted_model():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    model = CADYWorldModel(**NAMES)
    fit_world_model(model, linear_system(512, 1.0, g), epochs=12, progress=False, generator=g)
    return model


def test_detector_on_a_model_alarms_after_a_gain_change_in_a_collector_sized_batch(fitted_model):
    g = torch.Generator().manual_seed(4)
    detector = ChangeDetector(fitted_model, false_alarm_rate=1e-3)
    detector.calibrate(linear_system(1000, 1.0, g), generator=g)
    change = 150
    episode = torch.cat([linear_system(change, 1.0, g), linear_system(150, 0.5, g)])  # the actuator halved
    out = torch.cat([detector(chunk) for chunk in episode.split(25)])  # a collector's batches
    alarms = out["change_alarm"].nonzero().flatten()
    assert (alarms < change).sum() <= 1 and alarms[alarms >= change][0] < change + 30, alarms
    assert out["change_score"][change:].mean() > out["change_score"][:change].mean() + 1.0


def test_detector_refuses_a_batch_of_streams_and_nan_transitions(fitted_model):
    detector = ChangeDetector(fitted_model)
    data = linear_system(64, 1.0, torch.Generator().manual_seed(0))
    detector.calibrate(data)
    with pytest.raises(ValueError, match="one stream in time order"):
        detector(data.reshape(8, 8))
    data["next", "observation"][3, 0] = float("nan")
    with pytest.raises(ValueError, match="next observation contains 1 NaN"):
        detector(data)


# --- online re-estimation ----------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_removed_edge_p_falls_and_the_planners_model_changes_in_place(seed):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    f_c = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES))
    f_d = CADYWorldModel(**NAMES)
    estimate = dict(estimator="noise_floor")
    before = fit_cady(f_c, f_d, linear_system(256, 1.0, g), fit=dict(epochs=8), estimate=estimate, generator=g)
    u_v = (2, 1)  # input u, output v
    assert before.structure.probs[u_v] > 0.8
    window = linear_system(64, 1.0, g, u_moves_v=0.0)  # the edge u -> v removed
    obs, actions = window["observation"][:4], window["action"][:4].expand(3, 4, 1)  # [H, R, p]
    rolled_before = f_d.rollout(obs, actions, propagation="mean")
    after = adapt_cady(f_c, f_d, window, estimate=estimate, generator=g)
    assert after.structure.probs[u_v] < 0.1
    assert after.structure.probs[0, 1] > 0.5 and after.structure.probs[2, 0] > 0.9  # x -> v and u -> x stay
    assert torch.equal(f_d.structure.probs, after.structure.probs)
    assert not torch.allclose(f_d.rollout(obs, actions, propagation="mean"), rolled_before)


def test_history_is_mixed_in_at_its_share_and_bad_windows_are_refused():
    g = torch.Generator().manual_seed(0)
    window, history = linear_system(30, 1.0, g), linear_system(500, 1.0, g)
    assert window_with_history(window, history, 0.0) is window
    assert window_with_history(window, history, 0.5, generator=g).numel() == 60
    with pytest.raises(ValueError, match=r"history_fraction must lie in \[0, 1\)"):
        window_with_history(window, history, 1.0)
    f_c = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES))
    with pytest.raises(ValueError, match="the window holds no transitions"):
        adapt_cady(f_c, CADYWorldModel(**NAMES), window[:0])
    with pytest.raises(ValueError, match="estimator='shadow'"):
        adapt_cady(f_c, CADYWorldModel(**NAMES), window, estimate=dict(estimator="shadow"))
