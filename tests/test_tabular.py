"""Exact bisimulation metric on finite MDPs and Theorem 1 (docs/method.md §3)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from cadiff_torchrl.metrics.tabular import (
    bisimulation_metric,
    policy_evaluation,
    transport_cost,
    value_iteration,
)


def _linprog_transport(a: np.ndarray, b: np.ndarray, cost: np.ndarray) -> float:
    n, m = cost.shape
    eq = np.zeros((n + m, n * m))
    for i in range(n):
        eq[i, i * m : (i + 1) * m] = 1
    for j in range(m):
        eq[n + j, j::m] = 1
    res = linprog(cost.ravel(), A_eq=eq[:-1], b_eq=np.r_[a, b][:-1], bounds=(0, None))
    return float(res.fun)


def _random_mdp(rng: np.random.Generator, n: int, n_actions: int, distributional: bool):
    P = rng.dirichlet(np.full(n, 0.5), size=(n, n_actions))
    if not distributional:
        return P, rng.random((n, n_actions)), None
    support = np.sort(rng.normal(size=3))
    return P, rng.dirichlet(np.ones(3), size=(n, n_actions)), support


def test_transport_cost_matches_linear_programming():
    rng = np.random.default_rng(0)
    for trial in range(60):
        n, m = rng.integers(1, 9, size=2)
        a, b = rng.dirichlet(np.full(n, 0.5)), rng.dirichlet(np.full(m, 0.5))
        cost = rng.normal(size=(n, m)) if trial % 2 else rng.random((n, m))
        # HiGHS' default feasibility tolerance is 1e-7.
        assert transport_cost(a, b, cost) == pytest.approx(_linprog_transport(a, b, cost), abs=1e-6)


def test_deterministic_chain_has_closed_form_metric():
    # Two absorbing states with rewards 1 and 0: d = c_r / (1 - c_s).
    P = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    d = bisimulation_metric(P, np.array([[1.0], [0.0]]), c_r=0.3, c_s=0.6, tol=1e-10)
    assert d[0, 1] == pytest.approx(0.3 / 0.4, abs=1e-9)


def test_metric_is_zero_on_bisimilar_states_and_positive_otherwise():
    # States 0 and 1: reward 0.5 then state 2; state 2 absorbing reward 0; state 3 absorbing 1.
    P = np.zeros((4, 2, 4))
    P[0, :, 2] = P[1, :, 2] = P[2, :, 2] = P[3, :, 3] = 1.0
    R = np.array([[0.5, 0.5], [0.5, 0.5], [0.0, 0.0], [1.0, 1.0]])
    d = bisimulation_metric(P, R, c_r=0.4, c_s=0.5)
    assert d[0, 1] == pytest.approx(0.0, abs=1e-12)
    off = d[~np.eye(4, dtype=bool)].reshape(4, 3)
    assert (np.delete(off, 0, axis=1)[0] > 0.1).all()
    assert d[2, 3] == pytest.approx(0.4 / 0.5, abs=1e-7)


def test_metric_converges_to_same_fixed_point_from_any_start():
    rng = np.random.default_rng(1)
    P, R, _ = _random_mdp(rng, 4, 2, distributional=False)
    ref = bisimulation_metric(P, R, c_r=0.3, c_s=0.6, tol=1e-9)
    for scale in (0.0, 5.0):
        init = scale * rng.random((4, 4))  # not even a metric
        d = bisimulation_metric(P, R, c_r=0.3, c_s=0.6, tol=1e-9, init=init)
        np.testing.assert_allclose(d, ref, atol=1e-8)
    assert np.allclose(ref, ref.T) and np.all(np.diag(ref) == 0)


def test_metric_is_a_fixed_point_with_order_two():
    rng = np.random.default_rng(2)
    P, R, _ = _random_mdp(rng, 3, 2, distributional=False)
    d = bisimulation_metric(P, R, c_r=0.3, c_s=0.5, p=2, tol=1e-10)
    for i in range(3):
        for j in range(3):
            terms = [
                0.3 * abs(R[i, a] - R[j, a])
                + 0.5 * _linprog_transport(P[i, a], P[j, a], d**2) ** 0.5
                for a in range(2)
            ]
            assert d[i, j] == pytest.approx(max(terms), abs=1e-6)


@pytest.mark.parametrize("use_policy", [False, True], ids=["max_metric_vstar", "pi_metric_vpi"])
def test_theorem1_value_bound_holds_on_random_mdps(use_policy):
    rng = np.random.default_rng(3 + use_policy)
    for trial in range(100):
        n, n_actions = int(rng.integers(2, 5)), int(rng.integers(1, 3))
        P, R, support = _random_mdp(rng, n, n_actions, distributional=trial % 3 == 0)
        gamma = float(rng.uniform(0.1, 0.6))
        c_s = gamma + float(rng.uniform(0.0, 0.05))
        c_r = float(rng.uniform(0.05, 0.95 - c_s))
        policy = rng.dirichlet(np.ones(n_actions), size=n) if use_policy else None
        d = bisimulation_metric(
            P, R, c_r=c_r, c_s=c_s, tol=1e-9, policy=policy, reward_support=support
        )
        if use_policy:
            v = policy_evaluation(P, R, policy, gamma=gamma, reward_support=support)
        else:
            v = value_iteration(P, R, gamma=gamma, tol=1e-11, reward_support=support)
        gap = c_r * np.abs(v[:, None] - v[None, :])
        assert (gap <= d + 1e-7).all(), (trial, (gap - d).max())


def test_theorem1_bound_fails_when_c_s_below_gamma():
    # Absorbing rewards 1 and 0: c_r |V0 - V1| = c_r / (1 - gamma) > d = c_r / (1 - c_s).
    P = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    R = np.array([[1.0], [0.0]])
    d = bisimulation_metric(P, R, c_r=0.3, c_s=0.5, tol=1e-10)
    v = value_iteration(P, R, gamma=0.9)
    assert 0.3 * abs(v[0] - v[1]) == pytest.approx(3.0, abs=1e-6)
    assert 0.3 * abs(v[0] - v[1]) > d[0, 1] + 1.0


def test_reward_distributions_use_wasserstein_of_rewards():
    # One step to a common absorbing state; rewards {0, 1} w.p. (1/2, 1/2) vs always 1/2:
    # equal means, W1 = 1/2.
    P = np.zeros((3, 1, 3))
    P[:, 0, 2] = 1.0
    R = np.array([[[0.5, 0.0, 0.5]], [[0.0, 1.0, 0.0]], [[0.0, 1.0, 0.0]]])
    d = bisimulation_metric(P, R, c_r=0.4, c_s=0.5, reward_support=np.array([0.0, 0.5, 1.0]))
    assert d[0, 1] == pytest.approx(0.4 * 0.5, abs=1e-9)
    assert d[1, 2] == pytest.approx(0.0, abs=1e-12)


def test_value_iteration_and_policy_evaluation_agree_for_greedy_policy():
    rng = np.random.default_rng(5)
    P, R, _ = _random_mdp(rng, 5, 3, distributional=False)
    v_star = value_iteration(P, R, gamma=0.8, tol=1e-12)
    greedy = np.eye(3)[(R + 0.8 * P @ v_star).argmax(1)]
    np.testing.assert_allclose(policy_evaluation(P, R, greedy, gamma=0.8), v_star, atol=1e-10)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"c_r": 0.0, "c_s": 0.5}, "c_r must be in"),
        ({"c_r": 0.3, "c_s": 1.0}, "c_s must be in"),
        ({"c_r": 0.5, "c_s": 0.6}, "c_r \\+ c_s"),
        ({"c_r": 0.3, "c_s": 0.5, "p": 0.5}, "p must be"),
    ],
)
def test_bad_weights_raise(kwargs, match):
    P = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    with pytest.raises(ValueError, match=match):
        bisimulation_metric(P, np.zeros((2, 1)), **kwargs)


def test_non_stochastic_or_mis_shaped_inputs_raise():
    good = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    with pytest.raises(ValueError, match="P rows"):
        bisimulation_metric(good * 0.9, np.zeros((2, 1)), c_r=0.3, c_s=0.5)
    with pytest.raises(ValueError, match="P must have shape"):
        bisimulation_metric(good[:, :, :1], np.zeros((2, 1)), c_r=0.3, c_s=0.5)
    with pytest.raises(ValueError, match="R must be"):
        bisimulation_metric(good, np.zeros((3, 1)), c_r=0.3, c_s=0.5)
    with pytest.raises(ValueError, match="reward_support"):
        bisimulation_metric(good, np.full((2, 1, 2), 0.5), c_r=0.3, c_s=0.5)
    with pytest.raises(ValueError, match="policy"):
        policy_evaluation(good, np.zeros((2, 1)), np.ones((2, 2)), gamma=0.5)
    with pytest.raises(ValueError, match="R must be finite"):
        bisimulation_metric(good, np.array([[np.nan], [0.0]]), c_r=0.3, c_s=0.5)
