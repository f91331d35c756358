"""Typed config of ``recipes/sac_cadiff.py`` (hydra structured configs) and presets
(``recipes/checks.py`` checks a config).

Defaults: our CaDiff (docs/method.md §6: the paper's SAC hyperparameters, our measured choices
for the denoisers and the encoder) on HopperBulletEnv-v0-P with noise 0.5, on a frame budget
that finishes on a laptop CPU. Presets (``preset=...``): ``paper`` (the paper's CaDiff, Table
II and Algorithm 1, 600k iterations) and ``pendulum`` (fast CPU sanity task).
``recipes/settings.py`` resolves a config into the settings a run uses.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from recipes.presets import CONTROLS, METHOD_GROUPS, PRESETS, methods, paper_method
from recipes.variants import THETA_OPTIONS_BEFORE

#: The variants of recipes/variants.py (a test checks they are VARIANTS' keys).
Variant = Literal[
    "cadiff",
    "sac",
    "dmbp",
    "dbc",
    "sac_encoder",
    "no_bisim",
    "no_obs_denoise",
    "no_reward_denoise",
]


@dataclass
class EnvConfig:
    name: str = "HopperBulletEnv-v0"  # Gymnasium id (PyBullet ids included)
    # None (full obs), "P" (positions), "V" (velocities); "auto": the task's own (a
    # pomdp-baselines id's mask, none for POPGym's, else "P"), filled in before a run starts
    pomdp: Literal["P", "V", "auto"] | None = "auto"
    obs_noise: float = 0.5  # std of the Gaussian observation noise (raw units)
    reward_noise: float = 0.5  # std of the Gaussian reward noise (raw units)
    # noise the env brings itself (raw units, not added by the library), declared so that
    # delta=auto and the latent-noise estimate see it (variances add to the noise above)
    own_obs_noise: float = 0.0
    own_reward_noise: float = 0.0
    norm_frames: int = 1000  # random frames used to fit observation/reward normalisation


@dataclass
class CollectorConfig:
    total_frames: int = 30_000  # env frames of the whole run
    init_random_frames: int = 5_000  # warm-up frames with uniform random actions
    frames_per_batch: int = 250  # frames collected between two rounds of updates
    # segment length: every this many frames a fresh collector starts on an env seeded by
    # (seed, segment), the only points where a run can resume exactly; checkpoints fall on
    # multiples of it, so the checkpoint period never changes a run's randomness (0: one
    # segment, no periodic checkpoints; docs/recipe.md)
    reseed_every_frames: int = 10_000
    num_workers: int = 1  # > 1: MultiSyncCollector over that many processes
    distributed: bool = False  # collect with torchrl's DistributedCollector (see README)
    distributed_launcher: Literal["mp", "submitit"] = "mp"  # one machine, or SLURM


@dataclass
class BufferConfig:
    size: int = 1_000_000  # replay capacity (paper: 1e6)
    batch_size: int = 64  # paper: 64
    memmap: bool = False  # memory-mapped storage (for 1e6 transitions on small RAM)
    scratch_dir: str | None = None  # where the memmap lives (None: a temp dir)
    # recurrent encoder: blocks of burn_in context + block_targets trained rows (docs/encoder.md)
    burn_in: int = 16
    block_targets: int = 8  # batch_size must be a multiple


@dataclass
class NetworkConfig:
    hidden: int = 256  # width of the 2-layer actor and critic MLPs
    critic_hidden: int | Literal["auto"] = "auto"  # critic width ("auto": hidden; crossq 1024)
    encoder_hidden: int = 64  # GRU width of the encoder zeta
    latent_dim: int = 16  # size of the causal state s_tilde / s_hat
    # zeta: a GRU carried over the episode, trained on replayed blocks, or a GRU over a
    # stored window of `history` steps (docs/encoder.md)
    encoder: Literal["recurrent", "window"] = "recurrent"
    history: int = 16  # window encoder's H (docs/encoder.md: velocity R² 0.95 at noise 0.5)
    # the actor's own encoder beside the critic's, trained by the actor loss (pomdp-baselines'
    # separate RNNs); recurrent baselines only (no theta, no bisimulation)
    separate_encoders: bool = False
    # crossq only: BatchRenorm after each hidden layer of the actor too (TorchRL's and
    # SB3-contrib's CrossQ recipes); it acts on the running statistics (docs/recipe.md)
    actor_batch_renorm: bool = False


@dataclass
class ADMConfig:
    num_steps: int = 500  # diffusion steps K (paper: 500, linear schedule)
    delta: int | Literal["auto"] = "auto"  # theta's noise intensity only ("auto": latent estimate)
    reward_delta: int | Literal["auto"] = "auto"  # phi's ("auto": known reward std / reward scale)
    # denoising on the acting/update path: posterior mean (one call), DDIM or DDPM from delta
    sampler: Literal["tweedie", "ddim", "ddpm"] = "tweedie"
    sampling_steps: int = 2  # DDIM / DDPM steps on the acting/update path
    # theta's four options below: null takes the variant's (recipes/variants.py::
    # theta_options, filled in by validation): the default cadiff's theta is the learned
    # Kalman step on the observation before zeta, guided by the window, gated by SURE; every
    # other variant's (and cadiff's on the latent) latent / carried / diffusion / false.
    # what the RL loss reads (docs/method.md §6): theta's s_hat or the encoder's s_tilde, phi's
    # r_hat or the observed reward. Off on the latent: there they made their inputs worse
    # (docs/method.md §6); they still train and serve the bisimulation. theta on the
    # observation (DMBP's, or before zeta) is always on the path (it is that denoising).
    # Saved configs call it adm.latent_on_path until its rename (load_run_config maps it).
    # "auto" (theta on the observation before zeta only): on while the last evaluation's SURE
    # ratio of theta is below 1, off until the first evaluation (recipes/diagnostics.py)
    state_on_path: bool | Literal["auto"] | None = None
    # what theta denoises beside an encoder: zeta's latent, or the observation before a
    # recurrent zeta (zeta reads theta's output; no paper-form bisimulation, which samples
    # latents: cadiff then has none). DMBP's theta is on the observation whatever this says.
    state_space: Literal["latent", "observation"] | None = None
    # theta's guidance on the observation: its carried previous output and action, the
    # adm.window noisy steps before t with their actions (o_t excluded), or (theta before a
    # recurrent zeta) zeta's latent of step t - 1 and the action, as acting computed them
    guidance: Literal["carried", "window", "latent"] | None = None
    window: int = 4
    # with guidance=latent and the Kalman step: its predictor's loss trains zeta through the
    # latent (a self-predictive loss for the encoder: the gradient table's loss_adm_state row)
    state_trains_zeta: bool = False
    # theta on the observation as a diffusion model, or as the learned Kalman step (a
    # predictor from the same guidance and a per-dimension gain: the control it must beat)
    state_denoiser: Literal["diffusion", "kalman"] | None = None
    # "auto": phi on the path while its running SURE ratio is below 1 (recipes/diagnostics.py)
    reward_on_path: bool | Literal["auto"] = False
    network: Literal["mlp", "unet"] = "mlp"  # the score network
    hidden: int = 64  # score network width (docs/diffusion.md: best quality per FLOP)
    k0: int | Literal["delta"] = 1  # term A's lowest step (paper: 1; "delta": delta + 1)
    low_step_fraction: float = 0.0  # share of term A's steps on k0..k* (needs an int k0)
    term_a_weight: float = 1.0  # term A's weight in the ADM loss (1: paper; 0: term B only)
    guidance_weight: float = 0.0  # classifier-free guidance weight w at sampling
    noise_every: int = 10  # updates between two latent-noise estimates (delta=auto)
    noise_momentum: float = 0.05  # EMA weight of a new latent-noise estimate
    # theta denoises the latent whitened by the latent-noise covariance estimate (the estimate
    # runs whenever delta=auto or whiten=true; a fixed delta is then in whitened units)
    whiten: bool = True
    whiten_reg: float = 0.1  # ridge of that whitening (relative to the mean noise variance)


@dataclass
class BisimConfig:
    form: Literal["paper", "pairwise"] = "paper"  # s_hat_t vs zeta(o_t), or Theorem 1's metric
    state_weight: float = 0.5  # paper form: L_BS = state_weight E[W] (eq. 12: 1/2)
    reward_weight: float = 0.5  # paper form: L_BR = reward_weight E[W] (eq. 12: 1/2)
    c_r: float = 0.005  # pairwise form's reward weight (Theorem 1: c_r + c_s < 1)
    c_s: float = 0.99  # pairwise form's next-state weight (Theorem 1: c_s >= optim.gamma)
    num_samples: int = 2  # M conditional samples per distribution
    generation_steps: int = 2  # DDIM steps of a conditional sample, from x^K
    weight: float | Literal["auto"] = "auto"  # multiplier of the bisimulation losses; "auto": 1 or
    # network.latent_dim (pairwise: its RMS-unit squared error times d = Euclidean units)
    target_tau: float = 0.005  # soft-update rate of the pairwise form's target encoder


@dataclass
class OptimConfig:
    lr: float | Literal["auto"] = "auto"  # every group ("auto": 3e-4 as the paper; crossq 1e-3)
    adam_beta1: float | Literal["auto"] = "auto"  # Adam's beta1 ("auto": 0.9; crossq 0.5)
    gamma: float = 0.99
    tau: float = 0.005  # target soft-update rate
    target_entropy: float | Literal["auto"] = "auto"  # "auto": -action_dim (paper prints 0.2)
    utd_ratio: float = 1.0  # gradient updates per collected frame
    # per-group gradient-norm clip (ours: a critic spike must not shrink the other groups'
    # steps; docs/method.md §6); None: no clipping (the paper)
    max_grad_norm: float | None = 10.0
    policy_delay: int | Literal["auto"] = "auto"  # updates per actor update (td3 2, crossq 3)


@dataclass
class EvalConfig:
    every_frames: int = 5_000  # evaluate every N frames
    episodes: int = 5  # episodes averaged per evaluation
    max_steps: int = 1_000  # step cap of an evaluation episode


@dataclass
class LoggerConfig:
    backend: Literal["csv", "tensorboard", "wandb"] = "csv"
    log_dir: str = "runs"  # root of the experiment folders
    exp_name: str | None = None  # None: <variant>_<env>_<seed>
    progress_bar: bool = True


@dataclass
class CheckpointConfig:
    every_frames: int = 10_000  # 0 disables periodic checkpoints
    save_buffer: bool = True  # include the replay buffer (resume is exact only with it)


@dataclass
class Config:
    variant: Variant = "cadiff"  # what the agent is made of (recipes/variants.py)
    algo: Literal["sac", "td3", "crossq"] = "sac"  # the TorchRL loss behind the front-end
    zeta_grad: Literal["both", "critic", "bisim"] = "both"  # what trains zeta (paper Alg. 1: bisim)
    seed: int = 0
    device: str = "cpu"  # "cpu" or "cuda"
    compile: bool = False  # torch.compile the update
    threads: int = 1  # torch intra-op threads (1 is fastest for these small nets on CPU)
    # a checkpoint to continue from, or "auto": continue the run folder's own checkpoint if
    # there is one, skip a finished run (recipes/rundir.py)
    resume: str | None = None
    stop_after_frames: int | None = None  # stop (with a checkpoint) at this frame count
    code_commit: str | None = None  # git commit of the code (None: read from git at start)
    env: EnvConfig = field(default_factory=EnvConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    adm: ADMConfig = field(default_factory=ADMConfig)
    bisim: BisimConfig = field(default_factory=BisimConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    # hydra: the preset group (package _global_) is merged over these defaults
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"preset": "default"}])


def _literal_values(hint) -> tuple | None:
    """The allowed values of a ``Literal[...]`` hint (``None`` last for ``... | None``), or
    None when ``hint`` is not one (``int | Literal["auto"]`` is not)."""
    if typing.get_origin(hint) is Literal:
        return typing.get_args(hint)
    args = typing.get_args(hint)
    is_union = typing.get_origin(hint) in (typing.Union, types.UnionType)
    if not is_union or not all(typing.get_origin(a) is Literal or a is type(None) for a in args):
        return None
    values = tuple(v for a in args if a is not type(None) for v in typing.get_args(a))
    return (*values, None) if type(None) in args else values


@functools.cache
def _schema(cls: type) -> type:
    """``cls`` as OmegaConf can type-check it: OmegaConf 2.3 rejects ``Literal``, so a
    ``Literal`` of strings becomes ``str`` (``| None`` kept) and a union with one becomes
    ``Any``; :func:`validate` checks the values against the ``Literal`` (:func:`choices`)."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            sub = _schema(hint)
            fields.append((f.name, sub, field(default_factory=sub)))
            continue
        values = _literal_values(hint)
        if values is not None:
            hint = (str | None) if None in values else str
        elif any(typing.get_origin(a) is Literal for a in typing.get_args(hint)):
            hint = Any  # e.g. int | Literal["auto"]: validate checks it
        fields.append((f.name, hint, f))
    return dataclasses.make_dataclass(cls.__name__, fields)


