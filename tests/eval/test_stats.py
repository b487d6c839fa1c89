"""Evaluation statistics: Wilson intervals, the paired sign test, F_ref, grasp labels, endpoint error."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats as sst

from hapticwam.eval.stats import (chunk_endpoint, endpoint_error, force_reference, grasp_label, grasp_labels,
                                  paired_sign_test, wilson_interval, wilson_interval_percent)


# --- Wilson --------------------------------------------------------------------------------------

@pytest.mark.parametrize("k,n,lo,hi", [(19, 20, 76.4, 99.1), (17, 20, 64.0, 94.8), (5, 10, 23.7, 76.3)])
def test_wilson_matches_paper_intervals(k, n, lo, hi):
    a, b = wilson_interval_percent(k, n)
    assert abs(a - lo) <= 0.05 and abs(b - hi) <= 0.05          # the paper's one-decimal rounding
    fa, fb = wilson_interval(k, n)
    assert 0.0 <= fa < k / n < fb <= 1.0                           # fractions, not percent
    assert (round(100 * fa, 1), round(100 * fb, 1)) == (lo, hi)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 200), frac=st.floats(0, 1), conf=st.sampled_from([0.8, 0.9, 0.95, 0.99]))
def test_wilson_agrees_with_scipy_binomtest(n, frac, conf):
    k = int(round(frac * n))
    ci = sst.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    lo, hi = wilson_interval(k, n, conf)
    assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)


def test_wilson_edges_and_errors():
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    for k, n in [(0, 0), (1, -2), (-1, 5), (6, 5), (1.5, 4)]:
        with pytest.raises(ValueError):
            wilson_interval(k, n)
    with pytest.raises(ValueError):
        wilson_interval(1, 2, confidence=1.0)


# --- sign test -------------------------------------------------------------------------------------

def test_sign_test_five_positive_none_negative():
    r = paired_sign_test([3, 3, 3, 3, 3, 2, 3], [1, 0, 2, 1, 0, 2, 3])
    assert (r.n_pos, r.n_neg, r.n_ties) == (5, 0, 2)
    assert r.p_value == pytest.approx(0.0625)                      # 2 * 0.5**5


def test_sign_test_hand_computation_and_scipy():
    a = [3, 2, 1, 0, 3, 3, 2, 1, 3, 0, 2]
    b = [1, 2, 3, 0, 2, 0, 1, 1, 0, 1, 0]
    r = paired_sign_test(a, b)
    assert (r.n_pos, r.n_neg, r.n_ties) == (6, 2, 3) and r.n_shared == 11
    # two-sided exact: 2 * P(X <= 2), X ~ Bin(8, 1/2)
    hand = 2 * sum(math.comb(8, i) for i in range(3)) / 2 ** 8
    assert r.p_value == pytest.approx(hand) == pytest.approx(sst.binomtest(6, 8, 0.5).pvalue)
    assert paired_sign_test(b, a).p_value == pytest.approx(hand)
    # the paper's other sign-test values reachable with its trial counts
    assert paired_sign_test([3] * 4, [0] * 4).p_value == pytest.approx(0.125)
    assert paired_sign_test([3, 3, 3, 3, 0, 0], [0] * 4 + [3, 3]).p_value == pytest.approx(0.6875)


def test_sign_test_dicts_align_on_common_seeds():
    a = {101: 3, 102: 3, 103: 0, 104: 3, 999: 0}
    b = {104: 1, 103: 0, 102: 2, 101: 1, 500: 3}
    r = paired_sign_test(a, b)
    assert (r.n_pos, r.n_neg, r.n_ties) == (3, 0, 1)
    assert r.p_value == pytest.approx(0.25)


def test_sign_test_all_ties_and_errors():
    assert paired_sign_test([2, 3], [2, 3]).p_value == 1.0
    with pytest.raises(ValueError, match="equal length"):
        paired_sign_test([3, 2], [3])
    with pytest.raises(ValueError, match="share no seed"):
        paired_sign_test({1: 3}, {2: 3})
    with pytest.raises(ValueError, match="outcome levels"):
        paired_sign_test([4], [0])
    with pytest.raises(TypeError):
        paired_sign_test({1: 3}, [3])


# --- F_ref and labels --------------------------------------------------------------------------------

def test_force_reference_hand_example():
    assert force_reference([10.0, 12.0, 14.0]) == pytest.approx(12.0 + 3 * 2.0)   # sample sd = 2
    x = np.random.default_rng(0).normal(12, 2, 40)
    assert force_reference(x) == pytest.approx(x.mean() + 3 * x.std(ddof=1))
    with pytest.raises(ValueError):
        force_reference([5.0])
    with pytest.raises(ValueError):
        force_reference([5.0, float("nan")])


def _row(task="waffles", level=3, peak=12.0, cracked=False, **kw):
    return dict(task=task, outcome_level=level, pinch_peak_n=peak, cracked=cracked, **kw)


def test_grasp_labels_follow_the_paper_rule():
    f_ref = 20.0
    rows = [
        _row(peak=25.0),                                   # exceedance on a placement: over
        _row(level=2, peak=21.0),                          # exceedance on a dropped lift: over
        _row(peak=20.0),                                   # at F_ref, not above: clean
        _row(level=1, peak=6.0),                           # held but no lift: under
        _row(level=0, peak=3.0),                           # contact signal from the pinch peak: under
        _row(level=0, peak=0.0),                           # never touched: clean
        _row(level=0, peak=0.0, touched=True),             # touched flag wins: under
        _row(level=0, peak=3.0, touched=False),            # touched flag wins: clean
        _row(level=2, peak=10.0),                          # lifted, then dropped: clean
        _row(task="egg", level=3, peak=40.0),              # egg above F_ref but intact: clean
        _row(task="egg", level=2, peak=30.0, cracked=True),  # cracked egg: over
        _row(task="egg", level=1, peak=5.0, cracked="False"),  # CSV-style flag: under
        _row(task="carton", level=1, peak=22.0),           # over wins over under
    ]
    assert grasp_labels(rows, f_ref) == ["over_grasp", "over_grasp", "clean", "under_grasp", "under_grasp", "clean",
                                         "under_grasp", "clean", "clean", "clean", "over_grasp", "under_grasp",
                                         "over_grasp"]
    assert grasp_label(rows[0], 30.0) == "clean"


# --- endpoint error ------------------------------------------------------------------------------------

def test_endpoint_error_and_no_move_reference():
    demo = np.array([[0.3, 0.0, 0.1], [0.2, 0.1, 0.05]])
    pred = demo + np.array([[0.003, 0.004, 0.0], [0.0, 0.0, -0.01]])       # 5 mm and 10 mm off
    start = demo - np.array([[0.0, 0.0, 0.02], [0.0, 0.04, 0.0]])           # 20 mm and 40 mm away
    e = endpoint_error(pred, demo, start)
    assert e.mean_mm == pytest.approx(7.5) and e.no_move_mm == pytest.approx(30.0) and e.n == 2
    np.testing.assert_allclose(e.errors_mm, [5.0, 10.0])
    assert endpoint_error(start, demo, start).mean_mm == pytest.approx(e.no_move_mm)
    assert endpoint_error(pred, demo).no_move_mm is None
    with pytest.raises(ValueError):
        endpoint_error(pred[:, :2], demo[:, :2])
    with pytest.raises(ValueError):
        endpoint_error(pred, demo, start[:1])


def test_chunk_endpoint_sums_position_deltas():
    start = np.zeros((2, 3))
    chunk = np.zeros((2, 16, 7))
    chunk[0, :, 0] = 0.001                      # 16 mm along x
    chunk[1, :, 2] = -0.0005                    # 8 mm down
    chunk[:, :, 6] = 0.08                       # aperture column is ignored
    np.testing.assert_allclose(chunk_endpoint(start, chunk), [[0.016, 0, 0], [0, 0, -0.008]])
    with pytest.raises(ValueError):
        chunk_endpoint(start, chunk[:, :, :2])
