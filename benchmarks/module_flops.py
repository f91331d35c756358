"""FLOPs per named module, forward and backward, counted at dispatch (used by cost_table.py).

``torch.utils.flop_counter.FlopCounterMode`` names modules by the first parent it meets, so
one module reached from several losses (theta from the agent, ``ADMLoss`` and the
bisimulation loss) gets several names, and two instances of one class share a name. Here
the caller names the modules. An op counts toward every named module active when it runs:
in forward between a module's pre- and post-hook, in backward between the gradient reaching
the module's outputs and the gradients of its inputs and parameters (the same hooks
``torch.utils.module_tracker`` uses, with a count per module so repeated calls nest).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.autograd.graph import register_multi_grad_hook
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import flop_registry

__all__ = ["ModuleFlops"]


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
            watched = _grad_tensors(args) + [p for p in mod.parameters() if p.requires_grad]
            if watched:  # backward leaves the module once its inputs' and weights' grads exist
                self._handles.append(register_multi_grad_hook(watched, leave))

        def post(mod, args, output) -> None:
            leave()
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
