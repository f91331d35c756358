"""Turn the logs of a sweep into the paper's tables and learning curves.

    python recipes/tables.py runs/                  # prints both tables (markdown)
    python recipes/tables.py runs/ --plots plots/   # + learning-curve PNGs (needs matplotlib)

Reads every ``<run>/config.yaml`` and ``<run>/scalars/eval/return_clean.csv`` (CSV
logger). Table 1: final clean return per task x variant (mean ± std over seeds).
Table 2 (paper Table III): CaDiff's final clean return per task, noise scale x delta.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path

from omegaconf import OmegaConf


def read_runs(root: Path) -> list[dict]:
    """One record per run: its config fields and (frames, return) curve."""
    runs = []
    for cfg_path in sorted(root.rglob("config.yaml")):
        curve_path = cfg_path.parent / "scalars" / "eval" / "return_clean.csv"
        if not curve_path.is_file():
            continue
        cfg = OmegaConf.load(cfg_path)
        with curve_path.open() as f:
            curve = [(int(float(step)), float(value)) for step, value in csv.reader(f)]
        if curve:
            runs.append(
                {
                    "task": f"{cfg.env.name}-{cfg.env.pomdp or 'full'}",
                    "noise": float(cfg.env.obs_noise),
                    "variant": cfg.variant,
                    "delta": cfg.adm.delta,
                    "seed": cfg.seed,
                    "curve": curve,
                }
            )
    return runs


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


def variant_table(runs: list[dict]) -> str:
    """Final clean return per (task, noise) x variant."""
    rows: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        rows[f"{run['task']} noise={run['noise']}"][run["variant"]].append(run["curve"][-1][1])
    variants = sorted({run["variant"] for run in runs})
    return _table(rows, sorted(rows), variants, "task")


def delta_table(runs: list[dict]) -> str:
    """CaDiff's final clean return per (task, noise) x delta (paper Table III)."""
    rows: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        if run["variant"] == "cadiff":
            row = f"{run['task']} noise={run['noise']}"
            rows[row][str(run["delta"])].append(run["curve"][-1][1])
    deltas = sorted(
        {d for r in rows.values() for d in r}, key=lambda d: (not d.isdigit(), d.zfill(6))
    )
    return _table(rows, sorted(rows), deltas, "task")


def plot_curves(runs: list[dict], out_dir: Path) -> list[Path]:
    """One PNG per (task, noise): clean return vs frames, mean ± std over seeds per variant."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # optional: pip install -e ".[recipes]"
        raise SystemExit("--plots needs matplotlib: pip install matplotlib") from err
    groups: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        groups[(run["task"], run["noise"])][run["variant"]].append(dict(run["curve"]))
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for (task, noise), by_variant in sorted(groups.items()):
        fig, ax = plt.subplots(figsize=(6, 4))
        for variant, curves in sorted(by_variant.items()):
            steps = sorted(set.intersection(*(set(c) for c in curves)))
            mean = [statistics.mean(c[s] for c in curves) for s in steps]
            std = [statistics.pstdev([c[s] for c in curves]) for s in steps]
            ax.plot(steps, mean, label=f"{variant} (n={len(curves)})")
            ax.fill_between(
                steps,
                [m - s for m, s in zip(mean, std, strict=True)],
                [m + s for m, s in zip(mean, std, strict=True)],
                alpha=0.2,
            )
        ax.set(xlabel="frames", ylabel="clean eval return", title=f"{task}, noise {noise}")
        ax.legend()
        path = out_dir / f"{task}_noise{noise}.png"
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", type=Path)
    parser.add_argument("--plots", type=Path, default=None, help="folder for learning-curve PNGs")
    args = parser.parse_args()
    runs = read_runs(args.log_dir)
    if not runs:
        raise SystemExit(f"no runs with config.yaml and eval/return_clean.csv under {args.log_dir}")
    print("## Final clean return per variant\n")
    print(variant_table(runs))
    print("\n## CaDiff: noise scale x delta (paper Table III)\n")
    print(delta_table(runs))
    if args.plots is not None:
        for path in plot_curves(runs, args.plots):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
