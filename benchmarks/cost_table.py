"""The cost table: modules, full updates and acting of every variant, measured in one run.

    python benchmarks/cost_table.py                       # CPU, batch 256, Hopper-P
    python benchmarks/cost_table.py --device cuda --out benchmarks/results/cuda
    python benchmarks/cost_table.py --batch 64 --compile  # torch.compile'd updates

Sections (all from this run, on this machine; ratios are to ``sac``, the recipe's SAC built by
``kit.recipe_trainer``, measured here):

* modules of cadiff on the latent (``cadiff_latent``, else ``cadiff``: theta, phi, zeta, SAC
  actor, Q nets; the default cadiff's theta, the Kalman step, has no score network to time
  alone and is counted in its update): parameters, calls
  and GFLOPs per update (forward + backward, at ``--batch`` and at the paper's 64), and the
  forward+backward ms of one call at ``--batch``;
* full update per variant (sample, losses, backward, clipping, Adam, target update): median
  ms (best of ``--repeats`` interleaved rounds), ratio to ``sac``, GFLOPs, peak memory;
  ``variant@td3`` / ``variant@crossq`` rows run the variant on TorchRL's ``TD3Loss`` /
  ``CrossQLoss`` (TD3's update times include its actor step every other update);
* acting latency per env step (policy + env step, batch 1) per variant;
* replay bytes per stored transition per variant;
* the cost targets (update ≤ 2x sac, acting ≤ 1.5x, replay bytes ≤ 1.5x, theta + phi + zeta
  GFLOPs), each with the measured value and met / missed.

Writes ``<out>.json`` and ``<out>_modules.csv`` / ``<out>_updates.csv`` and prints the
tables as Markdown (what the README holds); ``--show <out>.json`` reprints a saved run.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.profiler import profile

from benchmarks import kit
from benchmarks.kit import ModuleFlops, losses_backward, median_ms
from cadiff_torchrl import RecurrentGRUEncoder, keys
from recipes.sac_cadiff import Trainer

PAPER_BATCH = 64


def acting_ms(trainer: Trainer, n: int, device: str) -> float:
    policy, env = trainer.agent.policy(), trainer.env
    td = env.reset()

    def step():
        nonlocal td
        with torch.no_grad():
            td = env.step_and_maybe_reset(policy(td))[1]

    return median_ms(step, n, device)


def peak_memory_mb(trainer: Trainer, device: str) -> float:
    """Peak memory allocated during one update above what was live before it."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        before = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        trainer.update()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - before) / 2**20
    with profile(profile_memory=True) as prof:  # CPU: the allocator's running total
        trainer.update()
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        prof.export_chrome_trace(f.name)
        events = json.loads(Path(f.name).read_text())["traceEvents"]
    totals = [e["args"]["Total Allocated"] for e in events if e.get("name") == "[memory]"]
    return max(totals, default=0) / 2**20


def _denoiser_parts(denoiser) -> list[torch.nn.Module] | None:
    """The score network (the Kalman step's predictor) and, when whitened, the whitening maps
    (matmuls of theta's too)."""
    if denoiser is None:
        return None
    whitened = getattr(denoiser, "whitened", False)  # a KalmanStep has no whitening
    maps = [denoiser.whiten_map, denoiser.unwhiten_map] if whitened else []
    return [denoiser.network, *maps]


def named_modules(trainer: Trainer) -> dict[str, torch.nn.Module | list[torch.nn.Module]]:
    agent = trainer.agent
    zeta = agent.encoder
    if isinstance(getattr(zeta, "module", None), RecurrentGRUEncoder):
        # the update's block pass (`sequence`) runs no hooks of the encoder itself: watch its
        # GRU and head; its forward (one `torch.gru_cell` step: the next latent) the encoder
        net = zeta.module
        zeta = [net.gru, net.head, net]
    out = {
        "zeta": zeta,
        "theta": _denoiser_parts(agent.theta),
        "phi": _denoiser_parts(agent.phi),
        "actor": agent.actor.module[0],  # SACLoss calls get_dist, which runs this module
    }
    return {k: v for k, v in out.items() if v is not None}


def update_flops(trainer: Trainer, batch_size: int) -> tuple[float, dict[str, float]]:
    """GFLOPs of the losses' forward + backward on one batch: total and per module.

    The Q nets run under ``vmap`` inside ``SACLoss``, where backward hooks do not fire; their
    share is the rest of the update (every other matmul is inside a named module).
    """
    with ModuleFlops(named_modules(trainer)) as counter:
        losses_backward(trainer, batch_size)
    per = {k: v / 1e9 for k, v in counter.flops.items()}
    per["qvalue"] = counter.total / 1e9 - sum(per.values())
    return counter.total / 1e9, per


