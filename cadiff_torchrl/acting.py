"""What a CaDiff front-end runs at acting time: its policy chain and the env transforms that
carry what the chain reads from one step into the next (docs/method.md §4)."""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import InitTracker
from torchrl.envs.transforms import Transform

from cadiff_torchrl import keys
from cadiff_torchrl.envs.carry import CarryForward
from cadiff_torchrl.envs.previous_window import PreviousWindow

if TYPE_CHECKING:
    from cadiff_torchrl.frontend import CaDiffFrontEnd

__all__ = ["GatedTheta", "acting_policy", "acting_transforms", "theta_guidance"]


class GatedTheta(TensorDictModuleBase):
    """A theta-first theta as acting runs it: theta while ``frontend.state_on_path``, else
    its input copied to its output (zeta then reads the raw observation). It reads the
    switch at every call, so a gate that flips it takes effect at the next step."""

    def __init__(self, frontend: CaDiffFrontEnd) -> None:
        super().__init__()
        theta = frontend.theta
        if theta is None:
            raise ValueError("GatedTheta: the front-end has no theta")
        self.theta = theta
        self.in_keys, self.out_keys = list(theta.in_keys), list(theta.out_keys)
        self.__dict__["frontend"] = frontend  # not a submodule: its parameters are not acting's

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.__dict__["frontend"].state_on_path:
            return self.theta(tensordict)
        return tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]))


def theta_guidance(theta, theta_first: bool) -> str | None:
    """What guides ``theta``: ``"window"`` (the steps before t), ``"latent"`` (zeta's latent of
    step t - 1: theta before zeta only) or ``"carried"`` (theta's own previous output), the
    last two with ``a_{t-1}``; None without a theta."""
    if theta is None:
        return None
    if keys.PREV_WINDOW in theta.in_keys:
        return "window"
    if keys.PREV_LATENT in theta.in_keys:
        if not theta_first:
            raise ValueError("theta guided by zeta's previous latent must run before zeta")
        return "latent"
    return "carried"


def acting_policy(frontend: CaDiffFrontEnd, actor: TensorDictModuleBase) -> TensorDictSequential:
    """encoder (▸ the actor's own encoder) ▸ theta ▸ ``actor`` (theta ▸ encoder ▸ ``actor``
    when theta denoises the observation first), whichever exist, as one flat
    TensorDictSequential. Acting runs the critic's encoder beside the actor's: its state is
    carried like the actor's, and TD3's actor loss reads the critic's latent from the actor's
    own input entries."""
    encoders = frontend.encoders()
    if frontend.theta_first:  # zeta reads the denoised observation, or the raw one when off
        parts: tuple = (GatedTheta(frontend), *encoders, actor)
    else:
        parts = (*encoders, frontend.theta, actor)
    return TensorDictSequential(*[m for m in parts if m is not None])


def acting_transforms(frontend: CaDiffFrontEnd, action_dim: int) -> list[Transform]:
    """Fresh env transforms that acting reads, to append after the perturbation and the
    normalisation: the encoders' (a window, or a carried state), the carried ``prev_action``
    (a recurrent encoder and a carried-guidance theta read it) and theta's guidance: its
    carried ``prev_state_denoised`` (zeros at reset), zeta's carried ``prev_latent`` or the
    window of the steps before t."""
    out: list[Transform] = []
    encoders = frontend.encoders()
    for transform in (t for encoder in encoders for t in encoder.env_transforms()):
        if not (
            isinstance(transform, InitTracker) and any(isinstance(t, InitTracker) for t in out)
        ):
            out.append(transform)  # one is_init flag for both encoders
    theta = frontend.theta
    reads_prev_action = any(keys.PREV_ACTION in e.in_keys for e in encoders)
    guidance = frontend.theta_guidance
    theta_reads_prev_action = guidance in ("carried", "latent")
    if reads_prev_action or theta_reads_prev_action:
        out.append(CarryForward(keys.ACTION, keys.PREV_ACTION, shape=(action_dim,)))
    if theta is not None:
        width = int(cast(int, theta.network.x_dim))
        if guidance == "carried":
            out.append(CarryForward(keys.STATE_DENOISED, keys.PREV_STATE_DENOISED, shape=(width,)))
        elif guidance == "latent":  # zeta's latent of step t - 1
            latent = int(cast(int, theta.network.guidance_dim)) - action_dim
            out.append(CarryForward(keys.LATENT, keys.PREV_LATENT, shape=(latent,)))
        else:
            row = width + action_dim + 1  # [o_j, a_j, valid]
            out.append(PreviousWindow(window=int(cast(int, theta.network.guidance_dim)) // row))
    return out
