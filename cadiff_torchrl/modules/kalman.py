"""The learned Kalman step: the control a diffusion theta on the observation must beat.

A predictor ``mu(y)`` of the observation from theta's guidance ``y`` (the steps before t),
trained on the noisy observations (``E||mu(y) - o_tilde||^2 = E||mu(y) - o||^2 + sigma^2``:
the noisy target is as good as the clean one), and one gain per dimension::

    o_hat = mu + K (o_tilde - mu),    K = P / (P + sigma^2),    P = Var(o_tilde - mu) - sigma^2

``P`` is the predictor's own error variance, read from the residuals on steps it has not been
trained on (:meth:`KalmanStep.calibrate`; on its training steps it is overfit and ``K``
collapses toward 0). No diffusion, a few lines: the posterior mean when the prediction error
and the noise are Gaussian and independent.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from cadiff_torchrl import keys
from cadiff_torchrl._utils import check_finite, check_int, check_number

__all__ = ["KalmanStep", "KalmanStepLoss", "Predictor", "kalman_gain"]


def kalman_gain(residual_var: Tensor, noise_var: Tensor) -> Tensor:
    """``K = P / (P + sigma^2)`` per dimension, ``P`` the predictor's residual variance on
    the noisy observation minus the noise's (``sigma^2``), floored at 0."""
    prior = (residual_var - noise_var).clamp_min(0)
    return prior / (prior + noise_var)


class Predictor(nn.Module):
    """``mu(y)``: a two-layer MLP from the guidance to the observation."""

    def __init__(self, x_dim: int, guidance_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.x_dim, self.guidance_dim = (
            check_int("x_dim", x_dim),
            check_int("guidance_dim", guidance_dim),
        )
        self.net = nn.Sequential(
            nn.Linear(guidance_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, x_dim),
        )  # fmt: skip

    def forward(self, guidance: Tensor) -> Tensor:
        return self.net(guidance)


class KalmanStep(TensorDictModuleBase):
    """``o_hat = mu(y) + K (o_tilde - mu(y))`` per dimension (module docstring).

    Args:
        x_dim, guidance_dim: sizes of the observation and of the guidance.
        noise_std: the known observation noise std, one value or one per dimension (in the
            observation's units).
        in_key, guidance_keys, out_key: the noisy observation, the guidance entries
            (concatenated on the last dim) and where the estimate is written.
        hidden: the predictor's width.
        momentum: weight of a new calibration batch in the running residual variance.
    """

    gain: Tensor
    residual_var: Tensor
    noise_var: Tensor

    def __init__(
        self,
        *,
        x_dim: int,
        guidance_dim: int,
        noise_std: float | Sequence[float],
        in_key: NestedKey = keys.OBSERVATION,
        guidance_keys: Sequence[NestedKey] = (keys.PREV_WINDOW,),
        out_key: NestedKey = keys.STATE_DENOISED,
        hidden: int = 64,
        momentum: float = 0.1,
    ) -> None:
        super().__init__()
        all_keys: list[Any] = [in_key, *guidance_keys]
        if any(keys.is_clean_key(cast("str | tuple[str, ...]", k)) for k in all_keys):
            raise ValueError(f"KalmanStep in_keys may not read a clean key, got {all_keys}")
        if not guidance_keys:
            raise ValueError("guidance_keys: the predictor needs guidance, got ()")
        self.in_keys, self.out_keys = all_keys, cast("list[Any]", [out_key])
        self.network = Predictor(x_dim, guidance_dim, hidden)
        self.momentum = check_number("momentum", momentum, gt=0, le=1)
        std = torch.as_tensor(noise_std, dtype=torch.float32).expand(x_dim)
        if not bool((std > 0).all()):
            raise ValueError(f"noise_std must be > 0 (a Kalman step needs the noise), got {std}")
        # persistent buffers: the calibration travels with checkpoints and worker weights
        self.register_buffer("noise_var", std.pow(2).clone())
        self.register_buffer("residual_var", torch.full((x_dim,), float("nan")))
        self.register_buffer("gain", torch.ones(x_dim))  # uncalibrated: the identity

    def read_inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        x = tensordict.get(self.in_keys[0])
        guidance = torch.cat([tensordict.get(k).to(x.dtype) for k in self.in_keys[1:]], dim=-1)
        return x, guidance

    def denoise(self, x: Tensor, guidance: Tensor, **_: Any) -> Tensor:
        """``mu + K (x - mu)`` (deterministic: sampler options are accepted and ignored)."""
        check_finite(str(self.in_keys[0]), x)
        mu = self.network(guidance)
        return mu + self.gain * (x - mu)

    @torch.no_grad()
    def calibrate(self, x: Tensor, guidance: Tensor) -> Tensor:
        """Fold in the residual variance on steps the predictor has not trained on and set
        the gain from it; returns the gain."""
        residual = (x - self.network(guidance)).reshape(-1, x.shape[-1])
        var = residual.pow(2).mean(0)
        old = self.residual_var
        self.residual_var.copy_(torch.where(old.isnan(), var, torch.lerp(old, var, self.momentum)))
        self.gain.copy_(kalman_gain(self.residual_var, self.noise_var))
        return self.gain

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x, guidance = self.read_inputs(tensordict)
        tensordict.set(self.out_keys[0], self.denoise(x, guidance))
        return tensordict


class KalmanStepLoss(LossModule):
    """The predictor's squared error on the noisy observation (``loss_adm`` in theta's
    gradient-table row): reads the :class:`KalmanStep`'s ``in_keys``. The target carries no
    graph; the guidance carries whatever graph the caller gives it (the front-end detaches
    it unless its gradient table sends theta's loss into zeta)."""

    def __init__(self, step: KalmanStep) -> None:
        super().__init__()
        self.step = step
        self.in_keys = list(step.in_keys)

    @property
    def x_key(self) -> NestedKey:
        return self.step.in_keys[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        x, guidance = self.step.read_inputs(tensordict)
        loss = (self.step.network(guidance) - x.detach()).pow(2).mean()
        return TensorDict({"loss_adm": loss}, batch_size=[])
