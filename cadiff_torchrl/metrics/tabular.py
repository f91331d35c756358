"""Exact bisimulation metric, ``V*`` and ``V^pi`` on finite MDPs (docs/method.md §3, eq. 11).

Conventions (numpy, float64):

* ``P``: ``(S, A, S)`` transition tensor, ``P[s, a, s'] = P(s' | s, a)``; rows sum to 1.
* ``R``: the reward ``r_{t+1}`` of taking ``a`` in ``s``. Either deterministic, ``(S, A)``, or a
  finite distribution ``(S, A, m)`` of probabilities over ``reward_support`` ``(m,)``. The reward
  term of the metric is ``W_p(|.|)`` between these 1-D reward distributions (for deterministic
  rewards, ``|R[i, a] - R[j, a]|``); values use the expected reward ``R @ reward_support``.
* ``policy``: ``(S, A)`` action probabilities. With a policy the metric is the pi-weighted one
  (Castro 2020): transitions ``P^pi[s] = sum_a pi(a|s) P[s, a]`` and the reward distribution of
  ``a ~ pi(.|s)``, instead of the max over actions.

The metric is the fixed point of ``F(d)(i, j) = max_a C_r W_p(R_i^a, R_j^a) + C_s W_p(d)(P_i^a,
P_j^a)``, a ``C_s``-contraction in the sup norm (W_p(d) is 1-Lipschitz in d), so iterating from any
start converges; we stop once ``|d_{n+1} - d_n|_inf <= tol (1 - C_s) / C_s``, which guarantees
``|d_{n+1} - d*|_inf <= tol``. W_p(d) between next-state distributions is an exact linear program,
solved by successive shortest paths (:func:`transport_cost`) — no scipy needed.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "bisimulation_metric",
    "policy_evaluation",
    "transport_cost",
    "value_iteration",
]

_MASS_TOL = 1e-12


def transport_cost(a: np.ndarray, b: np.ndarray, cost: np.ndarray) -> float:
    """Exact optimal transport ``min_pi <pi, cost>`` with marginals ``a`` and ``b``.

    Successive shortest paths on the bipartite residual graph (Bellman-Ford, so negative
    reverse-edge costs are fine); each augmentation is along a cheapest path, which keeps the
    flow optimal for the mass sent so far. Meant for small supports (``n, m <= ~20``).

    Args:
        a: ``(n,)`` non-negative masses.
        b: ``(m,)`` non-negative masses with the same total as ``a``.
        cost: ``(n, m)`` finite costs.

    Returns:
        The optimal cost.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cost = np.asarray(cost, dtype=np.float64)
    if cost.shape != (a.size, b.size) or a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"cost must be (n, m) = ({a.size}, {b.size}), got {cost.shape}")
    if not (np.isfinite(cost).all() and np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("a, b and cost must be finite")
    if abs(a.sum() - b.sum()) > 1e-9 or (a < 0).any() or (b < 0).any():
        raise ValueError(f"a and b must be non-negative with equal mass, got {a.sum()}, {b.sum()}")
    supply, demand = a.copy(), b.copy()
    flow = np.zeros_like(cost)
    while demand.max(initial=0.0) > _MASS_TOL and supply.max(initial=0.0) > _MASS_TOL:
        path_src, path_snk, sink = _cheapest_path(supply, demand, flow, cost)
        amount = min(supply[path_src[-1]], demand[sink])
        for i, j in zip(path_src[:-1], path_snk[1:], strict=True):
            amount = min(amount, flow[i, j])  # reverse edges j -> i undo flow
        for i, j in zip(path_src, path_snk, strict=True):
            flow[i, j] += amount
        for i, j in zip(path_src[:-1], path_snk[1:], strict=True):
            flow[i, j] -= amount
        supply[path_src[-1]] -= amount
        demand[sink] -= amount
    return float((flow * cost).sum())


def _cheapest_path(
    supply: np.ndarray, demand: np.ndarray, flow: np.ndarray, cost: np.ndarray
) -> tuple[list[int], list[int], int]:
    """Cheapest residual path from a source with supply to a sink with demand.

    Returns ``(sources, sinks, sink)``: the path ``sources[-1] -> sinks[-1] ... -> sources[0] ->
    sinks[0] = sink`` listed backwards from the sink, alternating forward edges ``i -> j`` and
    reverse edges ``j -> i`` (which carry flow).
    """
    dist_src = np.where(supply > _MASS_TOL, 0.0, np.inf)
    pred_src = np.full(supply.size, -1)
    dist_snk = np.full(demand.size, np.inf)
    pred_snk = np.zeros(demand.size, dtype=np.int64)
    has_flow = flow > _MASS_TOL
    cols, rows = np.arange(demand.size), np.arange(supply.size)
    # Strict improvements only: a tie would let a forward edge and its own reverse edge
    # (a zero-cost 2-cycle) point at each other in the predecessor tree.
    for _ in range(supply.size + demand.size + 1):
        via = dist_src[:, None] + cost
        best_src = via.argmin(0)
        cand_snk = via[best_src, cols]
        better_snk = cand_snk < dist_snk - 1e-13
        dist_snk = np.where(better_snk, cand_snk, dist_snk)
        pred_snk = np.where(better_snk, best_src, pred_snk)
        back = np.where(has_flow, dist_snk[None, :] - cost, np.inf)
        best_snk = back.argmin(1)
        cand_src = back[rows, best_snk]
        better_src = cand_src < dist_src - 1e-13
        if not (better_src.any() or better_snk.any()):
            break
        dist_src = np.where(better_src, cand_src, dist_src)
        pred_src = np.where(better_src, best_snk, pred_src)
    open_snk = np.where(demand > _MASS_TOL, dist_snk, np.inf)
    sink = int(open_snk.argmin())
    sources, sinks = [], []
    j = sink
    while True:
        i = int(pred_snk[j])
        sources.append(i)
        sinks.append(j)
        if pred_src[i] < 0:
            return sources, sinks, sink
        j = int(pred_src[i])


def _wasserstein_ground(
    a: np.ndarray, b: np.ndarray, ground: np.ndarray, p: float, is_metric: bool
) -> float:
    """``W_p(ground)(a, b)`` between two distributions on the same finite set.

    For ``p == 1`` and a (pseudo)metric ground cost, W1 depends only on ``a - b``
    (Kantorovich-Rubinstein), so shared mass stays put and only the surplus is transported.
    """
    if np.array_equal(a, b):
        return 0.0
    if p == 1 and is_metric:
        net = a - b
        src, snk = net > _MASS_TOL, net < -_MASS_TOL
        if not (src.any() and snk.any()):
            return 0.0  # the surplus is round-off
        a, b, cost = net[src], -net[snk], ground[np.ix_(src, snk)]
        b = b * (a.sum() / b.sum())  # round-off only: both are the total surplus
    else:
        src, snk = a > _MASS_TOL, b > _MASS_TOL
        a, b, cost = a[src], b[snk], ground[np.ix_(src, snk)] ** p
    if a.size == 1 or b.size == 1:  # a single source or sink: the plan is forced
        return float((np.outer(a, b) / max(a.sum(), _MASS_TOL) * cost).sum()) ** (1.0 / p)
    return transport_cost(a, b, cost) ** (1.0 / p)


def _is_pseudometric(d: np.ndarray) -> bool:
    """Symmetric, zero diagonal, non-negative and the triangle inequality (to round-off)."""
    if (d < 0).any() or np.abs(d - d.T).max(initial=0.0) > 1e-12 or np.abs(np.diag(d)).max() > 0:
        return False
    return bool((d[:, None, :] <= d[:, :, None] + d[None, :, :] + 1e-12).all())


def _wasserstein_1d(
    xa: np.ndarray, wa: np.ndarray, xb: np.ndarray, wb: np.ndarray, p: float
) -> float:
    """Exact ``W_p(|.|)`` between finite distributions on the real line, via quantile functions."""
    oa, ob = np.argsort(xa), np.argsort(xb)
    xa, wa, xb, wb = xa[oa], wa[oa], xb[ob], wb[ob]
    ca, cb = np.cumsum(wa), np.cumsum(wb)
    cuts = np.unique(np.concatenate([[0.0], ca, cb]).clip(0.0, 1.0))
    mid = 0.5 * (cuts[1:] + cuts[:-1])
    qa = xa[np.minimum(np.searchsorted(ca, mid), xa.size - 1)]
    qb = xb[np.minimum(np.searchsorted(cb, mid), xb.size - 1)]
    return float((np.diff(cuts) * np.abs(qa - qb) ** p).sum() ** (1.0 / p))


def _reward_distance(
    rewards: list[tuple[np.ndarray, np.ndarray]], i: int, j: int, p: float
) -> float:
    return _wasserstein_1d(*rewards[i], *rewards[j], p)


def bisimulation_metric(
    P: np.ndarray,
    R: np.ndarray,
    *,
    c_r: float,
    c_s: float,
    p: float = 1,
    tol: float = 1e-8,
    policy: np.ndarray | None = None,
    reward_support: np.ndarray | None = None,
    init: np.ndarray | None = None,
    max_iter: int = 100_000,
) -> np.ndarray:
    """Exact bisimulation metric of a finite MDP (paper eq. (11); Castro 2020 with ``policy``).

    Args:
        P: ``(S, A, S)`` row-stochastic transition tensor.
        R: ``(S, A)`` deterministic rewards or ``(S, A, m)`` reward probabilities.
        c_r: reward weight in (0, 1).
        c_s: transition weight in (0, 1), ``c_r + c_s < 1``.
        p: Wasserstein order ``>= 1``.
        tol: sup-norm accuracy of the returned metric.
        policy: ``(S, A)`` action probabilities for the pi-metric; ``None`` maxes over actions.
        reward_support: ``(m,)`` reward values, required iff ``R`` is 3-D.
        init: ``(S, S)`` starting point of the iteration (default zeros); any start converges.
        max_iter: iteration cap (a ``RuntimeError`` if reached).

    Returns:
        ``(S, S)`` symmetric metric with zero diagonal.

    Example:
        >>> P = np.array([[[0.0, 1.0]], [[0.0, 1.0]]])
        >>> float(bisimulation_metric(P, np.array([[1.0], [0.0]]), c_r=0.5, c_s=0.4)[0, 1])
        0.5
    """
    _check_weights(c_r, c_s)
    if not p >= 1:
        raise ValueError(f"p must be >= 1, got {p}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    P, R = _check_mdp(P, R, reward_support)
    trans, rewards = _per_action_distributions(P, R, reward_support, policy)
    n = P.shape[0]
    d = np.zeros((n, n)) if init is None else _check_init(init, n)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    reward_terms = {
        (i, j): [c_r * _reward_distance(rw, i, j, p) for rw in rewards] for i, j in pairs
    }
    stop = tol * (1.0 - c_s) / c_s
    for _ in range(max_iter):
        new = np.zeros((n, n))
        is_metric = _is_pseudometric(d)
        for i, j in pairs:
            new[i, j] = new[j, i] = max(
                r_term + c_s * _wasserstein_ground(t[i], t[j], d, p, is_metric)
                for r_term, t in zip(reward_terms[(i, j)], trans, strict=True)
            )
        gap = np.abs(new - d).max(initial=0.0)
        d = new
        if gap <= stop:
            return d
    raise RuntimeError(f"bisimulation_metric did not reach tol={tol} in max_iter={max_iter}")


def value_iteration(
    P: np.ndarray,
    R: np.ndarray,
    *,
    gamma: float,
    tol: float = 1e-10,
    reward_support: np.ndarray | None = None,
    max_iter: int = 1_000_000,
) -> np.ndarray:
    """Optimal value ``V*`` by value iteration, ``(S,)``, accurate to ``tol`` in sup norm.

    ``V(s) = max_a E[r | s, a] + gamma sum_s' P(s'|s, a) V(s')``; stops when the Bellman
    residual is ``<= tol (1 - gamma) / gamma``.
    """
    _check_gamma(gamma)
    P, R = _check_mdp(P, R, reward_support)
    mean_r = _expected_reward(R, reward_support)
    v = np.zeros(P.shape[0])
    stop = tol * (1.0 - gamma) / max(gamma, 1e-300)
    for _ in range(max_iter):
        new = (mean_r + gamma * P @ v).max(1)
        if np.abs(new - v).max() <= stop:
            return new
        v = new
    raise RuntimeError(f"value_iteration did not reach tol={tol} in max_iter={max_iter}")


def policy_evaluation(
    P: np.ndarray,
    R: np.ndarray,
    policy: np.ndarray,
    *,
    gamma: float,
    reward_support: np.ndarray | None = None,
) -> np.ndarray:
    """``V^pi = (I - gamma P^pi)^{-1} r^pi`` by a linear solve, ``(S,)``."""
    _check_gamma(gamma)
    P, R = _check_mdp(P, R, reward_support)
    policy = _check_policy(policy, P.shape[0], P.shape[1])
    r_pi = (policy * _expected_reward(R, reward_support)).sum(1)
    p_pi = np.einsum("sa,sat->st", policy, P)
    return np.linalg.solve(np.eye(P.shape[0]) - gamma * p_pi, r_pi)


def _per_action_distributions(
    P: np.ndarray, R: np.ndarray, support: np.ndarray | None, policy: np.ndarray | None
) -> tuple[list[np.ndarray], list[list[tuple[np.ndarray, np.ndarray]]]]:
    """Per "action" (each real action, or the single pi-mixture): next-state rows and reward
    distributions ``(values, weights)`` per state."""
    n, n_actions = P.shape[:2]
    if R.ndim == 2:
        values = R[..., None]
        weights = np.ones_like(values)
    else:
        assert support is not None
        values = np.broadcast_to(support, R.shape)
        weights = R
    if policy is None:
        trans = [P[:, a] for a in range(n_actions)]
        rewards = [[(values[s, a], weights[s, a]) for s in range(n)] for a in range(n_actions)]
        return trans, rewards
    policy = _check_policy(policy, n, n_actions)
    mix = [(values[s].reshape(-1), (policy[s, :, None] * weights[s]).reshape(-1)) for s in range(n)]
    return [np.einsum("sa,sat->st", policy, P)], [mix]


def _expected_reward(R: np.ndarray, support: np.ndarray | None) -> np.ndarray:
    return R if R.ndim == 2 else R @ np.asarray(support, dtype=np.float64)


def _check_weights(c_r: float, c_s: float) -> None:
    if not 0 < c_r < 1:
        raise ValueError(f"c_r must be in (0, 1), got {c_r}")
    if not 0 < c_s < 1:
        raise ValueError(f"c_s must be in (0, 1), got {c_s}")
    if not c_r + c_s < 1:
        raise ValueError(f"c_r + c_s must be < 1, got {c_r} + {c_s} = {c_r + c_s}")


def _check_gamma(gamma: float) -> None:
    if not 0 <= gamma < 1:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")


def _check_stochastic(x: np.ndarray, name: str) -> None:
    if not np.isfinite(x).all() or (x < 0).any() or not np.allclose(x.sum(-1), 1.0, atol=1e-9):
        raise ValueError(f"{name} rows must be finite, non-negative and sum to 1")


def _check_mdp(
    P: np.ndarray, R: np.ndarray, support: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    if P.ndim != 3 or P.shape[0] != P.shape[2]:
        raise ValueError(f"P must have shape (S, A, S), got {P.shape}")
    _check_stochastic(P, "P")
    if R.shape[:2] != P.shape[:2] or R.ndim not in (2, 3):
        raise ValueError(f"R must be (S, A) = {P.shape[:2]} or (S, A, m), got {R.shape}")
    if not np.isfinite(R).all():
        raise ValueError("R must be finite")
    if R.ndim == 3:
        if support is None or np.shape(support) != (R.shape[2],):
            raise ValueError(
                f"reward_support must have shape ({R.shape[2]},) when R is 3-D, got "
                f"{None if support is None else np.shape(support)}"
            )
        if not np.isfinite(support).all():
            raise ValueError("reward_support must be finite")
        _check_stochastic(R, "R (reward distribution)")
    elif support is not None:
        raise ValueError("reward_support is only used with a 3-D R (reward distributions)")
    return P, R


def _check_policy(policy: np.ndarray, n: int, n_actions: int) -> np.ndarray:
    policy = np.asarray(policy, dtype=np.float64)
    if policy.shape != (n, n_actions):
        raise ValueError(f"policy must have shape (S, A) = {(n, n_actions)}, got {policy.shape}")
    _check_stochastic(policy, "policy")
    return policy


def _check_init(init: np.ndarray, n: int) -> np.ndarray:
    init = np.asarray(init, dtype=np.float64)
    if init.shape != (n, n) or not np.isfinite(init).all():
        raise ValueError(f"init must be a finite (S, S) = {(n, n)} array, got {init.shape}")
    return init