def structured():
    """The default config as an OmegaConf node (what hydra starts from)."""
    return OmegaConf.structured(_schema(Config))


#: today's field -> its name in the configs saved before it was renamed
FORMER_NAMES = {"adm.state_on_path": "adm.latent_on_path"}


def select(cfg, path: str, default: Any = None) -> Any:
    """``OmegaConf.select`` of ``path`` in a saved config, under its former name where it was
    saved before a rename (:data:`FORMER_NAMES`); ``default`` where it has neither."""
    absent = object()
    value = OmegaConf.select(cfg, path, default=absent)
    if value is absent and path in FORMER_NAMES:
        value = OmegaConf.select(cfg, FORMER_NAMES[path], default=absent)
    return default if value is absent else value


def load_run_config(path: str | Path):
    """A run's saved ``config.yaml`` in today's schema, to rerun it: fields added since it
    was written take their defaults and a field renamed since its new name
    (:data:`FORMER_NAMES`); every option added since runs record ``code_commit``
    defaults to the behaviour before it (benchmarks/results/fingerprints.md); a field
    the schema no longer has is refused. A config without ``code_commit`` predates that
    (theta's place on the RL path got a field then, with a new default) and is refused."""
    saved = typing.cast(DictConfig, OmegaConf.load(path))
    if OmegaConf.select(saved, "code_commit", default=None) is None:
        raise ValueError(
            f"{path}: code_commit: expected the commit the run was written by; a config without "
            "one predates the options added since, whose defaults may not be its behaviour: "
            "run it at its own version of the code"
        )
    for name, former in FORMER_NAMES.items():
        group, old = former.split(".")
        if old in saved.get(group, {}):
            OmegaConf.update(saved, name, saved[group].pop(old), merge=True)
    for name, before in THETA_OPTIONS_BEFORE.items():  # written before theta's options
        if OmegaConf.select(saved, f"adm.{name}", default=None) is None:
            OmegaConf.update(saved, f"adm.{name}", before, merge=True)
    if OmegaConf.select(saved, "collector.reseed_every_frames", default=None) is None:
        # written before the option: its segments were its checkpoint period (0: one segment)
        OmegaConf.update(
            saved, "collector.reseed_every_frames", saved.checkpoint.every_frames, merge=True
        )
    return OmegaConf.merge(structured(), saved)


