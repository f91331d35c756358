"""Turn the logs of a sweep into the paper's tables and learning curves.

    python recipes/tables.py runs/                  # prints both tables (markdown)
    python recipes/tables.py runs/ --plots plots/   # + learning-curve PNGs (needs matplotlib)
    python recipes/tables.py runs/ --until 15000    # only the evaluations up to 15k frames
    python recipes/tables.py runs/ --readme README.md  # the report into README's section
    python recipes/tables.py runs/ --readme README.md --plots runs/plots  # with the curves
    python recipes/tables.py runs/campaign --grid campaign_tier1  # which of its runs are left
    python recipes/tables.py runs/campaign --machines  # the machine and versions of each run

Reads every ``<run>/config.yaml`` and ``<run>/scalars/eval/return_clean.csv`` (CSV
logger). The ranking: per task, variants by final clean return with their seeds, each gap
to the leader with its exact permutation p over seeds, and a sentence saying who leads and
who is within the seeds' spread of it. ``--readme`` writes the report (with ``--plots``,
links to the curves) between the file's two ``tables.py --readme`` comment lines.
Table 1: clean return per task x variant (mean ± std over seeds), final and averaged over
the run's evaluations. Table 2: the mechanism diagnostics (docs/recipe.md). Table 3 (paper
Table III): CaDiff's final clean return per task, noise scale x delta.
A variant's label names a non-default bisimulation form, ``zeta_grad`` or ``adm.k0``
(``cadiff[pairwise]``, ``cadiff[zeta_grad=bisim]``, ``cadiff[k0=delta]``).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import statistics
import sys
from collections import defaultdict
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `recipes` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from omegaconf import OmegaConf

from cadiff_torchrl.envs.suites import resolve_task


def read_runs(root: Path, until: int | None = None) -> list[dict]:
    """One record per run: its config fields and (frames, return) curve; with ``until``, the
    evaluations at frames <= ``until`` only (a longer run's prefix, where segments and
    evaluations are seeded by frame count: the same evaluations a run of ``until`` frames
    makes)."""
    runs = []
    for cfg_path in sorted(root.rglob("config.yaml")):
        curve_path = cfg_path.parent / "scalars" / "eval" / "return_clean.csv"
        if not curve_path.is_file():
            continue
        cfg = OmegaConf.load(cfg_path)
        curve = _read_scalar(curve_path, until)
        if curve:
            env, pomdp = resolve_task(cfg.env.name, cfg.env.pomdp)  # HopperBLT-P-v0 -> Bullet
            runs.append(
                {
                    "task": f"{env}-{pomdp or 'full'}",
                    "env": env,
                    "pomdp": pomdp,
                    "noise": float(cfg.env.obs_noise),
                    "reward_noise": float(cfg.env.reward_noise),
                    "variant": variant_label(cfg),
                    "delta": cfg.adm.delta,
                    "seed": cfg.seed,
                    "curve": curve,
                    "scalars": cfg_path.parent / "scalars",
                    "until": until,
                }
            )
    return runs


def _is_paper_method(cfg) -> bool:
    """Whether ``cfg`` runs the method of ``preset=paper`` (``method=paper``: its adm, bisim,
    optim and zeta_grad fields; the budget and the task may differ)."""
    from recipes.config import paper_method

    flat = OmegaConf.to_container(OmegaConf.create(paper_method()))
    assert isinstance(flat, dict)
    for group, values in flat.items():
        fields = values if isinstance(values, dict) else {None: values}
        for name, value in fields.items():
            path = group if name is None else f"{group}.{name}"
            if OmegaConf.select(cfg, path, default="<absent>") != value:
                return False
    return True


def variant_label(cfg) -> str:
    """``variant`` (``@algo`` behind TD3 or CrossQ), plus ``paper`` for the paper's method
    (``preset=paper``), else the bisimulation form / zeta_grad / k0 / separate encoders /
    replayed blocks where they are not the defaults and ``on-path`` for denoisers the RL loss
    reads (runs of versions before the field existed had them there), and the reward noise
    where it is not the observations' (the headroom runs)."""
    if _is_paper_method(cfg):
        return f"{cfg.variant}[paper]"
    extra = []
    on_path = OmegaConf.select(cfg, "adm.latent_on_path", default=True)
    if on_path and cfg.variant in ("cadiff", "no_reward_denoise"):
        extra.append("on-path")
    form = OmegaConf.select(cfg, "bisim.form", default="paper")
    if form != "paper" and cfg.variant in ("cadiff", "no_obs_denoise", "no_reward_denoise"):
        extra.append(str(form))
    zeta_grad = OmegaConf.select(cfg, "zeta_grad", default="both")
    if zeta_grad != "both":
        extra.append(f"zeta_grad={zeta_grad}")
    k0 = OmegaConf.select(cfg, "adm.k0", default=1)
    if k0 != 1 and cfg.variant not in ("sac", "sac_encoder", "dbc"):
        extra.append(f"k0={k0}")
    # the recurrent control's options (docs/encoder.md) and the TorchRL loss behind it
    if OmegaConf.select(cfg, "network.separate_encoders", default=False):
        extra.append("separate")
    blocks = (OmegaConf.select(cfg, "buffer.burn_in", default=16),
              OmegaConf.select(cfg, "buffer.block_targets", default=8))  # fmt: skip
    if blocks != (16, 8) and cfg.variant != "sac":
        extra.append(f"blocks={blocks[0]}+{blocks[1]}")
    if float(cfg.env.reward_noise) != float(cfg.env.obs_noise):
        extra.append(f"reward_noise={float(cfg.env.reward_noise):g}")
    algo = OmegaConf.select(cfg, "algo", default="sac")
    label = cfg.variant if algo == "sac" else f"{cfg.variant}@{algo}"
    return label + (f"[{','.join(extra)}]" if extra else "")


