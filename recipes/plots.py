"""Learning curves of a sweep: one PNG per (task, noise), clean return against frames per
variant, beside the random policy's line and the paper's Table III value (matplotlib, the
``plots`` extra)."""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path

from recipes.ranking import PAPER_TABLE_III, POMDP_BASELINES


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