def choices(cls: type = Config, prefix: str = "") -> dict[str, tuple]:
    """``field path -> allowed values`` of every field typed ``Literal[...]`` (or ``| None``)."""
    out: dict[str, tuple] = {}
    for name, hint in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            out.update(choices(hint, f"{prefix}{name}."))
        elif (values := _literal_values(hint)) is not None:
            out[prefix + name] = values
    return out


#: hydra's config folder of the recipe: the sweep grids (``experiment/``)
CONF_DIR = Path(__file__).resolve().parent / "conf"


def compose(overrides: list[str]):
    """The config ``python recipes/sac_cadiff.py <overrides>`` gets, composed by hydra (groups
    such as ``+experiment=campaign_tier1`` and ``+method=paper`` included)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF_DIR), version_base=None):
        cfg = hydra_compose("config", overrides=overrides)
    GlobalHydra.instance().clear()
    return cfg


def _sweep(experiment: str) -> list:
    """The experiment's sweep axes as hydra parses them, then the command line's
    ``+experiment=<experiment>`` (hydra's basic sweeper puts them in this order)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    params = OmegaConf.load(CONF_DIR / "experiment" / f"{experiment}.yaml").hydra.sweeper.params
    lines = [*(f"{k}={v}" for k, v in params.items()), f"+experiment={experiment}"]
    return OverridesParser.create().parse_overrides(lines)


def grid(experiment: str) -> dict[str, list[str]]:
    """An experiment's sweep axes, ``name -> values``, in its order (the experiment's own
    file: its ``hydra.sweeper.params``)."""
    return {
        o.get_key_element(): [str(v) for v in o.sweep_string_iterator()]
        for o in _sweep(experiment)
        if o.is_sweep_override()
    }


def grid_overrides(experiment: str) -> list[list[str]]:
    """One override list per job of ``python recipes/sac_cadiff.py -m +experiment=<name>``,
    as hydra's basic sweeper launches them: the same lists in the same order (the first axis
    outermost)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

    return BasicSweeper.split_arguments(_sweep(experiment), None)[0]


@functools.cache
def register_configs() -> None:
    """Registers ``Config`` as hydra's primary ``config``, the ``preset`` and the ``method``
    groups, once per process (hydra's ConfigStore outlives each compose; registering again
    would only warn of the collision at every :func:`compose`)."""
    cs = ConfigStore.instance()
    cs.store(name="config", node=_schema(Config))
    for name, overrides in PRESETS.items():
        cs.store(group="preset", name=name, node=overrides, package="_global_")
    for name, overrides in methods().items():
        cs.store(group="method", name=name, node=overrides, package="_global_")


__all__ = ["CONF_DIR", "CONTROLS", "METHOD_GROUPS", "PRESETS", "Config", "Variant", "choices",
           "compose", "grid", "grid_overrides", "load_run_config", "methods", "paper_method",
           "register_configs", "structured"]  # fmt: skip