def _read_scalar(path: Path, until: int | None = None) -> list[tuple[int, float]]:
    if not path.is_file():
        return []
    with path.open() as f:
        rows = [(int(float(step)), float(value)) for step, value in csv.reader(f)]
    return [r for r in rows if until is None or r[0] <= until]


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


#: Mechanism columns: (heading, how a run's logged scalars reduce to one number).
def _final(name: str):
    return lambda s, until=None: _last(_read_scalar(s / f"{name}.csv", until))


def _largest(name: str):
    """The largest value of an evaluation scalar over the run (the no-harm floor reads it)."""

    def reduce(scalars: Path, until: int | None = None) -> float | None:
        curve = _read_scalar(scalars / f"{name}.csv", until)
        return max(v for _, v in curve) if curve else None

    return reduce


def _last(curve: list[tuple[int, float]]) -> float | None:
    return curve[-1][1] if curve else None


def _bisim_share(scalars: Path, until: int | None = None) -> float | None:
    """Run average of (sum of the bisimulation terms' gradient norms into zeta) / critic's."""
    critic = dict(_read_scalar(scalars / "train" / "grad_zeta" / "loss_qvalue.csv", until))
    bisim: dict[int, float] = defaultdict(float)
    for path in (scalars / "train" / "grad_zeta").glob("loss_bisim*.csv"):
        for step, value in _read_scalar(path, until):
            bisim[step] += value
    shares = [bisim[s] / critic[s] for s in bisim if critic.get(s)]
    return statistics.mean(shares) if shares else None


def _spread_kept(scalars: Path, until: int | None = None) -> float | None:
    """Smallest logged encoded_std over its first value (>= 0.5: no collapse)."""
    curve = _read_scalar(scalars / "train" / "encoded_std.csv", until)
    return min(v for _, v in curve) / curve[0][1] if curve and curve[0][1] > 0 else None


MECHANISMS = {
    "latent MSE ratio (final)": _final("eval/latent_mse_ratio"),
    "reward MSE ratio (final)": _final("eval/reward_mse_ratio"),
    "latent MSE ratio (max)": _largest("eval/latent_mse_ratio"),
    "reward MSE ratio (max)": _largest("eval/reward_mse_ratio"),
    "latent / reward MSE ratio with DDIM (max)": lambda s, until=None: _pair(
        _largest("eval/latent_mse_ratio_ddim")(s, until),
        _largest("eval/reward_mse_ratio_ddim")(s, until),
    ),
    "bisim / critic grad into zeta (run mean)": _bisim_share,
    "min encoded_std / first": _spread_kept,
    "latent noise: estimate / true (final)": lambda s, until=None: _ratio(
        _final("train/latent_noise_std")(s, until), _final("eval/latent_noise_true")(s, until)
    ),
}


def _pair(a: float | None, b: float | None) -> str | None:
    if a is None and b is None:
        return None
    return " / ".join("-" if v is None else f"{v:.3f}" for v in (a, b))


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def mechanism_table(runs: list[dict], *, per_run: bool = False) -> str:
    """Per (task, noise, variant): each mechanism diagnostic, mean ± std over seeds (with
    ``per_run``, one row per run)."""
    rows: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        row = f"{run['task']} noise={run['noise']} {run['variant']}"
        row += f" seed={run['seed']}" if per_run else ""
        for heading, reduce in MECHANISMS.items():
            value = reduce(run["scalars"], run["until"])
            if value is not None:
                rows[row][heading].append(value)
    lines = ["| run | " + " | ".join(MECHANISMS) + " |", "|---" * (len(MECHANISMS) + 1) + "|"]
    for r in sorted(rows):
        cells = [_mean_std_small(rows[r][h]) if rows[r].get(h) else "-" for h in MECHANISMS]
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean_std_small(values: list) -> str:
    if isinstance(values[0], str):  # pre-formatted cells: one per seed
        return "; ".join(values)
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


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


