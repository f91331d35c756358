"""Train SAC on the denoised causal state of a perturbed POMDP (CaDiff, docs/method.md §4-5).

    python recipes/sac_cadiff.py                                  # default: Hopper-P, noise 0.5
    python recipes/sac_cadiff.py preset=pendulum variant=sac       # fast CPU sanity run
    python recipes/sac_cadiff.py env.name=AntBulletEnv-v0 env.pomdp=V variant=dbc
    python recipes/sac_cadiff.py -m variant=cadiff,sac seed=0,1,2  # a sweep

Training runs in *segments* of ``collector.reseed_every_frames`` frames. Each segment starts
a fresh collector on an env seeded by ``(seed, segment)``; checkpoints fall on segment
boundaries, so a run resumed from one replays exactly what an uninterrupted run does, and
the checkpoint period never changes what a run draws (docs/recipe.md).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from cadiff_torchrl import build_replay_buffer, keys
from recipes import checkpoint, diagnostics, rundir
from recipes.agent import Agent
from recipes.builders import (
    EnvStats,
    build_collector,
    build_env,
    build_logger,
    env_factory,
    fit_env_stats,
    purpose_seed,
    seed_everything,
)
from recipes.checks import validate
from recipes.config import PRESETS, methods, register_configs, structured
from recipes.machine import machine
from recipes.settings import resolve_run


def make_config(
    preset: str = "default", overrides: list[str] | None = None, method: str | None = None
) -> DictConfig:
    """The config ``python recipes/sac_cadiff.py preset=<preset> [+method=<method>]
    <overrides>`` would get."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    if method is not None and method not in methods():
        raise ValueError(f"method: expected one of {sorted(methods())}, got {method!r}")
    chosen = methods()[method] if method is not None else {}
    dotlist = OmegaConf.from_dotlist(overrides or [])
    return OmegaConf.merge(structured(), PRESETS[preset], chosen, dotlist)


