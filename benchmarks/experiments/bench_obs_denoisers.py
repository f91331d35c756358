"""Observation denoisers before zeta, measured offline on one task's data before any is put on
the RL path (issue: "mechanism first"): how far each moves the noisy observation toward the
clean one, by MSE, by SURE (from the noisy data alone) and by the information ratio (which
rescaling cannot pass), on held-out steps.

    python benchmarks/experiments/bench_obs_denoisers.py --task HopperBulletEnv-v0
    python benchmarks/experiments/bench_obs_denoisers.py --task AntBulletEnv-v0 \
        --policy runs/campaign/sac_encoder_AntBulletEnv-v0_P_n0.5_r0.0_dauto_s0

Data: steps of the task at the recipe's default perturbation (``-P``, noise 0.5), normalised as
a run normalises them, acted by a uniform random policy or by a run's checkpointed policy
(``--policy``: its stochastic actor). Split by episode into train / held-out / test. No
denoiser sees a clean copy; the clean copies only score the test steps.

The denoisers, each a function of the noisy observation and of what came before it (the
previous ``--window`` noisy observations and actions, zero before the episode's start):

- ``shrinkage``: per-dimension Wiener shrinkage toward the mean, ``m + (1 - s^2/var) (y - m)``:
  the MSE any affine map reaches; information ratio exactly 1 by construction.
- ``kalman``: a learned predictor ``mu`` of the noisy observation from the window (an MLP
  trained on the noisy targets: their conditional mean is the clean one's), and the
  per-dimension gain ``K = P / (P + s^2)``, ``P`` the predictor's residual variance on the
  held-out steps minus ``s^2`` (on its own training steps it is overfit): ``mu + K (y - mu)``.
- ``kalman_gru``: the same gain on a recurrent predictor: a GRU over the episode's whole
  noisy history (each step reads the previous noisy observation and action; its state reset
  at the episode's start), trained on the noisy targets like the MLP (chunks of 48 steps, the
  first 16 a burn-in without loss): a filter over the whole history, trained by prediction
  alone (a self-predictive objective), against the window's 4 steps.
- ``adm``: ADM (``AsyncDiffusionDenoiser`` + ``ADMLoss``) on the normalised observation, delta
  from the known std (the mean over dimensions, as the recipe's raw-observation theta), guided
  by the window, trained on the noisy data only.

``--train-buffer RUN --train-frames 0:15000 0:50000`` adds a ``kalman`` and an ``adm`` row per
range, each trained on those frames of a run's replay buffer (what a run's denoiser trains on:
random warm-up frames, then the changing policy's) instead of the policy's training split;
the gain still comes from the held-out split, the scores from the test split.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from cadiff_torchrl import ADMLoss, AsyncDiffusionDenoiser, NoiseSchedule, ResidualMLPScoreNet, keys
from cadiff_torchrl.metrics.information import information_ratio, unexplained_fraction
from cadiff_torchrl.metrics.sure import sure
from cadiff_torchrl.modules.kalman import kalman_gain
from recipes.builders import build_env, fit_env_stats, purpose_seed
from recipes.sac_cadiff import make_config
from recipes.settings import resolve_run


def collect(task: str, steps: int, policy_run: Path | None, seed: int) -> dict[str, torch.Tensor]:
    """``steps`` normalised steps: noisy and clean observations, actions, episode ids."""
    if policy_run is not None:
        from benchmarks.experiments.latent_data import load

        trainer = load(policy_run)
        cfg, stats, agent = trainer.cfg, trainer.stats, trainer.agent
        env = build_env(cfg, stats, agent.env_transforms(), seed=seed)
        policy = agent.policy()
    else:
        cfg = make_config("default", [f"env.name={task}"])
        resolve_run(cfg)
        torch.manual_seed(seed)  # the random actions (here and in the normalisation's steps)
        stats = fit_env_stats(cfg, purpose_seed(cfg.seed, "normalisation"))
        env, policy = build_env(cfg, stats, [], seed=seed), None
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    env.close()
    episode = td[keys.IS_INIT].reshape(-1).long().cumsum(0) if keys.IS_INIT in td else None
    if episode is None:  # no InitTracker: episode starts follow the done flags
        done = td[keys.NEXT, keys.DONE].reshape(-1).long()
        episode = torch.cat([torch.zeros(1, dtype=torch.long), done[:-1].cumsum(0)])
    sigma = torch.full((stats.obs_dim,), float(cfg.env.obs_noise)) / torch.tensor(stats.obs_scale)
    return {
        "noisy": td[keys.OBSERVATION].float(),
        "clean": td[keys.OBSERVATION_CLEAN].float(),
        "action": td[keys.ACTION].float(),
        "episode": episode,
        "sigma": sigma.float(),
    }


def windows(data: dict[str, torch.Tensor], k: int) -> torch.Tensor:
    """Per step, the previous ``k`` noisy observations and actions and a flag each that the
    step exists in the same episode (zeros before the episode's start): ``(N, k (D + A + 1))``."""
    obs, act, ep = data["noisy"], data["action"], data["episode"]
    parts = []
    for lag in range(1, k + 1):
        o = torch.cat([torch.zeros_like(obs[:lag]), obs[:-lag]])
        a = torch.cat([torch.zeros_like(act[:lag]), act[:-lag]])
        same = torch.cat([torch.zeros(lag, dtype=torch.bool), ep[lag:] == ep[:-lag]])
        parts += [o * same[:, None], a * same[:, None], same[:, None].float()]
    return torch.cat(parts, dim=-1)


SPLITS = ("train", "held_out", "test")


def split(data, window, fractions=(0.6, 0.2)):
    """Train / held-out / test by episode id (no episode in two splits)."""
    ep = data["episode"]
    cut1, cut2 = (int(ep.max() * f) for f in (fractions[0], sum(fractions)))
    masks = (ep <= cut1, (ep > cut1) & (ep <= cut2), ep > cut2)
    return [({k: v[m] for k, v in data.items() if k != "sigma"}, window[m]) for m in masks]


def fit_predictor(x: torch.Tensor, y: torch.Tensor, steps: int, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                        nn.Linear(256, y.shape[1]))  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        i = torch.randint(0, x.shape[0], (256,))
        loss = (net(x[i]) - y[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net.eval()


class RecurrentPredictor(nn.Module):
    """``mu_t`` of ``o_t`` from the noisy steps before t: a GRU over (o_{t-1}, a_{t-1}, flag),
    its state zeroed where a step starts an episode (the flag 0)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.cell = nn.GRUCell(in_dim, hidden)
        self.head = nn.Sequential(nn.Linear(hidden, 256), nn.ReLU(), nn.Linear(256, out_dim))

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        """``steps``: ``(T, B, in_dim)``, the last feature the episode flag -> ``(T, B, D)``."""
        h = steps.new_zeros(steps.shape[1], self.cell.hidden_size)
        out = []
        for u in steps:
            h = self.cell(u, h * u[:, -1:])
            out.append(self.head(h))
        return torch.stack(out)


def fit_recurrent_predictor(u, y, steps: int, seed: int, burn_in: int = 16, length: int = 32):
    torch.manual_seed(seed)
    net = RecurrentPredictor(u.shape[1], y.shape[1])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    span = burn_in + length
    for _ in range(steps):
        start = torch.randint(0, u.shape[0] - span, (128,))
        idx = start[None, :] + torch.arange(span)[:, None]  # (T, B)
        pred = net(u[idx])[burn_in:]
        loss = (pred - y[idx][burn_in:]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net.eval()


def replay_steps(run: Path, frames: str) -> dict[str, torch.Tensor]:
    """Frames ``a:b`` of the replay buffer in ``run``'s newest checkpoint: noisy observations,
    actions and episode ids (the buffer holds no clean copy)."""
    folder = max(run.glob("checkpoint.pt.buffer-*"), key=lambda f: int(f.name.split("-")[1]))
    storage = TensorDict.load_memmap(folder / "storage")  # the buffer's capacity, not its fill
    written = json.loads((folder / "storage" / "storage_metadata.json").read_text())["len"]
    a, b = (int(v) for v in frames.split(":"))
    if not 0 <= a < b <= written:
        raise ValueError(f"--train-frames: expected a:b within 0:{written}, got {frames!r}")
    obs = storage[keys.OBSERVATION][a:b]
    return {
        "noisy": obs.reshape(b - a, -1).float(),
        "action": storage[keys.ACTION][a:b].reshape(b - a, -1).float(),
        "episode": storage[keys.IS_INIT][a:b].reshape(-1).long().cumsum(0),
    }


def fit_adm(x, guide, std: float, args) -> AsyncDiffusionDenoiser:
    torch.manual_seed(args.seed)
    theta = AsyncDiffusionDenoiser(
        network=ResidualMLPScoreNet(
            x_dim=x.shape[1], guidance_dim=guide.shape[1], hidden_dim=args.adm_hidden
        ),
        schedule=NoiseSchedule(num_steps=500),
        in_key=keys.OBSERVATION,
        guidance_keys=("window",),
        out_key=keys.STATE_DENOISED,
        delta="auto",
        noise_std=std,
        sampler="tweedie",
        num_sampling_steps=2,
    )
    loss_fn = ADMLoss(theta)
    opt = torch.optim.Adam(theta.network.parameters(), lr=args.adm_lr)
    batch = args.adm_batch
    for _ in range(args.adm_updates):
        i = torch.randint(0, x.shape[0], (batch,))
        td = TensorDict({keys.OBSERVATION: x[i], "window": guide[i]}, batch_size=[batch])
        loss = loss_fn(td).get("loss_adm")
        opt.zero_grad()
        loss.backward()
        opt.step()
    return theta


def scores(name, denoise, test, window, sigma) -> dict[str, float]:
    y, x = test["noisy"], test["clean"]
    with torch.no_grad():
        out = denoise(y, window)
        total, var = sure(lambda v: denoise(v, window), y, sigma,
                          generator=torch.Generator().manual_seed(0))  # fmt: skip
    mse = float((out - x).pow(2).sum() / (y - x).pow(2).sum())
    return {
        "denoiser": name,
        "mse_ratio": mse,
        "sure_ratio": float(total / var),
        "information_ratio": information_ratio(out, y, x),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="HopperBulletEnv-v0")
    parser.add_argument("--policy", type=Path, default=None, help="a run folder (checkpoint)")
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--updates", type=int, default=3_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--adm-lr", type=float, default=1e-3, help="the recipe's: 3e-4")
    parser.add_argument("--adm-hidden", type=int, default=256, help="the recipe's: 64")
    parser.add_argument("--adm-batch", type=int, default=256, help="the recipe's: 64")
    parser.add_argument("--adm-updates", type=int, default=None, help="default: --updates")
    parser.add_argument("--train-buffer", type=Path, default=None, help="a run folder")
    parser.add_argument("--train-frames", nargs="+", default=["0:50000"], help="ranges a:b")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    args = parser.parse_args()
    args.adm_updates = args.adm_updates or args.updates
    torch.set_num_threads(1)
    data = collect(args.task, args.steps, args.policy, purpose_seed(args.seed, "eval", 999))
    sigma = data["sigma"]
    window = windows(data, args.window)
    (train, w_train), (held, w_held), (test, w_test) = split(data, window)
    rows = []

    mean, var = train["noisy"].mean(0), train["noisy"].var(0)
    gain = (1 - sigma**2 / var).clamp(0, 1)
    rows.append(scores("shrinkage", lambda y, w: mean + gain * (y - mean), test, w_test, sigma))

    def kalman_row(name, x, guide):
        """The Kalman step's row: its predictor fit on ``x`` from ``guide``, its gain from the
        held-out steps; also the predictor and the gain."""
        mu = fit_predictor(guide, x, args.updates, args.seed)
        with torch.no_grad():
            k = kalman_gain((held["noisy"] - mu(w_held)).var(0), sigma**2)
            mu_test = mu(w_test)
        return scores(name, lambda y, w: mu_test + k * (y - mu_test), test, w_test, sigma), mu, k

    row, mu, k = kalman_row("kalman", train["noisy"], w_train)
    rows.append(row)
    with torch.no_grad():  # the gain its own training steps give
        k_train = kalman_gain((train["noisy"] - mu(w_train)).var(0), sigma**2)

    u_train, u_held, u_test = (windows(d, 1) for d in (train, held, test))
    gru = fit_recurrent_predictor(u_train, train["noisy"], args.updates, args.seed)
    with torch.no_grad():  # each split in one pass, its episodes one after another
        mu_held, mu_test_gru = (gru(v[:, None])[:, 0] for v in (u_held, u_test))
    k_gru = kalman_gain((held["noisy"] - mu_held).var(0), sigma**2)

    def kalman_gru(y, w):
        return mu_test_gru + k_gru * (y - mu_test_gru)

    rows.append(scores("kalman_gru", kalman_gru, test, w_test, sigma))

    std = float(sigma.mean())

    def adm_row(name, x, guide):
        theta = fit_adm(x, guide, std, args)

        def adm(y, w):  # one draw for every call: a function of y, as SURE needs
            return theta.denoise(y, w, generator=torch.Generator().manual_seed(0))

        return scores(name, adm, test, w_test, sigma)

    rows.append(adm_row("adm", train["noisy"], w_train))
    for frames in args.train_frames if args.train_buffer is not None else ():
        replay = replay_steps(args.train_buffer, frames)
        w_replay = windows(replay, args.window)
        rows.append(kalman_row(f"kalman, replay {frames}", replay["noisy"], w_replay)[0])
        rows.append(adm_row(f"adm, replay {frames}", replay["noisy"], w_replay))
    info = {
        "task": args.task,
        "policy": str(args.policy) if args.policy else "random",
        "steps": dict(
            zip(SPLITS, (int(d["noisy"].shape[0]) for d in (train, held, test)), strict=True)
        ),
        "window": args.window,
        "updates": args.updates,
        "adm_lr": args.adm_lr,
        "adm_hidden": args.adm_hidden,
        "adm_batch": args.adm_batch,
        "adm_updates": args.adm_updates,
        "train_buffer": None if args.train_buffer is None else str(args.train_buffer),
        "kalman_gain_mean": float(k.mean()),
        "kalman_gain_from_training_steps": float(k_train.mean()),
        "kalman_gru_gain_mean": float(k_gru.mean()),
        "noisy_unexplained": float(unexplained_fraction(test["noisy"], test["clean"]).mean()),
        "rows": rows,
    }
    print(json.dumps(info, indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(info, indent=1) + "\n")


if __name__ == "__main__":
    main()
