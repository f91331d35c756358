"""The return tables of a sweep: clean return per task x variant, the ranking with each gap's
exact permutation p over seeds, the reference lines (the paper's Table III, pomdp-baselines)
and CaDiff's noise x delta grid."""

from __future__ import annotations

import itertools
import statistics
from collections import defaultdict


def _mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.1f} (n=1)"
    return f"{statistics.mean(values):.1f} ± {statistics.stdev(values):.1f} (n={len(values)})"


def _table(rows: dict, row_names: list, col_names: list, corner: str) -> str:
    lines = [
        f"| {corner} | " + " | ".join(map(str, col_names)) + " |",
        "|---" * (len(col_names) + 1) + "|",
    ]
    for r in row_names:
        cells = [_mean_std(rows[r][c]) if rows[r].get(c) else "-" for c in col_names]
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def variant_table(runs: list[dict], *, average: bool = False, last: int = 1) -> str:
    """Clean return per (task, noise) x variant: the mean of the ``last`` evaluations (1: the
    final one), or (``average``) the mean over all of a run's evaluations."""
    rows: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        values = [v for _, v in run["curve"]]
        value = statistics.mean(values if average else values[-last:])
        rows[f"{run['task']} noise={run['noise']}"][run["variant"]].append(value)
    variants = sorted({run["variant"] for run in runs})
    return _table(rows, sorted(rows), variants, "task")


#: pomdp-baselines (Ni et al. 2022, ``scripts/constants.py``), the same PyBullet tasks, clean
#: returns: a random policy, SAC on the full observation and Markovian SAC on -P / -V, each
#: after 1.5M environment steps. Random and full-observation SAC do not depend on the mask.
POMDP_BASELINES = {
    "HopperBulletEnv-v0": {"random": 19.9634, "full": 2434.0, "P": 477.911, "V": 228.366},
    "Walker2DBulletEnv-v0": {"random": 16.5319, "full": 2225.0, "P": 471.815, "V": 214.45},
    "AntBulletEnv-v0": {"random": 372.6779, "full": 3394.0, "P": 1132.946, "V": 645.05},
}

#: The paper's Table III: CaDiff's return after 600k iterations at each noise scale's best
#: delta, ``(env, pomdp, noise) -> (delta, return)``, as printed (it does not say whether
#: the evaluation return is the clean one).
PAPER_TABLE_III = {
    ("AntBulletEnv-v0", "P", 0.1): (1, 790.8),
    ("AntBulletEnv-v0", "V", 0.1): (1, 573.8),
    ("HopperBulletEnv-v0", "P", 0.1): (1, 214),
    ("HopperBulletEnv-v0", "V", 0.1): (1, 183),
    ("Walker2DBulletEnv-v0", "P", 0.1): (1, 285.1),
    ("Walker2DBulletEnv-v0", "V", 0.1): (1, 65.44),
    ("AntBulletEnv-v0", "P", 0.5): (2, 789.3),
    ("AntBulletEnv-v0", "V", 0.5): (2, 615.4),
    ("HopperBulletEnv-v0", "P", 0.5): (2, 24.18),
    ("HopperBulletEnv-v0", "V", 0.5): (2, 50.17),
    ("Walker2DBulletEnv-v0", "P", 0.5): (2, 34.01),
    ("Walker2DBulletEnv-v0", "V", 0.5): (2, 65.24),
    ("AntBulletEnv-v0", "P", 1.0): (3, 648.3),
    ("AntBulletEnv-v0", "V", 1.0): (1, 538.2),
    ("HopperBulletEnv-v0", "P", 1.0): (2, 26.2),
    ("HopperBulletEnv-v0", "V", 1.0): (3, 48.96),
    ("Walker2DBulletEnv-v0", "P", 1.0): (2, 35.8),
    ("Walker2DBulletEnv-v0", "V", 1.0): (3, 62.26),
}


def normalised(value: float, env: str) -> float:
    """(R - random) / (full-observation SAC - random), pomdp-baselines' lines."""
    lines = POMDP_BASELINES[env]
    return (value - lines["random"]) / (lines["full"] - lines["random"])


def _at_equal_frames(runs: list[dict]) -> list[tuple[tuple, int, dict]]:
    """Per (env, pomdp, noise), sorted: the frames every run of the task reached and, per
    variant, its runs' (final clean returns, means over evaluations, seeds) up to those
    frames."""
    groups: dict = defaultdict(list)
    for run in runs:
        groups[(run["env"], run["pomdp"], run["noise"])].append(run)
    out = []
    for task, group in sorted(groups.items(), key=lambda item: str(item[0])):
        frames = min(run["curve"][-1][0] for run in group)
        by_variant: dict = defaultdict(lambda: ([], [], []))
        for run in group:
            curve = [v for step, v in run["curve"] if step <= frames]
            by_variant[run["variant"]][0].append(curve[-1])
            by_variant[run["variant"]][1].append(statistics.mean(curve))
            by_variant[run["variant"]][2].append(run["seed"])
        out.append((task, frames, dict(by_variant)))
    return out