class Trainer:
    """One run: the agent, its optimiser, replay buffer, logger and counters."""

    def __init__(self, cfg: DictConfig) -> None:
        if cfg.code_commit is None:
            cfg.code_commit = rundir.code_commit()
        self.cfg = cfg
        # 1. the config resolved once: validated, every "auto" filled, the agent's spec
        run = resolve_run(cfg)
        for message in run.warnings:
            warnings.warn(message, UserWarning, stacklevel=2)
        # 2. the run's folder and the checkpoint it resumes from
        self.exp_dir = rundir.path(cfg)
        self.ckpt_path = self.exp_dir / rundir.CHECKPOINT
        resume_from = cfg.resume
        if cfg.resume == "auto":
            rundir.check_same_run(self.exp_dir, cfg)
            resume_from = self.ckpt_path if self.ckpt_path.is_file() else None
        resume_state = checkpoint.read(resume_from) if resume_from else None
        stats = None
        if resume_state is not None:  # another run's checkpoint is refused before any change
            stats = EnvStats(**resume_state["env_stats"])
            identity = checkpoint.identity(cfg, stats, run.spec.state_dim(stats.obs_dim))
            checkpoint.verify(resume_from, resume_state, identity)
        if resume_from or cfg.resume == "auto":  # rows past the checkpoint are replayed
            frames = resume_state["counters"]["frames"] if resume_state else 0
            rundir.truncate_scalars(self.exp_dir, frames)
        # 3. the logger, the seeds and the task's statistics (the checkpoint's, or fitted on
        # random-policy frames)
        self.logger = build_logger(cfg, self.exp_dir.name, str(self.exp_dir.parent))
        torch.set_num_threads(cfg.threads)
        seed_everything(cfg.seed)
        if stats is None:
            stats = fit_env_stats(cfg, purpose_seed(cfg.seed, "normalisation"))
        self.stats = stats
        # 4. the agent, its optimiser and its replay (the encoder's layout), then the state
        self.agent = Agent(cfg, self.stats, run)
        self.agent.to(cfg.device)
        self.optimizer = self.agent.optimizer
        buf = cfg.buffer
        self.buffer = build_replay_buffer(
            run.spec, buf.size, buf.batch_size, memmap=buf.memmap, scratch_dir=buf.scratch_dir
        )
        self.loss_fn = torch.compile(self.agent.loss) if cfg.compile else self.agent.loss
        # TD3 updates the actor and the targets every 2nd update, CrossQ its actor every 3rd
        self.policy_delay = run.settings["optim.policy_delay"]
        gated = run.settings.get("phi.on_path") == "auto"
        self.sure_gate = diagnostics.SureGate() if gated else None
        self.state_gate = None  # adm.state_on_path=auto: theta-first, by the evaluations' SURE
        if run.settings.get("theta.on_path") == "auto":
            self.state_gate = diagnostics.SureGate(momentum=1.0, name="obs", switch="state_on_path")
        self.frames = self.updates = self.segment = 0
        self.update_credit = 0.0
        self.last_eval_frame = 0
        if resume_state is not None:  # the modules, the optimiser, the buffer, the RNG...
            counters = checkpoint.restore(resume_from, resume_state, self)
            self.frames, self.updates = counters["frames"], counters["updates"]
            self.segment, self.last_eval_frame = counters["segment"], counters["last_eval_frame"]
            self.update_credit = float(resume_state["update_credit"])
        self.exp_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, self.exp_dir / "config.yaml")  # read by recipes/tables.py

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        return {
            "identity": checkpoint.identity(self.cfg, self.stats, self.agent.state_dim),
            "agent": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {
                "frames": self.frames,
                "updates": self.updates,
                "segment": self.segment,
                "last_eval_frame": self.last_eval_frame,
            },
            "update_credit": self.update_credit,
            "sure_gate": self.sure_gate.state() if self.sure_gate is not None else -1.0,
            "state_gate": self.state_gate.state() if self.state_gate is not None else -1.0,
            "rng_torch": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "env_stats": asdict(self.stats),
        }

    def save_checkpoint(self, path: Path | None = None) -> None:
        buffer = self.buffer if self.cfg.checkpoint.save_buffer else None
        checkpoint.save(path or self.ckpt_path, self.state(), buffer)

    # ------------------------------------------------------------------ update
    def update(self, diagnose: bool = False) -> dict[str, float]:
        """One gradient step; with ``diagnose``, also the gradient each loss sends into zeta."""
        agent = self.agent
        batch = self.buffer.sample_batch().to(self.cfg.device)
        agent.before_update(batch, self.updates)
        losses = self.loss_fn(batch)
        # every entry in one tensor: one device sync per update for the NaN check and the logs
        values = torch.stack([v.detach().float() for v in losses.values()]).tolist()
        logged = dict(zip(losses.keys(), values, strict=True))
        for name, value in logged.items():
            if not math.isfinite(value):
                raise FloatingPointError(f"{name} is {value} at frame {self.frames}: stopping")
        names = [n for n in losses.keys() if n.startswith("loss_")]  # noqa: SIM118
        update_actor = self.updates % self.policy_delay == 0
        if not update_actor:  # the actor (and its temperature) wait for their turn
            names = [n for n in names if n not in ("loss_actor", "loss_alpha")]
        weights = agent.loss.weights(names)
        grads = diagnostics.zeta_gradients(agent, losses, weights) if diagnose else {}
        self.optimizer.zero_grad(set_to_none=True)
        agent.loss.backward(losses, weights=weights)
        clip = self.cfg.optim.max_grad_norm
        for group in self.optimizer.param_groups if clip is not None else ():
            # per module group: a large critic gradient must not shrink the actor's, the
            # ADM's or the encoder's steps (ours; preset=paper does not clip)
            torch.nn.utils.clip_grad_norm_(group["params"], clip)
        self.optimizer.step()
        if agent.target_updater is not None and update_actor:
            agent.target_updater.step()
        agent.after_update()
        self.updates += 1
        return {**logged, **grads}

    # ------------------------------------------------------------------ eval
    def eval_env(self) -> EnvBase:
        """The evaluation env at the current frame count (its own seed, clean copies kept)."""
        seed = purpose_seed(self.cfg.seed, "eval", self.frames)
        return build_env(self.cfg, self.stats, self.agent.env_transforms(), seed=seed)

    def evaluate(self) -> dict[str, float]:
        """Deterministic episodes on an env with its own seed: clean and perturbed returns."""
        cfg = self.cfg
        env = self.eval_env()
        policy = self.agent.policy()
        clean, perturbed, episodes = [], [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for _ in range(cfg.eval.episodes):
                td = env.rollout(cfg.eval.max_steps, policy, break_when_any_done=True)
                clean.append(float(td[keys.NEXT, "episode_reward_clean"][-1].sum()))
                perturbed.append(float(td[keys.NEXT, "episode_reward"][-1].sum()))
                episodes.append(td)
        env.close()
        quality = diagnostics.denoising_quality(
            self.agent, episodes, reward_scale=self.stats.reward_scale
        )
        if self.state_gate is not None:  # theta's place during these episodes, then the gate's
            quality["theta_on_path"] = float(self.agent.frontend.state_on_path)
            quality.update(self.state_gate.step(self.agent.frontend, quality))
        return {
            "eval/return_clean": sum(clean) / len(clean),
            "eval/return_perturbed": sum(perturbed) / len(perturbed),
            **{f"eval/{k}": v for k, v in quality.items()},
        }

    # ------------------------------------------------------------------ loop
    def segment_frames(self) -> int:
        """Frames to the next segment boundary (a multiple of collector.reseed_every_frames)."""
        total = self.cfg.collector.total_frames
        every = self.cfg.collector.reseed_every_frames or total
        return min(every - self.frames % every, total - self.frames)

    def checkpoint_due(self) -> bool:
        """Whether the segment that just ended is followed by a periodic checkpoint."""
        every = self.cfg.checkpoint.every_frames
        done = self.frames >= self.cfg.collector.total_frames
        return every > 0 and (self.frames % every == 0 or done)

    def run(self) -> dict[str, float]:
        cfg = self.cfg
        pbar = tqdm(
            total=cfg.collector.total_frames,
            initial=self.frames,
            disable=not cfg.logger.progress_bar,
            desc=f"{cfg.variant} {cfg.env.name}",
            dynamic_ncols=True,
        )
        start, start_frames = time.perf_counter(), self.frames
        metrics: dict[str, float] = {}
        try:
            while self.frames < cfg.collector.total_frames:
                stopped = self._run_segment(pbar, metrics)
                if stopped or self.checkpoint_due():
                    self.save_checkpoint()
                if stopped:
                    break
        except KeyboardInterrupt:
            # A separate file: the last periodic checkpoint is the one that resumes exactly.
            path = self.exp_dir / "interrupted.pt"
            self.save_checkpoint(path)
            pbar.write(f"interrupted at frame {self.frames}: checkpoint {path}")
            raise
        finally:
            pbar.close()
        elapsed = time.perf_counter() - start
        summary = {
            "frames": self.frames,
            "updates": self.updates,
            "fps": (self.frames - start_frames) / max(elapsed, 1e-9),
            **metrics,
            "machine": machine(),  # of the process that ended the run
        }
        if self.frames >= cfg.collector.total_frames:
            rundir.write_summary(self.exp_dir, summary)  # resume=auto skips the run from now on
        shown = [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()]
        print("summary: " + ", ".join(s for s in shown if not s.startswith("machine=")))
        return summary

    def _run_segment(self, pbar, metrics: dict[str, float]) -> bool:
        cfg = self.cfg
        seed = purpose_seed(cfg.seed, "segment", self.segment)
        collector = build_collector(
            cfg,
            functools.partial(env_factory, cfg, self.stats, self.agent.env_transforms()),
            self.agent.policy(),
            seed=seed,
            frames=self.segment_frames(),
            init_random_frames=max(0, cfg.collector.init_random_frames - self.frames),
        )
        stopped = False
        try:
            for data in collector:
                self._after_batch(data, metrics)
                collector.update_policy_weights_()  # workers act with the new parameters
                pbar.update(data.numel())
                pbar.set_postfix(
                    {k.split("/", 1)[-1]: f"{v:.3g}" for k, v in metrics.items()}, refresh=False
                )
                if cfg.stop_after_frames and self.frames >= cfg.stop_after_frames:
                    stopped = True
                    break
        finally:
            collector.shutdown()
        self.segment += 1
        return stopped

    def store(self, data: TensorDictBase) -> None:
        """Extend the replay buffer with a collector batch (or rollout), as the spec's replay
        layout keeps it (blocks of consecutive steps for the recurrent encoder)."""
        self.buffer.store(data)

    def _after_batch(self, data: TensorDict, metrics: dict[str, float]) -> None:
        cfg = self.cfg
        self.store(data)
        self.frames += data.numel()
        logged: dict[str, float] = {}
        if self.frames >= cfg.collector.init_random_frames:
            # SURE on the newest batch, before an update trains on it (recipes/diagnostics.py)
            sure = diagnostics.sure_ratios(diagnostics.sure_sums(self.agent, data.reshape(-1)))
            if self.sure_gate is not None:  # adm.reward_on_path=auto
                sure.update(self.sure_gate.step(self.agent.frontend, sure))
            logged.update({f"train/{k}": v for k, v in sure.items()})
            # the Kalman step's gain from these steps, before an update trains on them
            logged.update(
                {
                    f"train/{k}": v
                    for k, v in self.agent.frontend.calibrate(data.reshape(-1)).items()
                }
            )
            self.update_credit += data.numel() * cfg.optim.utd_ratio
            n = math.floor(self.update_credit)
            self.update_credit -= n
            sums: dict[str, float] = {}
            for i in range(n):
                for k, v in self.update(diagnose=i == n - 1).items():
                    sums[k] = sums.get(k, 0.0) + v
            # gradient diagnostics come from the last update of the round only
            logged.update(
                {f"train/{k}": v / (1 if k.startswith("grad_zeta") else n) for k, v in sums.items()}
            )
        if (
            self.frames - self.last_eval_frame >= cfg.eval.every_frames
            or self.frames >= cfg.collector.total_frames
        ):
            self.last_eval_frame = self.frames
            logged.update(self.evaluate())
        for name, value in logged.items():
            self.logger.log_scalar(name, value, step=self.frames)
        metrics.update(logged)


def main(cfg: DictConfig) -> dict[str, float]:
    """Train one run of ``cfg``; returns the final summary (frames, updates, fps, last metrics).

    With ``resume=auto``, a run whose folder holds a finished run of the same config is
    skipped (its summary is returned) and an unfinished one continues (recipes/rundir.py).
    """
    if cfg.resume == "auto":
        validate(cfg)
        if cfg.code_commit is None:
            cfg.code_commit = rundir.code_commit()
        folder = rundir.path(cfg)
        done = rundir.finished_summary(folder, cfg.collector.total_frames)
        if done is not None:
            rundir.check_same_run(folder, cfg)  # (a run that continues: the Trainer checks)
            print(f"resume=auto: {folder} finished at {done['frames']} frames: skipped")
            return done
    trainer = Trainer(cfg)
    return trainer.run()


register_configs()


@hydra.main(version_base=None, config_path="conf", config_name="config")
def _cli(cfg: DictConfig) -> None:
    main(cfg)


if __name__ == "__main__":
    _cli()
