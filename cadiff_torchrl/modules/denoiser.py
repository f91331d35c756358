"""``AsyncDiffusionDenoiser``: denoise a perturbed entry given guidance (docs/method.md §2)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal, cast

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from cadiff_torchrl import keys
from cadiff_torchrl._utils import LinearMap, check_finite, check_int, check_number
from cadiff_torchrl.diffusion.samplers import (
    ddim_sample,
    ddpm_sample,
    diffuse_forward,
    tweedie_denoise,
)
from cadiff_torchrl.diffusion.schedule import NoiseSchedule

__all__ = ["AsyncDiffusionDenoiser"]

SamplerName = Literal["ddim", "ddpm", "tweedie"]


def _check_sampler(sampler: object) -> None:
    if sampler not in ("ddim", "ddpm", "tweedie"):
        raise ValueError(f"sampler must be 'ddim', 'ddpm' or 'tweedie', got {sampler!r}.")


class AsyncDiffusionDenoiser(TensorDictModuleBase):
    """Asynchronous-diffusion denoiser: reads ``x`` as ``x^delta`` and runs the reverse chain.

    The perturbed input ``x`` (normalised by ``data_std``) is read as the clean value
    after ``delta`` forward steps. In the variance-preserving parameterisation this is
    ``x^delta = sqrt(abar_delta) * x / data_std``: then ``x = x^0 + std * eps`` with
    ``std = sqrt((1 - abar_delta) / abar_delta)``, which is exactly the "auto" rule
    (docs/method.md §2).
    The chain optionally first jumps to ``k* >= delta`` (SDEdit), then runs DDIM or
    DDPM to step 0; the result is mapped back by ``* data_std``. The ``"tweedie"`` sampler
    instead takes the posterior mean ``E[x^0 | x^delta]`` in one network call, from the score
    of the perturbed data read at ``delta + score_offset`` (the score term B learns from the
    perturbed inputs; docs/diffusion.md).

    Args:
        network: noise predictor ``net(x, k, guidance=None, drop=None) -> eps`` with
            attributes ``x_dim`` and ``guidance_dim`` (see ``networks.py``).
        schedule: the :class:`NoiseSchedule`.
        in_key: the perturbed entry, shape ``(*batch, x_dim)``.
        guidance_keys: guidance entries, concatenated on the last dim to
            ``(*batch, guidance_dim)``; may be empty (unconditional).
        out_key: where the denoised value is written, shape ``(*batch, x_dim)``.
        delta: noise intensity, an int in ``[0, K]`` or ``"auto"`` (needs ``noise_std``).
        noise_std: known perturbation std, used by ``delta="auto"``.
        data_std: std the input is normalised by.
        sampler: ``"ddim"`` (deterministic, default), ``"ddpm"`` (ancestral) or
            ``"tweedie"`` (one-call posterior mean; ignores ``start_step`` and
            ``num_sampling_steps``).
        num_sampling_steps: network evaluations of the reverse chain (capped at ``k*``).
        start_step: ``k* >= delta``; default ``delta``.
        guidance_weight: classifier-free guidance weight ``w`` (0: purely conditional).
        generator: RNG for DDPM and SDEdit noise (None: the global RNG).
        project: module mapping an ``x^0`` estimate (data units) onto the data's support,
            used by the DDIM sampler at every step (e.g. ``nn.LayerNorm(d,
            elementwise_affine=False)`` for a layer-normalised latent); None: no projection.
        whiten: denoise ``u = W x`` instead of ``x``, with ``W`` set by :meth:`set_whitening`
            (identity until then): the remedy for anisotropic perturbations (ADM assumes
            isotropic noise; docs/diffusion.md).
        score_offset: the ``"tweedie"`` sampler reads the score at ``delta + score_offset``
            (default 1: term B's lowest step).

    Example:
        >>> from tensordict import TensorDict
        >>> from cadiff_torchrl.modules.score_networks import ResidualMLPScoreNet
        >>> net = ResidualMLPScoreNet(x_dim=4, guidance_dim=6)
        >>> den = AsyncDiffusionDenoiser(network=net, schedule=NoiseSchedule(), delta=10)
        >>> td = TensorDict({"latent": torch.randn(8, 4),
        ...     "prev_state_denoised": torch.randn(8, 4), "prev_action": torch.randn(8, 2)}, [8])
        >>> den(td)["state_denoised"].shape
        torch.Size([8, 4])
    """

    delta_step: Tensor

    def __init__(
        self,
        *,
        network: nn.Module,
        schedule: NoiseSchedule,
        in_key: NestedKey = keys.LATENT,
        guidance_keys: Sequence[NestedKey] = (keys.PREV_STATE_DENOISED, keys.PREV_ACTION),
        out_key: NestedKey = keys.STATE_DENOISED,
        delta: int | Literal["auto"] = 2,
        noise_std: float | None = None,
        data_std: float = 1.0,
        sampler: SamplerName = "ddim",
        num_sampling_steps: int = 2,
        start_step: int | None = None,
        guidance_weight: float = 0.0,
        generator: torch.Generator | None = None,
        project: nn.Module | None = None,
        whiten: bool = False,
        score_offset: int = 1,
    ) -> None:
        super().__init__()
        if not isinstance(schedule, NoiseSchedule):
            raise TypeError(f"schedule must be a NoiseSchedule, got {type(schedule).__name__}.")
        for attr in ("x_dim", "guidance_dim"):
            if not isinstance(getattr(network, attr, None), int):
                raise TypeError(f"network must expose an int attribute {attr!r}.")
        guidance_keys = list(guidance_keys)
        all_keys: list[Any] = [in_key, *guidance_keys]
        for key in all_keys:
            if keys.is_clean_key(cast("str | tuple[str, ...]", key)):
                raise ValueError(f"denoiser in_keys may not read a clean key, got {key!r}.")
        if (network.guidance_dim == 0) != (len(guidance_keys) == 0):
            raise ValueError(
                f"network.guidance_dim={network.guidance_dim} but guidance_keys={guidance_keys}; "
                "an unconditional network needs guidance_keys=() and vice versa."
            )
        _check_sampler(sampler)
        self.score_offset = check_int("score_offset", score_offset, low=0)
        self.network = network
        self.schedule = schedule
        self.in_keys = all_keys
        self.out_keys = cast("list[Any]", [out_key])
        self.data_std = check_number("data_std", data_std, gt=0)
        # A persistent buffer, not an int attribute: a delta re-estimated during training
        # (latent theta, docs/diffusion.md) travels with state_dicts, checkpoints and the
        # weights a collector ships to its workers.
        self.register_buffer("delta_step", torch.zeros((), dtype=torch.long))
        self.set_delta(self._resolve_delta(delta, noise_std))
        self._explicit_start = start_step
        self._resolve_start(start_step)
        self.sampler = sampler
        self.num_sampling_steps = check_int("num_sampling_steps", num_sampling_steps)
        self.guidance_weight = float(guidance_weight)
        self.generator = generator
        self.project: nn.Module | None = project
        self.whitened = bool(whiten)
        if self.whitened:  # persistent buffers: they travel with checkpoints and worker weights
            x_dim = int(cast(int, network.x_dim))
            self.whiten_map = LinearMap(x_dim)
            self.unwhiten_map = LinearMap(x_dim)

    def _resolve_delta(self, delta: int | str, noise_std: float | None) -> int:
        if delta == "auto":
            if noise_std is None:
                raise ValueError('delta="auto" needs noise_std (the known perturbation std).')
            return self.schedule.delta_for_std(noise_std, self.data_std)
        if isinstance(delta, str):
            raise ValueError(f'delta must be an int in [0, K] or "auto", got {delta!r}.')
        return self.schedule.check_step(delta, "delta")

    def _resolve_start(self, start_step: int | None) -> int:
        if start_step is None:
            return self.delta
        k_star = self.schedule.check_step(start_step, "start_step")
        if k_star < self.delta:
            raise ValueError(f"start_step must be >= delta={self.delta}, got {start_step}.")
        return k_star

    @property
    def delta(self) -> int:
        """Noise intensity: the step ``x`` is read as (``delta_step`` buffer, as an int).

        Cached by the buffer's version counter, which every in-place write (``set_delta``,
        ``load_state_dict``) bumps: one device read per change, not per call."""
        version = self.delta_step._version
        if getattr(self, "_delta_cache", (None, 0))[0] != version:
            self._delta_cache = (version, int(self.delta_step))
        return self._delta_cache[1]

    def set_delta(self, delta: int) -> None:
        """Change ``delta`` (e.g. to a re-estimated perturbation scale), an int in ``[0, K]``."""
        self.delta_step.fill_(self.schedule.check_step(delta, "delta"))

    @property
    def score_step(self) -> int:
        """Where the ``"tweedie"`` sampler reads the score: ``min(delta + score_offset, K)``."""
        return min(self.delta + self.score_offset, self.schedule.num_steps)

    @property
    def read_step(self) -> int:
        """The highest step at which the sampler evaluates the network: ``score_step`` for
        ``"tweedie"``, ``k*`` for the DDIM and DDPM chains. Diagnostics of the noise
        prediction the denoiser relies on look here (and below)."""
        return self.score_step if self.sampler == "tweedie" else self.start_step

    @property
    def start_step(self) -> int:
        """``k*``: where the reverse chain starts (``delta`` unless set explicitly)."""
        return self._resolve_start(self._explicit_start)

    def _diffusion_projection(
        self, project: Callable[[Tensor], Tensor] | None = None
    ) -> Callable[[Tensor], Tensor] | None:
        """``project`` (or the module's), acting on diffusion-space ``x^0``."""
        project = self.project if project is None else project
        if project is None:
            return None
        return lambda x0: self.to_diffusion(project(self.from_diffusion(x0)), 0)

    def set_whitening(self, matrix: Tensor, inverse: Tensor) -> None:
        """Set ``W`` and ``W^-1`` (``(x_dim, x_dim)``) of a ``whiten=True`` denoiser."""
        if not self.whitened:
            raise ValueError("set_whitening needs a denoiser built with whiten=True")
        d = int(cast(int, self.network.x_dim))
        for name, value in (("matrix", matrix), ("inverse", inverse)):
            if value.shape != (d, d):
                raise ValueError(f"{name} must have shape ({d}, {d}), got {tuple(value.shape)}")
            check_finite(name, value)
        self.whiten_map.matrix.copy_(matrix)
        self.unwhiten_map.matrix.copy_(inverse)

    # ------------------------------------------------------------ unit mapping
    def to_diffusion(self, x: Tensor, delta: int | None = None) -> Tensor:
        """Perturbed input ``(*batch, x_dim)`` -> ``x^delta = sqrt(abar_delta) W x / data_std``
        (``W = I`` unless whitened)."""
        delta = self.delta if delta is None else delta
        if self.whitened:
            x = self.whiten_map(x)
        return x * (math.sqrt(self.schedule.abar64[delta]) / self.data_std)

    def from_diffusion(self, x0: Tensor) -> Tensor:
        """Clean diffusion-space value ``x^0`` -> data units (``W^-1 x^0 * data_std``)."""
        if self.whitened:
            x0 = self.unwhiten_map(x0)
        return x0 * self.data_std

    def check_inputs(self, x: Tensor, guidance: Tensor | None) -> None:
        """Shape and finiteness checks at the boundary (names the offending input)."""
        x_dim, g_dim = self.network.x_dim, self.network.guidance_dim
        if x.shape[-1:] != (x_dim,):
            raise ValueError(
                f"{self.in_keys[0]!r} must have last dim {x_dim}, got {tuple(x.shape)}."
            )
        check_finite(str(self.in_keys[0]), x)
        if g_dim == 0:
            return
        if guidance is None or guidance.shape[-1:] != (g_dim,):
            got = None if guidance is None else tuple(guidance.shape)
            raise ValueError(
                f"guidance {self.in_keys[1:]} must concatenate to last dim {g_dim}, got {got}."
            )
        if guidance.shape[:-1] != x.shape[:-1]:
            raise ValueError(
                f"guidance batch shape {tuple(guidance.shape[:-1])} != input batch shape "
                f"{tuple(x.shape[:-1])}."
            )
        check_finite(f"guidance {self.in_keys[1:]}", guidance)

    # ------------------------------------------------------------------ denoise
    def denoise(
        self,
        x: Tensor,
        guidance: Tensor | None,
        *,
        generator: torch.Generator | None = None,
        requires_grad: bool = False,
        sampler: SamplerName | None = None,
    ) -> Tensor:
        """Denoise ``x`` of shape ``(*batch, x_dim)`` given guidance ``(*batch, guidance_dim)``.

        Args:
            x: perturbed input (read as ``x^delta``).
            guidance: guidance ``y`` or None for an unconditional network.
            generator: overrides the module's generator for this call.
            requires_grad: reparameterised sample, differentiable w.r.t. the inputs.
            sampler: overrides the module's sampler for this call (diagnostics compare them).

        Returns:
            Denoised value, same shape as ``x``; ``x`` itself when ``delta == 0``.
        """
        self.check_inputs(x, guidance)
        sampler = self.sampler if sampler is None else sampler
        _check_sampler(sampler)
        delta, k_star = self.delta, self.start_step  # read the buffer once
        if delta == 0 and k_star == 0:
            return x  # docs/method.md §2: delta = 0 is the identity
        gen = self.generator if generator is None else generator
        batch = x.shape[:-1]
        n = batch.numel()
        xd = self.to_diffusion(x.reshape(n, x.shape[-1]), delta)
        g = None if guidance is None else guidance.reshape(n, guidance.shape[-1])
        net, sched = self.network, self.schedule
        common: dict[str, Any] = dict(
            guidance_weight=self.guidance_weight, requires_grad=requires_grad
        )
        if sampler == "tweedie":  # one call at delta: no SDEdit jump, no chain
            project = self._diffusion_projection()
            x0 = tweedie_denoise(
                net,
                sched,
                xd,
                g,
                delta=delta,
                score_step=self.score_step,
                project_x0=project,
                **common,
            )
        else:
            with torch.set_grad_enabled(requires_grad):
                x_start = diffuse_forward(sched, xd, delta, k_star, generator=gen)
            chain = dict(start_step=k_star, num_steps=self.num_sampling_steps, **common)
            if sampler == "ddim":
                project = self._diffusion_projection()
                x0 = ddim_sample(net, sched, x_start, g, project_x0=project, **chain)
            else:
                x0 = ddpm_sample(net, sched, x_start, g, generator=gen, **chain)
        return self.from_diffusion(x0).reshape(*batch, x.shape[-1])

    def generate(
        self,
        guidance: Tensor | None,
        noise: Tensor,
        *,
        num_steps: int,
        requires_grad: bool = False,
        project: Callable[[Tensor], Tensor] | None = None,
        end_step: int = 0,
    ) -> Tensor:
        """Samples of the conditional model ``p(x | y)``: the reverse process from ``x^K``.

        Unlike :meth:`denoise` this reads no observed value: it is the model's *prediction*
        of ``x`` given the guidance alone (docs/method.md §3, the bisimulation distributions). The
        deterministic DDIM chain maps each noise row to one sample, so passing the same
        ``noise`` for two guidances couples their samples (common random numbers).

        Args:
            guidance: ``(*batch, guidance_dim)`` or None for an unconditional network; or
                ``(*lead, 1, guidance_dim)`` shared by the samples of ``noise``
                ``(*lead, M, x_dim)`` (a network with ``broadcasts_guidance``).
            noise: ``x^K``, standard normal, ``(*batch, x_dim)``.
            num_steps: DDIM network evaluations from ``K`` to ``end_step``.
            requires_grad: differentiable w.r.t. the guidance (and parameters, unless
                frozen by the caller).
            project: maps an ``x^0`` estimate (data units) onto the data's support at each
                step (default: the denoiser's ``project``).
            end_step: evaluate the network only above this step and return the last ``x^0``
                estimate (``delta`` for a network trained only above it, i.e. by
                ``ADMLoss(term_a_weight=0)``); 0: the full chain.

        Returns:
            Samples in data units, ``(*batch, x_dim)``.
        """
        batch, d = noise.shape[:-1], noise.shape[-1]
        g: Tensor | None
        shared = guidance is not None and guidance.shape[:-1] != batch
        if shared:  # (*batch, 1, g) guiding (*batch, M, d): the network broadcasts it
            assert guidance is not None
            if not getattr(self.network, "broadcasts_guidance", False) or self.guidance_weight:
                raise ValueError(
                    "guidance shared over the sample dim needs a network with "
                    "broadcasts_guidance and guidance_weight 0; pass guidance of the noise's "
                    f"batch shape {tuple(batch)}, got {tuple(guidance.shape)}"
                )
            self.check_inputs(noise, guidance.expand(*batch, guidance.shape[-1]))
            x, g = noise, guidance
        else:
            self.check_inputs(noise, guidance)
            n = batch.numel()
            x, g = noise.reshape(n, d), None if guidance is None else guidance.reshape(n, -1)
        x0 = ddim_sample(
            self.network,
            self.schedule,
            x,
            g,
            start_step=self.schedule.num_steps,
            num_steps=num_steps,
            guidance_weight=self.guidance_weight,
            requires_grad=requires_grad,
            project_x0=self._diffusion_projection(project),
            end_step=self.schedule.check_step(end_step, "end_step"),
        )
        return self.from_diffusion(x0).reshape(*batch, d)

    def read_inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor | None]:
        """``(x, guidance)`` from ``tensordict``: guidance is the last-dim concatenation."""
        x = tensordict.get(self.in_keys[0])
        parts = [tensordict.get(k) for k in self.in_keys[1:]]
        guidance = torch.cat(parts, dim=-1) if parts else None
        return x, guidance

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the denoised ``out_key`` into ``tensordict`` (and return it).

        The chain runs without grad unless grad is enabled and an input requires it;
        then the sample is reparameterised (the bisimulation loss needs this).
        """
        x, guidance = self.read_inputs(tensordict)
        inputs = [x] if guidance is None else [x, guidance]
        requires_grad = torch.is_grad_enabled() and any(t.requires_grad for t in inputs)
        out = self.denoise(x, guidance, requires_grad=requires_grad)
        tensordict.set(self.out_keys[0], out)
        return tensordict
