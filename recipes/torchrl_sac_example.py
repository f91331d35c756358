"""A plain TorchRL SAC script on a perturbed POMDP: only the env construction is ours.

The rest is TorchRL's own SAC pattern (``sota-implementations/sac``): ``Collector``,
``ReplayBuffer``, ``SACLoss``, ``SoftUpdate``, evaluation, a TorchRL logger. What changes,
and why, is in ``docs/torchrl_scripts.md``:

1. the workers are built by ``make_env`` inside TorchRL's ``EnvCreator`` / ``ParallelEnv``;
2. ``train_env.set_seed(seed)`` seeds every worker's physics *and* noise (its own stream);
3. the evaluation env gets its own seed, so it never replays the training noise;
4. both returns are logged: ``episode_reward`` (perturbed, what the agent was paid) and
   ``episode_reward_clean`` (the task's own reward, what to report).

Usage: python recipes/torchrl_sac_example.py [--frames 20000] [--num-envs 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import functools
import tempfile

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvCreator, ExplorationType, ParallelEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate
from torchrl.record.loggers import get_logger

from cadiff_torchrl import make_env

ENV_ID, POMDP, NOISE = "Pendulum-v1", "P", 0.1
#: Offset of the evaluation env's seed: another seed is another noise stream.
EVAL_SEED_OFFSET = 10_000


def env_maker(seed: int):
    """One worker: the perturbed POMDP, clean copies kept for evaluation."""
    return make_env(ENV_ID, pomdp=POMDP, obs_noise=NOISE, reward_noise=NOISE, seed=seed)


def make_environments(seed: int, num_envs: int):
    train = ParallelEnv(num_envs, EnvCreator(functools.partial(env_maker, seed)))
    train.set_seed(seed)  # reaches every worker's noise stream, not only the physics
    evaluation = env_maker(seed + EVAL_SEED_OFFSET)
    return train, evaluation


def make_sac_modules(env, hidden: int = 64):
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[hidden] * 2))
    net.append(NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[hidden] * 2),
        in_keys=["observation", "action"],
    )
    return actor, qvalue


def evaluate(env, actor, episodes: int = 2) -> tuple[float, float]:
    """Mean (perturbed, clean) episode return of the deterministic policy."""
    perturbed, clean = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(200, actor)
            perturbed.append(float(td["next", "episode_reward"][-1]))
            clean.append(float(td["next", "episode_reward_clean"][-1]))
    return sum(perturbed) / episodes, sum(clean) / episodes


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--eval-every", type=int, default=5_000, help="frames")
    parser.add_argument("--log-dir", default=None)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    train_env, eval_env = make_environments(args.seed, args.num_envs)
    actor, qvalue = make_sac_modules(eval_env)
    loss = SACLoss(actor, qvalue, action_spec=eval_env.action_spec_unbatched)
    loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss, eps=0.995)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    frames_per_batch = 100 * args.num_envs
    collector = Collector(
        train_env,
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=args.frames,
        init_random_frames=min(1_000, args.frames // 2),
        auto_register_policy_transforms=False,  # the env is complete as built
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=args.batch_size)
    log_dir = args.log_dir or tempfile.mkdtemp(prefix="torchrl_sac_example_")
    logger = get_logger("csv", logger_name=log_dir, experiment_name="sac_perturbed_pomdp")
    frames, next_eval, last = 0, args.eval_every, {}
    for data in collector:
        frames += data.numel()
        buffer.extend(data.reshape(-1))
        done = data["next", "done"]
        if done.any():  # training episodes: both returns, as TorchRL's scripts log one
            for key, name in (("episode_reward", "perturbed"), ("episode_reward_clean", "clean")):
                value = float(data["next", key][done].mean())
                logger.log_scalar(f"train/return_{name}", value, step=frames)
        if frames > collector.init_random_frames:
            for _ in range(frames_per_batch // 10):
                losses = loss(buffer.sample())
                total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
                optim.zero_grad()
                total.backward()
                optim.step()
                target.step()
        if frames >= next_eval or frames >= args.frames:
            next_eval += args.eval_every
            perturbed, clean = evaluate(eval_env, actor)
            logger.log_scalar("eval/return_perturbed", perturbed, step=frames)
            logger.log_scalar("eval/return_clean", clean, step=frames)
            last = {
                "frames": frames,
                "eval/return_perturbed": perturbed,
                "eval/return_clean": clean,
            }
            print(f"frames {frames}: eval return perturbed {perturbed:.1f}, clean {clean:.1f}")
    collector.shutdown()
    eval_env.close()
    last["log_dir"] = log_dir  # type: ignore[assignment]
    return last


if __name__ == "__main__":
    main()
