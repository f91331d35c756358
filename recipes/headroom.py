"""The denoisers' headroom (docs/campaign.md, "Headroom"): per task, recurrent SAC with clean
rewards and with clean observations against the same agent with both noisy, at equal
frames. The gap is the most a perfect reward / observation denoiser could win back at the
runs' budget; its one-sided exact permutation p over seeds says whether the seeds' spread
hides it (then a denoiser cannot show on that task at that budget)."""

from __future__ import annotations

import statistics
from collections import defaultdict

from recipes.ranking import SEPARATED_P, _mean_std, permutation_p

#: The agent whose inputs the headroom runs clean: the denoisers sit in front of it.
CONTROL = "sac_encoder"


def is_headroom(run: dict) -> bool:
    """A run of the control with one input clean and the other noisy."""
    return run["variant"].split("[")[0] == CONTROL and run["noise"] != run["reward_noise"]


def _condition(run: dict) -> str:
    if run["reward_noise"] == 0:
        return f"clean rewards (observations {run['noise']:g})"
    if run["noise"] == 0:
        return f"clean observations (rewards {run['reward_noise']:g})"
    return f"observations {run['noise']:g}, rewards {run['reward_noise']:g}"


def _finals(runs: list[dict], frames: int) -> tuple[list[float], list[float], str]:
    """The runs' final clean returns and means over evaluations up to ``frames``, and seeds."""
    curves = [[v for step, v in r["curve"] if step <= frames] for r in runs]
    seeds = ", ".join(str(s) for s in sorted(r["seed"] for r in runs))
    return [c[-1] for c in curves], [statistics.mean(c) for c in curves], seeds


def headroom_tables(runs: list[dict]) -> str:
    """Per (task, noise level) with headroom runs: the control with both inputs noisy, then
    each headroom condition with its gap above the control and the gap's p; a sentence per
    task saying which gaps the seeds' spread hides."""
    groups: dict = defaultdict(lambda: defaultdict(list))
    for run in runs:
        if run["variant"].split("[")[0] != CONTROL:
            continue
        level = max(run["noise"], run["reward_noise"])
        both = run["noise"] == run["reward_noise"] == level
        condition = f"both noisy ({level:g})" if both else _condition(run)
        groups[(run["env"], run["pomdp"], level)][condition].append(run)
    sections = []
    for (env, pomdp, level), by_condition in sorted(groups.items(), key=lambda i: str(i[0])):
        control_name = f"both noisy ({level:g})"
        if control_name not in by_condition or len(by_condition) < 2:
            continue
        frames = min(r["curve"][-1][0] for rs in by_condition.values() for r in rs)
        control, control_means, control_seeds = _finals(by_condition[control_name], frames)
        task = f"{env}-{pomdp or 'full'}"
        lines = [
            f"### {task}, {CONTROL}: {frames:,} frames, clean return\n",
            "| inputs | seeds | final | mean over evaluations | above both noisy by (final) "
            "| p (one-sided, exact) | |",
            "|---|---|---|---|---|---|---|",
            f"| {control_name} | {control_seeds} | {_mean_std(control)} "
            f"| {_mean_std(control_means)} | | | the control |",
        ]
        said = []
        for name in sorted(n for n in by_condition if n != control_name):
            values, means, seeds = _finals(by_condition[name], frames)
            gap = statistics.mean(values) - statistics.mean(control)
            p = permutation_p(values, control)
            verdict = (
                "outside the seeds' spread" if p <= SEPARATED_P else "within the seeds' spread"
            )
            lines.append(
                f"| {name} | {seeds} | {_mean_std(values)} | {_mean_std(means)} | {gap:.1f} "
                f"| {p:.2f} | {verdict} |"
            )
            said.append(f"{name.split(' (')[0]} {gap:+.1f} (p {p:.2f}, {verdict})")
        sentence = f"\n{task}, noise {level:g}: " + "; ".join(said) + "."
        sections.append("\n".join([*lines, sentence]))
    return "\n\n".join(sections)
