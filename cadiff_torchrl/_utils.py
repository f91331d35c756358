"""Private helpers shared by the library: the range checks of every constructor argument, the
finiteness check at module boundaries (NaN or inf must never spread silently) and the
context that freezes a module's weights."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch
from torch import Tensor, nn

__all__ = ["check_finite", "check_int", "check_number", "checked_once", "frozen_parameters"]

#: False inside :func:`checked_once`: its inputs were checked on entry.
_CHECKING: ContextVar[bool] = ContextVar("cadiff_checking", default=True)


def check_int(name: str, value: object, low: int = 1, high: int | None = None) -> int:
    """``value`` if it is an int (not a bool) in ``[low, high]``, else ``ValueError`` naming
    ``name`` and the range (``high=None``: no upper bound)."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int)
        or value < low
        or (high is not None and value > high)
    ):
        expected = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an int {expected}, got {value!r}")
    return value


def check_number(
    name: str,
    value: object,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    """``float(value)`` if it is a finite real number (not a bool) with ``value > gt``,
    ``>= ge``, ``< lt``, ``<= le`` (those given), else ``ValueError`` naming ``name`` and
    the bounds."""
    bounds = [(">", gt), (">=", ge), ("<", lt), ("<=", le)]
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    number = float(value) if ok else math.nan  # type: ignore[arg-type]
    checks = {">": number.__gt__, ">=": number.__ge__, "<": number.__lt__, "<=": number.__le__}
    if not math.isfinite(number) or not all(checks[op](b) for op, b in bounds if b is not None):
        expected = " and ".join(f"{op} {b}" for op, b in bounds if b is not None)
        raise ValueError(f"{name} must be a finite number {expected}".rstrip() + f", got {value!r}")
    return number


def check_finite(name: str, t: Tensor) -> None:
    """Raise ``ValueError`` naming ``name`` if ``t`` holds NaN or inf.

    Inside ``torch.compile`` the check is skipped: it reads a value (a graph break on every
    call, and a device sync on CUDA). Compiled training still stops on NaN: the recipe checks
    every loss outside the compiled region.
    """
    if torch.compiler.is_compiling() or not _CHECKING.get():
        return
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf values; expected finite values.")


@contextmanager
def checked_once(name: str, tensors: list[Tensor]) -> Iterator[None]:
    """Check ``tensors`` (the floating ones) once, then skip :func:`check_finite` inside.

    For a computation whose every input is in ``tensors`` (an update on one replay batch):
    one device sync instead of one per module call. A NaN made inside still reaches the
    losses, which the recipe checks.
    """
    floats = [t.reshape(-1) for t in tensors if t.is_floating_point()]
    if floats and _CHECKING.get():
        check_finite(name, torch.cat(floats))
    token = _CHECKING.set(False)
    try:
        yield
    finally:
        _CHECKING.reset(token)


@contextmanager
def frozen_parameters(module: nn.Module) -> Iterator[None]:
    """Context in which ``module``'s parameters do not require grad: gradients flow through
    its inputs but never reach its weights (e.g. theta on the critic or bisimulation path).

    The flags are restored on exit, even on error; parameters that did not require grad are
    left alone. (Toggling the flags costs ~1 µs per parameter; swapping in detached copies
    through ``TensorDict.to_module`` cost ~250 µs per call.)

    Example:
        >>> net = nn.Linear(2, 1)
        >>> x = torch.ones(1, 2, requires_grad=True)
        >>> with frozen_parameters(net):
        ...     net(x).sum().backward()
        >>> net.weight.grad is None and x.grad is not None and net.weight.requires_grad
        True
    """
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class LinearMap(nn.Module):
    """``x -> x @ matrix.T`` with a fixed (buffer) ``(d, d)`` matrix, identity at start
    (the denoiser's whitening and its inverse)."""

    matrix: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("matrix", torch.eye(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x @ self.matrix.T