def module_call_ms(trainer: Trainer, name: str, n: int, device: str) -> float:
    """Forward + backward of one call of a module on a batch of ``--batch`` rows."""
    agent, cfg = trainer.agent, trainer.cfg
    batch = trainer.buffer.sample_batch().to(cfg.device)  # transitions, or the encoder's blocks
    rows, d_s, d_a = cfg.buffer.batch_size, agent.state_dim, agent.action_dim
    dev = cfg.device

    def run():
        if name == "zeta":  # s_tilde_t (with its graph) and s_tilde_{t+1}, as an update runs
            out = agent.frontend.encode(batch)[1]
        elif name in ("theta", "phi"):
            den = getattr(agent, name)
            x = torch.randn(rows, den.network.x_dim, device=dev, requires_grad=True)
            k = torch.full((rows,), max(den.delta, 1), device=dev)
            out = den.network(x, k, torch.randn(rows, d_s + d_a, device=dev))
        elif name == "actor":
            td = TensorDict({}, [rows]).set(agent.policy_key, torch.randn(rows, d_s, device=dev))
            out = agent.actor.module[0](td)["loc"]
        else:  # both Q nets: SACLoss's stacked parameters, loaded with the public to_module
            loss = agent.rl_loss
            td = TensorDict({}, [rows]).set(agent.policy_key, torch.randn(rows, d_s, device=dev))
            td.set(keys.ACTION, torch.rand(rows, d_a, device=dev) * 2 - 1)
            values = []
            for params in loss.qvalue_network_params.unbind(0):
                with params.to_module(loss.qvalue_network):
                    values.append(loss.qvalue_network(td.clone(False))["state_action_value"])
            out = torch.stack(values)
        out.sum().backward()

    ms = median_ms(run, n, device)
    trainer.optimizer.zero_grad(set_to_none=True)
    return ms


def replay_bytes(trainer: Trainer) -> int:
    """Bytes the replay buffer stores per transition (one stored step is one transition)."""
    rows = trainer.buffer.sample_batch().reshape(-1).exclude("index")  # the sampler's, not stored
    return sum(t[0].numel() * t.element_size() for t in rows.values(True, True))


def parameter_counts(trainer: Trainer) -> dict[str, int]:
    groups = trainer.agent.module_groups()
    names = {"zeta": "encoder", "theta": "theta", "phi": "phi", "actor": "actor"}
    out = {k: sum(p.numel() for p in groups[g]) for k, g in names.items() if g in groups}
    out["qvalue"] = sum(p.numel() for p in groups["qvalue"])
    return out


def run_header(args, cfg) -> dict[str, object]:
    return kit.header(
        args.device,
        env=f"{cfg.env.name}-{cfg.env.pomdp}",
        batch=args.batch,
        **{
            "actor/critic hidden": cfg.network.hidden,
            "encoder": _encoder_line(cfg),
            "ADM": f"{cfg.adm.network} hidden {cfg.adm.hidden}, K {cfg.adm.num_steps}, "
            f"delta {cfg.adm.delta}, sampler {cfg.adm.sampler} "
            f"({cfg.adm.sampling_steps} DDIM steps if ddim), "
            f"{cfg.bisim.generation_steps} generation steps",
            "bisimulation samples M": cfg.bisim.num_samples,
            "compile": str(args.compile),
            "timing": f"median of {args.updates} updates, best of {args.repeats} interleaved "
            "rounds",
        },
    )


def _encoder_line(cfg) -> str:
    net, buf = cfg.network, cfg.buffer
    if net.encoder == "recurrent":
        how = f"carried; replayed blocks of {buf.burn_in} burn-in + {buf.block_targets} rows"
    else:
        how = f"window {net.history}"
    return f"GRU {net.encoder_hidden} ({how}), latent {net.latent_dim}"


def targets(updates: dict, modules: dict, batch: int) -> list[dict]:
    cad, sac = updates.get("cadiff"), updates.get("sac")
    if cad is None or sac is None:
        return []
    extra = sum(modules[m]["gflops_paper_batch"] for m in ("theta", "phi", "zeta"))
    rows = [
        (f"cadiff update / sac (batch {batch})", cad["update_ms"] / sac["update_ms"], 2.0),
        ("cadiff acting / sac (batch 1)", cad["act_ms"] / sac["act_ms"], 1.5),
        ("cadiff replay bytes / sac", cad["replay_bytes"] / sac["replay_bytes"], 1.5),
        (f"theta + phi + zeta GFLOPs per update (batch {PAPER_BATCH})", extra, 1.4),
    ]
    return [{"target": n, "measured": v, "bound": b, "met": v <= b} for n, v, b in rows]


