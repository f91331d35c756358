"""The mechanism table of a sweep (docs/recipe.md): per (task, noise, variant), what each
denoiser does to its input against the clean copies, the bisimulation's share of the
critic's gradient into zeta, the encoder's spread, the latent-noise estimate against truth."""

from __future__ import annotations

import statistics
from collections import defaultdict
from functools import partial
from pathlib import Path

from recipes.runs import _read_scalar


#: Mechanism columns: (heading, how a run's logged scalars reduce to one number).
def _final(name: str):
    return lambda s, until=None: _last(_read_scalar(s / f"{name}.csv", until))


def _largest(name: str):
    """The largest value of an evaluation scalar over the run (the no-harm floor reads it)."""

    def reduce(scalars: Path, until: int | None = None) -> float | None:
        curve = _read_scalar(scalars / f"{name}.csv", until)
        return max(v for _, v in curve) if curve else None

    return reduce


def _mean(name: str):
    """The mean of an evaluation scalar over the run's evaluations."""

    def reduce(scalars: Path, until: int | None = None) -> float | None:
        curve = _read_scalar(scalars / f"{name}.csv", until)
        return statistics.mean(v for _, v in curve) if curve else None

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


def _sure_pair(name: str, scalars: Path, until: int | None = None) -> str | None:
    """``"SURE (± s.e.) / clean"``: the evaluations' mean SURE ratio, the standard error of
    that mean (root of the summed squared per-evaluation errors over their number), and the
    clean copies' mean ratio."""
    sure = _mean(f"eval/{name}_sure_ratio")(scalars, until)
    if sure is None:
        return None
    clean = _mean(f"eval/{name}_mse_ratio")(scalars, until)
    errors = [v for _, v in _read_scalar(scalars / f"eval/{name}_sure_se.csv", until)]
    se = f" (± {sum(e * e for e in errors) ** 0.5 / len(errors):.3f})" if errors else ""
    return f"{sure:.3f}{se} / " + ("-" if clean is None else f"{clean:.3f}")


MECHANISMS = {
    "latent MSE ratio (final)": _final("eval/latent_mse_ratio"),
    "reward MSE ratio (final)": _final("eval/reward_mse_ratio"),
    "latent MSE ratio (max)": _largest("eval/latent_mse_ratio"),
    "reward MSE ratio (max)": _largest("eval/reward_mse_ratio"),
    "obs MSE ratio (max)": _largest("eval/obs_mse_ratio"),  # theta on the observation
    "latent / reward MSE ratio with DDIM (max)": lambda s, until=None: _pair(
        _largest("eval/latent_mse_ratio_ddim")(s, until),
        _largest("eval/reward_mse_ratio_ddim")(s, until),
    ),
    # SURE (no clean copies) against the clean copies' ratio, where the noise model holds;
    # SURE's standard error of the mean over the evaluations where the run logged it
    "reward MSE ratio: SURE (± s.e.) / clean copies (eval mean)": partial(_sure_pair, "reward"),
    "obs MSE ratio: SURE (± s.e.) / clean copies (eval mean)": partial(_sure_pair, "obs"),
    # what rescaling cannot fake (docs/recipe.md): 1 = nothing gained over the input
    "theta information ratio (eval mean)": lambda s, until=None: _first(
        _mean("eval/latent_information_ratio")(s, until),
        _mean("eval/obs_information_ratio")(s, until),
    ),
    "bisim / critic grad into zeta (run mean)": _bisim_share,
    "min encoded_std / first": _spread_kept,
    "latent noise: estimate / true (final)": lambda s, until=None: _ratio(
        _final("train/latent_noise_std")(s, until), _final("eval/latent_noise_true")(s, until)
    ),
}


def _first(*values: float | None) -> float | None:
    return next((v for v in values if v is not None), None)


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
