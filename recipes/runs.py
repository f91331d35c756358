"""A sweep's committed runs as the tables read them: one record per run (its config fields
and its clean-return curve), its label, and which runs of an experiment's grid are left."""

from __future__ import annotations

import csv
from pathlib import Path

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
    optim and zeta_grad fields; the budget and the task may differ; theta's options a run
    saved before they existed ran as :data:`~recipes.variants.THETA_OPTIONS_BEFORE`)."""
    from recipes.config import paper_method, select
    from recipes.variants import THETA_OPTIONS_BEFORE

    flat = OmegaConf.to_container(OmegaConf.create(paper_method()))
    assert isinstance(flat, dict)
    for group, values in flat.items():
        fields = values if isinstance(values, dict) else {None: values}
        for name, value in fields.items():
            path = group if name is None else f"{group}.{name}"
            absent = THETA_OPTIONS_BEFORE.get(name, "<absent>") if group == "adm" else "<absent>"
            if select(cfg, path, default=absent) != value:
                return False
    return True


def variant_label(cfg) -> str:
    """``variant`` (``@algo`` behind TD3 or CrossQ), plus ``paper`` for the paper's method
    (``preset=paper``), else the bisimulation form / zeta_grad / k0 / separate encoders /
    replayed blocks where they are not the defaults and ``on-path`` for denoisers the RL loss
    reads (runs of versions before the field existed had them there), and the reward noise
    where it is not the observations' (the headroom runs)."""
    from recipes.config import select

    if _is_paper_method(cfg):
        return f"{cfg.variant}[paper]"
    extra = []
    on_path = select(cfg, "adm.state_on_path", default=True)  # absent: it was on the path
    if on_path is True and cfg.variant in ("cadiff", "no_reward_denoise"):
        extra.append("on-path")
    if OmegaConf.select(cfg, "adm.state_space", default="latent") == "observation" and (
        cfg.variant in ("cadiff", "no_bisim", "no_reward_denoise")
    ):
        extra.append("theta-obs")
    if OmegaConf.select(cfg, "adm.state_denoiser", default="diffusion") == "kalman":
        extra.append("kalman")
    if OmegaConf.select(cfg, "adm.state_on_path", default=False) == "auto":
        extra.append("gated")
    if OmegaConf.select(cfg, "adm.guidance", default="carried") == "window":
        extra.append(f"window={cfg.adm.window}")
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


def grid_runs(experiment: str, log_dir: Path) -> tuple[list[str], list[str]]:
    """The run folders of an experiment's grid, in its sweep order (named as the recipe
    names them), and those of them without a ``summary.json`` under ``log_dir``."""
    from recipes.config import compose, grid_overrides
    from recipes.rundir import default_exp_name

    names = [default_exp_name(compose(overrides)) for overrides in grid_overrides(experiment)]
    return names, [name for name in names if not (log_dir / name / "summary.json").is_file()]