def markdown(result: dict) -> str:
    lines = ["| " + " | ".join(f"{k}: {v}" for k, v in result["header"].items()) + " |", ""]
    batch = result["header"]["batch"]
    both = batch != PAPER_BATCH  # one FLOPs column when the table runs at the paper's batch
    paper_col = f" GFLOPs / update (batch {PAPER_BATCH}) |" if both else ""
    lines += [
        f"| module | params | calls / update | GFLOPs / update (batch {batch}) |{paper_col}"
        " fwd+bwd ms, 1 call |",
        "|---|---|---|---|" + ("---|" if both else "") + "---|",
    ]
    for name, m in result["modules"].items():
        paper = f" {m['gflops_paper_batch']:.3f} |" if both else ""
        lines.append(
            f"| {name} | {m['params']:,} | {m['calls']} | {m['gflops']:.3f} |{paper}"
            f" {m['call_ms']:.2f} |"
        )
    lines += [
        "",
        "| variant | update ms | x sac | GFLOPs | peak MB | act+step ms | x sac "
        "| replay B / transition | x sac |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    sac = result["updates"].get("sac")
    for name, u in result["updates"].items():
        ru = f"{u['update_ms'] / sac['update_ms']:.2f}" if sac else "-"
        ra = f"{u['act_ms'] / sac['act_ms']:.2f}" if sac else "-"
        rb = f"{u['replay_bytes'] / sac['replay_bytes']:.2f}" if sac else "-"
        lines.append(
            f"| {name} | {u['update_ms']:.1f} | {ru} | {u['gflops']:.3f} | "
            f"{u['peak_mb']:.1f} | {u['act_ms']:.2f} | {ra} | {u['replay_bytes']} | {rb} |"
        )
    lines += ["", "| target | measured | bound | |", "|---|---|---|---|"]
    for t in result["targets"]:
        verdict = "met" if t["met"] else "**missed**"
        lines.append(f"| {t['target']} | {t['measured']:.2f} | {t['bound']} | {verdict} |")
    return "\n".join(lines)


def call_counts(trainer: Trainer) -> dict[str, int]:
    """Forward calls per update (``qvalue``: vmapped calls, each running both Q nets)."""
    watched = {
        name: group[0] if isinstance(group, list) else group  # the score network's calls
        for name, group in named_modules(trainer).items()
    }
    watched["qvalue"] = trainer.agent.rl_loss.qvalue_network
    counts = dict.fromkeys(watched, 0)
    handles = [
        m.register_forward_hook(lambda *_, n=n: counts.__setitem__(n, counts[n] + 1))
        for n, m in watched.items()
    ]
    losses_backward(trainer)  # eager: a compiled update runs no module hooks
    for h in handles:
        h.remove()
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--variants",
        default="sac,dbc,dmbp,sac_encoder,cadiff,cadiff_latent,paper,sac@td3,cadiff@td3,sac@crossq,cadiff@crossq",
        help="recipe variants or +method= names (paper: the paper's CaDiff); variant@algo "
        "runs it on TorchRL's TD3Loss or CrossQLoss",
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile every update")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/results/cost_table")
    parser.add_argument("--show", metavar="JSON", help="print the tables of a saved run, no timing")
    parser.add_argument("overrides", nargs="*", help="recipe config overrides")
    args = parser.parse_args()
    if args.show:
        print(markdown(json.loads(Path(args.show).read_text())))
        return
    variants = args.variants.split(",")
    with tempfile.TemporaryDirectory() as log_dir:
        trainers = {
            v: kit.recipe_trainer(
                v,
                log_dir=log_dir,
                preset=args.preset,
                batch=args.batch,
                device=args.device,
                compile=args.compile,
                overrides=args.overrides,
            )
            for v in variants
        }
        for t in trainers.values():  # warm-up (and compilation)
            for _ in range(3):
                t.update()
        updates = {v: {"update_ms": float("inf"), "act_ms": float("inf")} for v in variants}
        for _ in range(args.repeats):
            for v, t in trainers.items():
                u = updates[v]
                u["update_ms"] = min(u["update_ms"], median_ms(t.update, args.updates, args.device))
                u["act_ms"] = min(u["act_ms"], acting_ms(t, 100, args.device))
        flops = {v: update_flops(t, args.batch) for v, t in trainers.items()}
        for v, t in trainers.items():
            updates[v]["gflops"] = flops[v][0]
            updates[v]["peak_mb"] = peak_memory_mb(t, args.device)
            updates[v]["replay_bytes"] = replay_bytes(t)
        modules: dict[str, dict] = {}
        diffusion = next((v for v in ("cadiff_latent", "cadiff") if v in trainers), None)
        if diffusion is not None:
            cad = trainers[diffusion]
            per = flops[diffusion][1]
            _, per_paper = update_flops(cad, PAPER_BATCH)
            calls = call_counts(cad)
            for name, params in parameter_counts(cad).items():
                modules[name] = {
                    "params": params,
                    "calls": calls[name],
                    "gflops": per[name],
                    "gflops_paper_batch": per_paper[name],
                    "call_ms": module_call_ms(cad, name, args.updates, args.device),
                }
        result = {
            "header": run_header(args, trainers[variants[0]].cfg),
            "modules": modules,
            "updates": updates,
            "targets": targets(updates, modules, args.batch),
        }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    for section in ("modules", "updates"):
        rows = result[section]
        if rows:
            with open(f"{out}_{section}.csv", "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=["name", *next(iter(rows.values()))])
                writer.writeheader()
                writer.writerows({"name": n, **r} for n, r in rows.items())
    print(markdown(result))


if __name__ == "__main__":
    main()
