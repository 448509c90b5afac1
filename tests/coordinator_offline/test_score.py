"""PJM Manual 12 performance score: constructed responses, the hour-end and low-variance rules, a loop reference."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coordinator.score import PerformanceScore, hourly_scores, performance_score, resample

STEP, W, K = 10.0, 30, 30  # 10-s samples, 5-min window, 5-min max shift (in samples)


def regd_like(n: int, seed: int = 0) -> np.ndarray:
    """Random levels held 20 s, smoothed by a 3-sample moving average, clipped to [−1, 1]."""
    rng = np.random.default_rng(seed)
    levels = np.repeat(rng.uniform(-1.2, 1.2, n // 2 + 3), 2)[: n + 2]
    return np.clip(np.convolve(levels, np.ones(3) / 3, mode="valid")[:n], -1.0, 1.0)


def reference(signal, response, step=STEP, w=W, K=K, low_std=0.01):
    """Slow, explicit loops over windows and shifts with np.corrcoef and np.polyfit."""
    n, m = len(signal), len(response)
    t = np.arange(w) * step
    acc, dly, shift = [], [], []
    for i in range(n - w + 1):
        sw = signal[i:i + w]
        best = None
        for k in range(K + 1):
            if i + k + w > m:
                break
            rw = response[i + k:i + k + w]
            if np.std(sw) < low_std:
                c = 1.0 - abs(np.polyfit(t, sw, 1)[0] * w * step - np.polyfit(t, rw, 1)[0] * w * step)
                c = min(max(c, 0.0), 1.0)
            elif np.std(rw) < 1e-12 or np.std(sw) < 1e-12:
                c = 0.0
            else:
                c = np.corrcoef(sw, rw)[0, 1]
            d = abs(k * step - K * step) / (K * step)
            if best is None or c + d > best[0] + best[1]:
                best = (c, d, k * step)
        acc.append(best[0])
        dly.append(best[1])
        shift.append(best[2])
    return np.array(acc), np.array(dly), np.array(shift)


# Seed of the delayed-response cases. Chance correlations of a 5-min window of this signal with a
# shifted copy of itself are often above 0.6 + k/30, in which case the combined search rightly picks
# a wrong shift k < 12 (about half the seeds do this somewhere in 2 h). This seed is one where the
# true 2-min lag is identifiable, which test_delay_seed_makes_the_lag_identifiable checks directly.
LAG_SEED = 7


def delayed(n: int, lag: int, tail: int, seed: int = LAG_SEED):
    """Signal of n samples and response[j] = signal[j − lag] with true history before and ``tail`` after."""
    x = regd_like(lag + n + tail, seed)
    return x[lag:lag + n], x[: n + tail]


def test_test_signal_is_not_low_variance_and_decorrelates_fast():
    # Preconditions the delay tests rely on: no window triggers the slope rule, and a 10-s
    # misalignment costs more correlation than the 1/30 delay score it gains.
    s = regd_like(400)
    win = np.lib.stride_tricks.sliding_window_view(s, W)
    assert win.std(axis=1).min() > 0.1
    assert max(np.corrcoef(a[:-1], a[1:])[0, 1] for a in win) < 0.95


def test_delay_seed_makes_the_lag_identifiable():
    # for every window i and every shift k < 12: corr(signal window, response at shift k) + d(k)
    # stays below the 1 + 0.6 of the true lag, with margin
    n = 720
    s, r = delayed(n, 12, K)
    margin = min(
        0.6 + k / K - np.corrcoef(s[i:i + W], r[i + k:i + k + W])[0, 1] for i in range(n - W + 1) for k in range(12)
    )
    assert margin > 0.05


def test_perfect_response_scores_one():
    s = regd_like(360)
    sc = performance_score(s, s)
    for v in (sc.composite, sc.accuracy, sc.delay, sc.precision):
        assert v == pytest.approx(1.0, abs=1e-9)
    assert sc.passed and sc.n_windows == 360 - W + 1 and sc.mean_shift_s == 0.0


def test_two_minute_delay_scores_delay_point_six():
    s, r = delayed(360, 12, K)
    sc = performance_score(s, r)
    assert np.all(sc.window_shift_s == 120.0)
    assert sc.delay == pytest.approx(0.6, abs=1e-12)
    assert sc.accuracy == pytest.approx(1.0, abs=1e-9)
    assert sc.mean_shift_s == 120.0
    # precision compares the unshifted response: the 2-min lag counts as error, the tail is unused
    raw = 1 - np.mean(np.abs(r[:360] - s)) / np.mean(np.abs(s))
    assert raw < 0 and sc.precision == 0.0  # clipped to [0, 1]


@pytest.mark.parametrize("level", [0.0, 0.3])
def test_constant_response_has_zero_accuracy(level):
    s = regd_like(360, seed=3)
    sc = performance_score(s, np.full(360, level))
    assert sc.n_low_variance == 0
    assert sc.accuracy == 0.0
    assert sc.delay == 1.0  # all shifts tie at correlation 0; ties go to shift 0
    assert np.all(np.isfinite(sc.window_accuracy))
    assert not sc.passed


def test_noisy_response_accuracy_below_one_and_precision_reduced():
    s, r = delayed(360, 0, K, seed=4)  # response continues 5 min past the hour
    noise = np.random.default_rng(5).normal(0, 0.05, r.size)
    sc = performance_score(s, r + noise)
    assert 0.97 < sc.accuracy < 1.0
    assert sc.delay == pytest.approx(1.0)
    # precision uses the hour only, unshifted: exactly 1 − mean|noise| / mean|signal|
    assert sc.precision == pytest.approx(1 - np.mean(np.abs(noise[:360])) / np.mean(np.abs(s)), abs=1e-12)
    assert sc.precision < 0.95


def saturated_case(seed: int = 6):
    """RegD-like hour with the signal pinned at +1.0 on samples [150, 210) (10 min)."""
    s = regd_like(360, seed)
    s[150:210] = 1.0
    return s


def test_low_variance_rule_flat_ripple_vs_ramp():
    s = saturated_case()
    ripple = s + 0.005 * np.sin(np.arange(360) * 2 * np.pi / 4)  # 40-s ripple, no trend
    ramp = s.copy()
    ramp[150:210] = np.linspace(0.4, 1.0, 60)
    sc_ripple, sc_ramp = performance_score(s, ripple), performance_score(s, ramp)
    flat = slice(150, 181)  # windows lying wholly inside the saturated stretch
    assert sc_ripple.n_low_variance >= 31 and sc_ripple.n_low_variance == sc_ramp.n_low_variance
    win = np.lib.stride_tricks.sliding_window_view(s, W)
    assert sc_ripple.n_low_variance == int(np.sum(win.std(axis=1) < 0.01))
    assert np.all(sc_ripple.window_accuracy[flat] > 0.98)
    # ramp slope: 0.6 over 59 samples = 0.305 per 30-sample window; signal slope 0
    expected = 1.0 - 0.6 / 59 * W
    assert sc_ramp.window_accuracy[150] == pytest.approx(expected, abs=1e-9)
    # later windows can shift past the ramp's end and find a better slope match, but stay below
    assert np.all(sc_ramp.window_accuracy[flat] < 0.96)
    assert sc_ramp.window_accuracy[flat].mean() < sc_ripple.window_accuracy[flat].mean() - 0.2
    # without the rule, the flat windows' correlation is 0 (constant signal), never NaN
    sc_off = performance_score(s, ripple, low_variance_std=0.0)
    assert sc_off.n_low_variance == 0 and np.all(sc_off.window_accuracy[flat] == 0.0)


@pytest.mark.parametrize("a, low", [(0.0099, True), (0.0101, False)])
def test_low_variance_threshold_is_population_std_in_normalised_units(a, low):
    # a ±a square wave has population std exactly a in every even-length window (sample std 1.017 a,
    # so a = 0.0099 separates the two definitions)
    s = 0.5 + a * (-1.0) ** np.arange(360)
    sc = performance_score(s, s)
    assert sc.n_low_variance == (sc.n_windows if low else 0)
    assert sc.accuracy == pytest.approx(1.0, abs=1e-9)


def test_hour_end_searches_only_available_shifts():
    n = 360
    s, r = delayed(n, 12, 0)
    sc = performance_score(s, r)
    assert all(np.isfinite(v) for v in sc.as_dict().values())
    i = np.arange(sc.n_windows)
    available = (n - W - i) * STEP  # largest shift with response data for window i
    assert np.all(sc.window_shift_s <= available)
    assert sc.window_shift_s[-1] == 0.0
    # windows with the true lag reachable still find it; the tail-fed score finds it everywhere
    assert np.all(sc.window_shift_s[available >= 120] == 120.0)
    assert np.any(sc.window_shift_s < 120.0)
    assert 0.6 < sc.delay and sc.accuracy < 1.0
    assert np.all(performance_score(*delayed(n, 12, K)).window_shift_s == 120.0)


def test_ties_go_to_the_smallest_shift():
    # 3-sample window, one shift: shift 0 sees a constant response (0 + 1), shift 1 a perfect copy
    # (1 + 0); the totals are exactly equal and the rule keeps shift 0
    sc = performance_score([0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 3.0], window=30.0, max_shift=10.0)
    assert sc.window_shift_s.tolist() == [0.0] and sc.accuracy == 0.0 and sc.delay == 1.0


@pytest.mark.parametrize("a, passed", [(0.26, True), (0.24, False)])
def test_pass_flag_at_075(a, passed):
    # a scaled copy a·r: accuracy 1, delay 1, precision a, so composite = (2 + a) / 3 crosses 0.75 at a = 0.25
    s = regd_like(360, seed=7)
    sc = performance_score(s, a * s)
    assert sc.n_low_variance == 0
    assert sc.precision == pytest.approx(a, abs=1e-12) and sc.composite == pytest.approx((2 + a) / 3, abs=1e-9)
    assert sc.passed is passed
    assert performance_score(s, a * s, pass_threshold=sc.composite).passed  # ≥, not >
    zero = performance_score(s, np.zeros(360))
    assert zero.composite == pytest.approx(1 / 3) and not zero.passed  # accuracy 0, delay 1, precision 0


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(signal=np.zeros((2, 180)), response=np.zeros(360)), "signal"),
        (dict(signal=np.zeros(360), response=np.r_[np.zeros(359), np.nan]), "response"),
        (dict(signal=np.zeros(360), response=np.zeros(359)), "response"),
        (dict(signal=np.zeros(20), response=np.zeros(20)), "signal"),
        (dict(signal=np.zeros(360), response=np.zeros(360), step=0.0), "step"),
        (dict(signal=np.zeros(360), response=np.zeros(360), window=305.0), "window"),
        (dict(signal=np.zeros(360), response=np.zeros(360), max_shift=15.0), "max_shift"),
        (dict(signal=np.zeros(360), response=np.zeros(360), max_shift=0.0), "max_shift"),
    ],
)
def test_validation_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        performance_score(**kwargs)


def test_hourly_scores_splits_hours_and_passes_the_tail():
    s, r = delayed(720, 12, 0)
    scores = hourly_scores(s, r)
    assert len(scores) == 2 and all(isinstance(x, PerformanceScore) for x in scores)
    # hour 1 sees 5 min of hour 2's response, so every window finds the lag; hour 2 has no tail
    assert np.all(scores[0].window_shift_s == 120.0)
    assert scores[1].window_shift_s[-1] == 0.0
    assert scores[1].composite == pytest.approx(performance_score(s[360:], r[360:]).composite, abs=1e-15)
    assert len(hourly_scores(np.r_[s, s[:100]], np.r_[r, r[:100]])) == 2  # partial hour dropped
    with pytest.raises(ValueError, match="signal"):
        hourly_scores(s[:300], r[:300])


@pytest.mark.parametrize("seed", [10, 11])
def test_matches_loop_reference(seed):
    rng = np.random.default_rng(seed)
    s = saturated_case(seed)  # exercises both the correlation and the slope branch
    r = np.r_[np.zeros(7), s, s[:20]][: 360 + 20] * rng.uniform(0.6, 1.0) + rng.normal(0, 0.08, 380)
    r[300:] = 0.25  # a constant stretch at the hour end: zero-variance response windows
    sc = performance_score(s, r)
    acc, dly, shift = reference(s, r)
    assert sc.n_low_variance > 0
    np.testing.assert_allclose(sc.window_accuracy, acc, atol=1e-9)
    np.testing.assert_allclose(sc.window_delay, dly, atol=1e-9)
    np.testing.assert_array_equal(sc.window_shift_s, shift)
    assert sc.accuracy == pytest.approx(acc.mean(), abs=1e-12)


def test_as_dict_is_plain_json():
    d = performance_score(regd_like(360), regd_like(360, 1)).as_dict()
    assert set(d) == {"accuracy", "delay", "precision", "composite", "passed", "n_windows",
                      "n_low_variance", "mean_shift_s"}
    assert all(type(v) in (float, int, bool) for v in d.values())
    json.dumps(d)


def test_resample_means_hold_and_errors():
    t = np.array([0.0, 3.0, 9.9, 10.0, 31.0, 45.0])
    x = np.array([1.0, 2.0, 3.0, 10.0, 7.0, 8.0])
    # [0,10): 1,2,3 -> 2; [10,20): 10; [20,30): empty -> hold 10; [30,40): 7; [40,50): 8
    np.testing.assert_allclose(resample(t, x, 0.0, 50.0), [2.0, 10.0, 10.0, 7.0, 8.0])
    # samples before t0 are excluded from means but feed the hold
    np.testing.assert_allclose(resample(t, x, 5.0, 35.0), [6.5, 10.0, 7.0])
    with pytest.raises(ValueError, match="no sample"):
        resample(t, x, -10.0, 20.0)  # [-10, 0) is empty and nothing precedes it
    with pytest.raises(ValueError, match="sorted"):
        resample(t[::-1], x, 0.0, 50.0)
    with pytest.raises(ValueError, match="t1"):
        resample(t, x, 10.0, 10.0)


def test_resample_matches_loop_on_a_large_series():
    rng = np.random.default_rng(12)
    t = np.sort(rng.uniform(0, 200, 80))
    t = np.r_[0.0, t[(t < 50) | (t >= 70)]]  # two empty intervals, [50, 60) and [60, 70)
    x = rng.normal(size=t.size)
    ref = []
    for k in range(20):
        sel = (t >= 10 * k) & (t < 10 * (k + 1))
        ref.append(x[sel].mean() if sel.any() else x[t < 10 * k][-1])
    np.testing.assert_allclose(resample(t, x, 0.0, 200.0), ref, atol=1e-12)
    t_big = np.sort(rng.uniform(0, 36_000, 1_000_000))
    x_big = rng.normal(size=t_big.size)
    t_big[0] = 0.0
    out = resample(t_big, x_big, 0.0, 36_000.0)
    assert out.shape == (3600,) and np.all(np.isfinite(out))
    assert abs(out[17] - x_big[(t_big >= 170) & (t_big < 180)].mean()) < 1e-12