def reference_tables(runs: list[dict]) -> str:
    """Per (task, noise) on a task with reference lines: each variant's final clean return and
    its mean over evaluations (mean ± std over seeds, at the frames every run of the task
    reached), the normalised final return, then the paper's and pomdp-baselines' lines."""
    sections = []
    for (env, pomdp, noise), frames, by_variant in _at_equal_frames(runs):
        if env not in POMDP_BASELINES:
            continue
        lines = [
            f"### {env}-{pomdp}, noise {noise}: {frames:,} frames, clean return\n",
            "| variant | final | mean over evaluations | normalised final |",
            "|---|---|---|---|",
        ]
        for variant, (finals, means, _) in sorted(by_variant.items()):
            score = normalised(statistics.mean(finals), env)
            lines.append(f"| {variant} | {_mean_std(finals)} | {_mean_std(means)} | {score:.3f} |")
        base = POMDP_BASELINES[env]
        refs = []
        if (env, pomdp, noise) in PAPER_TABLE_III:
            delta, value = PAPER_TABLE_III[(env, pomdp, noise)]
            refs.append((f"paper's CaDiff (Table III: 600k iterations, delta={delta})", value))
        refs += [
            ("random policy (pomdp-baselines)", base["random"]),
            (f"Markovian SAC on -{pomdp} (pomdp-baselines, clean, 1.5M steps)", base[pomdp]),
            ("full-observation SAC (pomdp-baselines, clean, 1.5M steps)", base["full"]),
        ]
        for name, value in refs:
            lines.append(f"| {name} | {value:g} | | {normalised(value, env):.3f} |")
        sections.append("\n".join(lines))
    return "\n\n".join(sections)


def permutation_p(higher: list[float], lower: list[float]) -> float:
    """One-sided exact permutation p of ``mean(higher) - mean(lower)``: the share of the
    ways to split the pooled values into groups of these sizes whose difference is at least
    the observed one. With 3 seeds against 3 its smallest value is 1/20 = 0.05: every value
    of ``higher`` above every value of ``lower``."""
    pooled, n = higher + lower, len(higher)
    observed = statistics.mean(higher) - statistics.mean(lower)
    splits = list(itertools.combinations(range(len(pooled)), n))
    at_least = 0
    for chosen in splits:
        first = [pooled[i] for i in chosen]
        rest = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        at_least += statistics.mean(first) - statistics.mean(rest) >= observed - 1e-9
    return at_least / len(splits)


#: p at or under which a variant's gap to the leader is reported as outside the seeds' spread
SEPARATED_P = 0.05


def ranking_tables(runs: list[dict]) -> str:
    """Per (task, noise): variants ranked by mean final clean return at equal frames, each
    one's seeds, its gap to the leader and the gap's one-sided exact permutation p over
    seeds, then a sentence saying which variant leads and which are within the seeds' spread
    of it (p above :data:`SEPARATED_P`) or below it."""
    sections = []
    for (env, pomdp, noise), frames, by_variant in _at_equal_frames(runs):
        ranked = sorted(by_variant, key=lambda v: -statistics.mean(by_variant[v][0]))
        lead, leader_seeds = by_variant[ranked[0]][0], _seeds(by_variant[ranked[0]])
        task = f"{env}-{pomdp or 'full'}, noise {noise}"
        lines = [
            f"### {task}: {frames:,} frames, final clean return\n",
            "| rank | variant | seeds | final | below the leader by | p (one-sided, exact) | |",
            "|---|---|---|---|---|---|---|",
            f"| 1 | {ranked[0]} | {leader_seeds} | {_mean_std(lead)} | | | leads |",
        ]
        within, below = [], []
        for rank, variant in enumerate(ranked[1:], start=2):
            finals = by_variant[variant][0]
            p = permutation_p(lead, finals)
            separated = p <= SEPARATED_P
            verdict = "outside the seeds' spread" if separated else "within the seeds' spread"
            (below if separated else within).append(f"{variant} (p {p:.2f})")
            gap = statistics.mean(lead) - statistics.mean(finals)
            lines.append(
                f"| {rank} | {variant} | {_seeds(by_variant[variant])} | {_mean_std(finals)} "
                f"| {gap:.1f} | {p:.2f} | {verdict} |"
            )
        plural = "s" if len(set(by_variant[ranked[0]][2])) > 1 else ""
        sentence = f"\n{task}: {ranked[0]} leads (seed{plural} {leader_seeds})."
        if within:
            sentence += f" Within the seeds' spread of it: {', '.join(within)}."
        if below:
            sentence += f" Below it, outside the seeds' spread: {', '.join(below)}."
        sections.append("\n".join([*lines, sentence]))
    return "\n\n".join(sections)


def _seeds(finals_means_seeds: tuple[list, list, list]) -> str:
    return ", ".join(str(seed) for seed in sorted(finals_means_seeds[2]))


def delta_table(runs: list[dict]) -> str:
    """CaDiff's final clean return per (task, noise) x delta (paper Table III); a labelled
    form of CaDiff (``cadiff[paper]``: the paper's method) gets its own columns, named
    ``<delta> (<label>)``, so that no column mixes two methods."""
    rows: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        variant = run["variant"]
        if variant.split("[")[0] == "cadiff":
            row = f"{run['task']} noise={run['noise']}"
            column = str(run["delta"]) if variant == "cadiff" else f"{run['delta']} ({variant})"
            rows[row][column].append(run["curve"][-1][1])
    deltas = sorted(
        {d for r in rows.values() for d in r}, key=lambda d: (not d.isdigit(), d.zfill(6))
    )
    return _table(rows, sorted(rows), deltas, "task")
