"""A run's folder, and what ``resume=auto`` reads in it to continue a run or skip it.

``<logger.log_dir>/<logger.exp_name>/`` holds ``config.yaml`` (the run's config, written at
start), ``checkpoint.pt`` and its buffer folder (every ``checkpoint.every_frames``),
``scalars/**.csv`` (the CSV logger: ``step,value`` rows) and ``summary.json`` (written
when the run reaches ``collector.total_frames``).

With ``resume=auto`` a run continues from the folder's checkpoint when there is one (and
starts afresh otherwise), after checking that the folder holds a run of the same config;
the logged rows after the checkpoint's frame (the lost segment, which the continued run
replays exactly) are dropped first. A run whose summary already reaches
``collector.total_frames`` is skipped: a sweep or a requeued job can be launched again and
again, and only unfinished runs do work.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from cadiff_torchrl import default_mask
from recipes.checkpoint import CheckpointMismatch
from recipes.config import BufferConfig
from recipes.variants import theta_options

#: Fields a continued run may change: they steer how far and how visibly a run goes, not
#: what it computes (``collector.total_frames`` lengthens a finished run).
RUN_CONTROL = ("resume", "collector.total_frames", "stop_after_frames", "logger.progress_bar")

CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"


#: The recipe's default replayed blocks: (burn-in, trained rows).
_DEFAULT_BLOCKS = (BufferConfig.burn_in, BufferConfig.block_targets)


def _theta_tag(cfg) -> str:
    """theta on the observation before zeta (``_tobs``), the Kalman step in its place
    (``_kalman``), its SURE gate (``_gated``), its window guidance (``_w<k>``) or zeta's
    latent as its guidance (``_zl``; ``_zlz`` when its loss trains zeta); theta's null
    options are the variant's (:func:`~recipes.variants.theta_options`)."""
    options, adm = theta_options(cfg), cfg.adm
    tag = "_tobs" if options["state_space"] == "observation" else ""
    tag += "_kalman" if options["state_denoiser"] == "kalman" else ""
    tag += "_gated" if options["state_on_path"] == "auto" else ""
    guidance = options["guidance"]
    if guidance == "latent":
        return tag + ("_zlz" if adm.get("state_trains_zeta", False) else "_zl")
    return tag + (f"_w{adm.window}" if guidance == "window" else "")


def default_exp_name(cfg) -> str:
    """The run folder: ``<variant>[_<algo>][_<form>][_z<zeta_grad>][_sep][_blocks<B>+<T>]``
    ``[_tobs][_kalman][_gated][_w<k>|_zl|_zlz]``, then
    ``_<env>_<pomdp>_n<noise>_r<reward noise>_d<delta>_s<seed>`` (the bracketed tags only
    where not tier 1's: separate actor and critic encoders, the replayed blocks' burn-in
    and trained rows, theta on the observation, the Kalman step in its place, its gate, its
    window or latent guidance; the default cadiff's theta has the four theta tags).

    Noise, delta, a non-default algo, bisimulation form, ``zeta_grad`` and the recurrent
    control's options are in the name so that sweeps over them don't collide.
    """
    env, buf = cfg.env, cfg.buffer
    pomdp = default_mask(env.name) if env.pomdp == "auto" else env.pomdp  # as validate fills it
    blocks = (buf.burn_in, buf.block_targets)
    tags = "".join(
        [
            f"_{cfg.algo}" if cfg.algo != "sac" else "",
            f"_{cfg.bisim.form}" if cfg.bisim.form != "paper" else "",
            f"_z{cfg.zeta_grad}" if cfg.zeta_grad != "both" else "",
            "_sep" if cfg.network.separate_encoders else "",
            f"_blocks{blocks[0]}+{blocks[1]}" if blocks != _DEFAULT_BLOCKS else "",
            _theta_tag(cfg),
        ]
    )
    return (
        f"{cfg.variant}{tags}_{env.name}_{pomdp}_n{env.obs_noise}_r{env.reward_noise}"
        f"_d{cfg.adm.delta}_s{cfg.seed}"
    )


def path(cfg: DictConfig) -> Path:
    """The run's folder."""
    return Path(cfg.logger.log_dir) / (cfg.logger.exp_name or default_exp_name(cfg))


def _flat(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix.removesuffix("."): node}


def config_diffs(saved: DictConfig, cfg: DictConfig) -> list[str]:
    """``field: saved vs now`` for each field (outside :data:`RUN_CONTROL`) that differs."""
    before = _flat(OmegaConf.to_container(saved, resolve=True))
    now = _flat(OmegaConf.to_container(cfg, resolve=True))
    return [
        f"{k}: {before.get(k, '<absent>')!r} vs {now.get(k, '<absent>')!r}"
        for k in sorted(set(before) | set(now))
        if k not in RUN_CONTROL and before.get(k, "<absent>") != now.get(k, "<absent>")
    ]


def check_same_run(folder: Path, cfg: DictConfig) -> None:
    """Refuse to continue (or skip) the run in ``folder`` if it was started with another
    config or at another code commit (``cfg.code_commit`` must be filled in)."""
    saved_path = folder / "config.yaml"
    if not saved_path.is_file():
        return
    diffs = config_diffs(OmegaConf.load(saved_path), cfg)
    if diffs:
        raise CheckpointMismatch(
            f"resume=auto: {str(folder)!r} holds a run of another config ({'; '.join(diffs)}); "
            "run the same config (and code commit) to continue it, or give this one another "
            "logger.exp_name"
        )


def finished_summary(folder: Path, total_frames: int) -> dict[str, Any] | None:
    """The summary of a run in ``folder`` that reached ``total_frames``, else None."""
    summary_path = folder / SUMMARY
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    return summary if summary.get("frames", 0) >= total_frames else None


def write_summary(folder: Path, summary: dict[str, Any]) -> None:
    tmp = folder / (SUMMARY + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1, sort_keys=True))
    os.replace(tmp, folder / SUMMARY)


def truncate_scalars(folder: Path, frames: int) -> None:
    """Keep only the logged rows at steps <= ``frames`` (and drop a row a kill cut short)."""
    for csv_path in sorted((folder / "scalars").rglob("*.csv")):
        lines = csv_path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if _step(line, frames)]
        if len(kept) != len(lines):
            tmp = csv_path.with_name(csv_path.name + ".tmp")
            tmp.write_text("".join(kept))
            os.replace(tmp, csv_path)


def _step(line: str, frames: int) -> bool:
    """Whether ``line`` is a ``step,value`` row at a step <= ``frames`` (a row a kill cut
    short is always past the checkpoint: each row is flushed before the next checkpoint)."""
    step, _, value = line.rstrip("\n").partition(",")
    try:
        float(value)
        return int(float(step)) <= frames
    except ValueError:
        return False


def code_commit() -> str:
    """The git commit the recipe runs from (``+dirty`` with uncommitted changes), or
    ``"unknown"`` outside a git checkout."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git(
            "status", "--porcelain", "--untracked-files=no", "--", "cadiff_torchrl", "recipes"
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}+dirty" if dirty else commit
