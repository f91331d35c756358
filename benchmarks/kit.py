"""The benchmark kit every script shares: one timer, one run header, one FLOP counter and the
one SAC baseline (the recipe's own ``variant=sac`` agent, built by :func:`recipe_trainer`).

FLOPs: :class:`ModuleFlops` counts every op at dispatch with the per-op formulas of
``torch.utils.flop_counter`` (the registry ``FlopCounterMode`` uses), in total
(:func:`count_flops`) and per named module. ``FlopCounterMode`` itself names modules by
the first parent it meets, so one module reached from several losses (theta from the
agent, ``ADMLoss`` and the bisimulation loss) gets several names, and two instances of one
class share a name; here the caller names the modules. An op counts toward every named
module active when it runs: in forward between a module's pre- and post-hook, in backward
between the gradient reaching the module's outputs and the gradients of its inputs and
parameters (the hooks ``torch.utils.module_tracker`` uses, with a count per module so
repeated calls nest).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDictBase
from torch import nn
from torch.autograd.graph import register_multi_grad_hook
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import flop_registry

from recipes.machine import cpu_model

__all__ = [
    "ModuleFlops",
    "Timing",
    "count_flops",
    "header",
    "interleaved",
    "median_ms",
    "recipe_trainer",
    "time_ms",
]

ROOT = Path(__file__).resolve().parents[1]


def _grad_tensors(values) -> list[torch.Tensor]:
    flat, _ = tree_flatten(values)
    return [t for t in flat if isinstance(t, torch.Tensor) and t.requires_grad]


class ModuleFlops(TorchDispatchMode):
    """Count FLOPs of a region, in total and per named module.

    Example:
        >>> net = nn.Sequential(nn.Linear(4, 8), nn.Linear(8, 2))
        >>> with ModuleFlops({"first": net[0]}) as fc:
        ...     net(torch.ones(3, 4, requires_grad=True)).sum().backward()
        >>> fc.flops["first"], fc.total  # fwd 2*3*4*8; bwd: input grad + weight grad
        (576, 864)
    """

    def __init__(self, modules: dict[str, nn.Module | Sequence[nn.Module]]) -> None:
        super().__init__()
        self.modules = modules
        self.active: Counter[str] = Counter()
        self.flops: Counter[str] = Counter()
        self.total = 0
        self._handles: list = []

    def _enter(self, name: str) -> Callable:
        def fn(*_) -> None:
            self.active[name] += 1

        return fn

    def _leave(self, name: str) -> Callable:
        def fn(*_) -> None:
            self.active[name] = max(0, self.active[name] - 1)

        return fn

    def _hooks(self, name: str, module: nn.Module) -> None:
        enter, leave = self._enter(name), self._leave(name)

        def pre(mod, args) -> None:
            enter()
            if not torch.is_grad_enabled():  # no graph: the call has no backward to follow
                return
            watched = _grad_tensors(args) + [p for p in mod.parameters() if p.requires_grad]
            if watched:  # backward leaves the module once its inputs' and weights' grads exist
                self._handles.append(register_multi_grad_hook(watched, leave))

        def post(mod, args, output) -> None:
            leave()
            if not torch.is_grad_enabled():
                return
            if isinstance(output, TensorDictBase):  # its own outputs, not the entries it read
                output = [output.get(k) for k in mod.out_keys]
            outs = _grad_tensors(output)
            if outs:  # backward enters the module when the grads of all its outputs exist
                self._handles.append(register_multi_grad_hook(outs, enter))

        self._handles.append(module.register_forward_pre_hook(pre))
        self._handles.append(module.register_forward_hook(post))

    def __enter__(self):
        for name, group in self.modules.items():
            for module in [group] if isinstance(group, nn.Module) else group:
                self._hooks(name, module)
        return super().__enter__()

    def __exit__(self, *args):
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        self.active.clear()
        return super().__exit__(*args)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        count = flop_registry.get(func._overloadpacket)
        if count is not None:
            n = count(*args, **kwargs, out_val=out)
            self.total += n
            for name, depth in self.active.items():
                if depth > 0:
                    self.flops[name] += n
        return out


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of one call of ``fn`` (forward and any backward it runs)."""
    with ModuleFlops({}) as counter:
        fn()
    return counter.total