def plot_path(out_dir: Path, task: str, noise: float) -> Path:
    """Where :func:`plot_curves` draws a (task, noise)."""
    return out_dir / f"{task}_noise{noise}.png"


def _plot_groups(runs: list[dict]) -> list[tuple[tuple, dict]]:
    """``((task, env, pomdp, noise), {variant: [curve, ...]})`` per plot, in drawing order."""
    groups: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        key = (run["task"], run["env"], run["pomdp"], run["noise"])
        groups[key][run["variant"]].append(dict(run["curve"]))
    return sorted(groups.items(), key=lambda group: (group[0][0], group[0][3]))


def plot_paths(runs: list[dict], out_dir: Path) -> list[Path]:
    """The PNGs :func:`plot_curves` draws for ``runs``, in its order (none drawn here)."""
    return [plot_path(out_dir, key[0], key[3]) for key, _ in _plot_groups(runs)]


def plot_curves(runs: list[dict], out_dir: Path) -> list[Path]:
    """One PNG per (task, noise): clean return vs frames, mean ± std over seeds (the tables'
    sample std; no band for one seed) per variant, with the random policy's line and the
    paper's Table III value where they exist."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # optional extra
        raise SystemExit('--plots needs matplotlib: pip install -e ".[plots]"') from err
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for (task, env, pomdp, noise), by_variant in _plot_groups(runs):
        fig, ax = plt.subplots(figsize=(6, 4))
        for variant, curves in sorted(by_variant.items()):
            steps = sorted(set.intersection(*(set(c) for c in curves)))
            values = [[c[s] for c in curves] for s in steps]
            mean = [statistics.mean(v) for v in values]
            std = [statistics.stdev(v) if len(v) > 1 else 0.0 for v in values]
            ax.plot(steps, mean, label=f"{variant} (n={len(curves)})")
            ax.fill_between(
                steps,
                [m - s for m, s in zip(mean, std, strict=True)],
                [m + s for m, s in zip(mean, std, strict=True)],
                alpha=0.2,
            )
        if env in POMDP_BASELINES:
            random_line = POMDP_BASELINES[env]["random"]
            ax.axhline(random_line, color="grey", ls=":", label="random policy (pomdp-baselines)")
        if (env, pomdp, noise) in PAPER_TABLE_III:
            delta, value = PAPER_TABLE_III[(env, pomdp, noise)]
            label = f"paper's CaDiff, Table III (600k iterations, delta={delta})"
            ax.axhline(value, color="black", ls="--", label=label)
        ax.set(xlabel="frames", ylabel="clean eval return", title=f"{task}, noise {noise}")
        ax.legend(fontsize="small")
        path = plot_path(out_dir, task, noise)
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written


def grid_runs(experiment: str, log_dir: Path) -> tuple[list[str], list[str]]:
    """The run folders of an experiment's grid, in its sweep order (named as the recipe
    names them), and those of them without a ``summary.json`` under ``log_dir``."""
    from recipes.builders import default_exp_name
    from recipes.config import compose, grid_overrides

    names = [default_exp_name(compose(overrides)) for overrides in grid_overrides(experiment)]
    return names, [name for name in names if not (log_dir / name / "summary.json").is_file()]


def report(runs: list[dict], per_run: bool = False) -> str:
    """The report on ``runs`` (markdown), which the command prints or writes into a README:
    the reference tables, the ranking, the return tables, the mechanisms and, where CaDiff
    ran, noise x delta; the headroom runs (one input clean) in a table of their own."""
    from recipes.headroom import headroom_tables, is_headroom

    headroom = headroom_tables(runs)
    runs = [run for run in runs if not is_headroom(run)]
    parts = []
    references = reference_tables(runs)
    if references:
        parts += ["## Per task, beside the paper's and pomdp-baselines' lines", references]
    parts += [
        "## Which variant leads, per task (gaps to the leader against the seeds' spread)",
        "p: the share of the ways to split the two variants' pooled seeds into groups of their"
        " sizes that gives a gap at least this large; with 3 seeds each its smallest value is"
        " 0.05 (every seed of the leader above every seed of the other). A gap with p above"
        f" {SEPARATED_P} is within the seeds' spread.",
        ranking_tables(runs),
        "## Final clean return per variant",
        variant_table(runs),
        "## Clean return, mean of each run's last three evaluations",
        variant_table(runs, last=3),
        "## Clean return averaged over each run's evaluations",
        variant_table(runs, average=True),
        "## Mechanisms (docs/recipe.md)",
        mechanism_table(runs),
    ]
    if headroom:
        parts += [
            "## Headroom: recurrent SAC with one input clean, against both noisy",
            "The gap is the most a perfect denoiser of that input could win back at this "
            f"budget; with p above {SEPARATED_P} the seeds' spread hides it.",
            headroom,
        ]
    if per_run:
        parts += ["## Mechanisms per run", mechanism_table(runs, per_run=True)]
    if any(run["variant"].split("[")[0] == "cadiff" for run in runs):
        parts += ["## CaDiff: noise scale x delta (paper Table III)", delta_table(runs)]
    return "\n\n".join(parts)


# The README's results section lies between these two lines; ``--readme`` rewrites it.
README_START = "<!-- tables.py --readme: start -->"
README_END = "<!-- tables.py --readme: end -->"


def readme_section(text: str, images: list[str] | None = None) -> str:
    """The report as a README section's body: every heading one level down, then the
    learning-curve ``images`` (paths relative to the README), one per line."""
    body = "\n".join("#" + line if line.startswith("#") else line for line in text.split("\n"))
    if images:
        links = "\n\n".join(f"![{Path(image).stem}]({image})" for image in images)
        body += f"\n\n### Learning curves\n\n{links}"
    return body


def with_readme_section(readme: str, body: str) -> str:
    """``readme`` with the text between its README_START and README_END lines replaced by
    ``body`` (in the file's own line endings); refused unless each marker is there exactly
    once, start before end."""
    if (
        readme.count(README_START) != 1
        or readme.count(README_END) != 1
        or readme.index(README_START) > readme.index(README_END)
    ):
        raise ValueError(
            f"readme: expected one line {README_START!r}, then one line {README_END!r}, "
            "around the section the report goes in"
        )
    newline = "\r\n" if "\r\n" in readme else "\n"
    head, rest = readme.split(README_START)
    tail = rest.split(README_END)[1]
    body = body.replace("\n", newline)
    return f"{head}{README_START}{newline * 2}{body}{newline * 2}{README_END}{tail}"


def write_readme_section(readme: Path, body: str, *, dry_run: bool = False) -> None:
    """Rewrite ``readme``'s section as :func:`with_readme_section` does (UTF-8, its line
    endings kept); with ``dry_run``, only check that it can."""
    text = ""
    if readme.is_file():
        with readme.open(encoding="utf-8", newline="") as f:  # "\r\n" kept as read
            text = f.read()
    rewritten = with_readme_section(text, body)
    if not dry_run:
        readme.write_text(rewritten, encoding="utf-8", newline="")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", type=Path)
    parser.add_argument("--plots", type=Path, default=None, help="folder for learning-curve PNGs")
    parser.add_argument("--until", type=int, default=None, help="evaluations up to this frame")
    parser.add_argument("--per-run", action="store_true", help="mechanism table per run too")
    parser.add_argument(
        "--readme", type=Path, default=None, help="write the report into this file's section"
    )
    parser.add_argument(
        "--grid", default=None, help="an experiment (campaign_tier1): which of its runs are left"
    )
    parser.add_argument(
        "--machines", action="store_true", help="only the machine each run recorded, per run"
    )
    args = parser.parse_args()
    if args.machines:
        from recipes.machine import machine_table

        print(machine_table(args.log_dir))
        return
    if args.grid is not None:
        names, unfinished = grid_runs(args.grid, args.log_dir)
        print(f"{args.grid}: {len(names) - len(unfinished)} of {len(names)} runs finished")
        print("".join(f"  unfinished: {name}\n" for name in unfinished))
    runs = read_runs(args.log_dir, args.until)
    if not runs:
        raise SystemExit(f"no runs with config.yaml and eval/return_clean.csv under {args.log_dir}")
    text = report(runs, per_run=args.per_run)
    if args.readme is not None:  # its markers checked before anything is drawn
        try:
            write_readme_section(args.readme, "", dry_run=True)
        except ValueError as err:
            raise SystemExit(f"--readme {args.readme}: {err}") from None
    written = plot_curves(runs, args.plots) if args.plots is not None else []
    if args.readme is None:
        print(text)
    else:
        folder = args.readme.resolve().parent
        images = [Path(os.path.relpath(p.resolve(), folder)).as_posix() for p in written]
        write_readme_section(args.readme, readme_section(text, images))
        print(f"wrote the report into {args.readme}")
    for path in written:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