# ----------------------------------------------------------------------------- timing
def _sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


@dataclass(frozen=True)
class Timing:
    """Milliseconds per call: the minimum (the intrinsic cost on a shared machine) and the
    median (what contention adds)."""

    min: float
    median: float


def time_ms(fn: Callable[[], object], *, repeats: int, warmup: int = 3, device="cpu") -> Timing:
    """Time ``repeats`` calls of ``fn`` after ``warmup`` untimed ones (device-synchronised)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return Timing(min(times), statistics.median(times))


def median_ms(fn: Callable[[], object], n: int, device="cpu") -> float:
    """Median milliseconds of ``n`` calls (no warm-up: the caller warms up once)."""
    return time_ms(fn, repeats=n, warmup=0, device=device).median


def interleaved(
    fns: dict[str, Callable[[], object]], *, rounds: int, calls: int = 1, device="cpu"
) -> dict[str, Timing]:
    """Time each fn ``calls`` times per round, the fns interleaved round by round so they share
    the machine's contention; per fn, the best and the median round's ms per call."""
    for fn in fns.values():
        fn()  # warm-up
    rounds_ms: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            rounds_ms[name].append(time_ms(fn, repeats=calls, warmup=0, device=device).median)
    return {n: Timing(min(ts), statistics.median(ts)) for n, ts in rounds_ms.items()}


# ----------------------------------------------------------------------------- header


def header(device: str = "cpu", **fields) -> dict[str, object]:
    """The machine and library versions a number was measured on, then ``fields``."""
    if str(device).startswith("cuda"):
        name = torch.cuda.get_device_name()
    else:
        name = f"{cpu_model()} ({platform.machine()}), {torch.get_num_threads()} thread(s)"
    return {
        "device": name,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        **fields,
    }


def header_line(device: str = "cpu", **fields) -> str:
    """:func:`header` as one ``# key: value | ...`` line."""
    return "# " + " | ".join(f"{k}: {v}" for k, v in header(device, **fields).items())


# ----------------------------------------------------------------------------- baseline
def recipe_trainer(
    variant: str,
    *,
    log_dir: str,
    preset: str = "default",
    batch: int = 256,
    device: str = "cpu",
    compile: bool = False,
    overrides: Sequence[str] = (),
):
    """A recipe ``Trainer`` of ``variant`` whose replay buffer holds frames of its own
    policy; ``trainer.env`` is that env. ``variant`` is any ``+method=`` name (a variant,
    ``paper``: the paper's CaDiff method, or a recurrent-control option); ``variant@algo``
    picks the TorchRL loss.

    ``recipe_trainer("sac", ...)`` is the SAC every benchmark compares with.
    """
    from recipes.builders import build_env
    from recipes.config import methods
    from recipes.sac_cadiff import Trainer, make_config

    name, _, algo = variant.partition("@")
    if name not in methods():
        raise ValueError(
            f"variant: expected one of {sorted(methods())} (optionally @algo), got {name!r}"
        )
    cfg = make_config(
        preset,
        method=name,
        overrides=[
            f"algo={algo or 'sac'}",
            f"buffer.batch_size={batch}",
            f"device={device}",
            f"compile={str(compile).lower()}",
            f"logger.log_dir={log_dir}",
            "logger.progress_bar=false",
            "env.norm_frames=300",
            *overrides,
        ],
    )
    trainer = Trainer(cfg)
    env = build_env(cfg, trainer.stats, trainer.agent.env_transforms(), seed=0)
    with torch.no_grad():
        data = env.rollout(max(600, 2 * batch), trainer.agent.policy(), break_when_any_done=False)
    trainer.store(data)
    trainer.env = env
    return trainer


def losses_backward(trainer, batch_size: int | None = None) -> None:
    """The update's forward and backward on one sampled batch (``CaDiffLoss.backward``, as
    the update runs it); gradients discarded."""
    batch = trainer.buffer.sample_batch(batch_size).to(trainer.cfg.device)
    losses = trainer.agent.loss(batch)
    trainer.agent.loss.backward(losses)
    trainer.optimizer.zero_grad(set_to_none=True)
