"""Noise-prediction networks ``eps_theta(x^k, tau * y, k)`` (docs/method.md §2, paper eqs. 8-10).

Both networks are plain ``nn.Module``s with the same call signature
``net(x, k, guidance=None, drop=None) -> eps`` and attributes ``x_dim`` and
``guidance_dim``. Classifier-free guidance uses a learned null token that replaces
the guidance where ``drop`` is True (or everywhere when ``guidance`` is None).
Both handle ``x_dim == 1`` (the reward).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cadiff_torchrl._utils import check_int

__all__ = ["ResidualMLPScoreNet", "UNet1DScoreNet", "sinusoidal_embedding"]


def sinusoidal_embedding(k: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Transformer-style sinusoidal embedding of diffusion steps.

    Args:
        k: steps, shape ``(n,)`` (int or float).
        dim: embedding size (even).
        max_period: longest wavelength.

    Returns:
        Embedding of shape ``(n, dim)``.
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=k.device, dtype=torch.float32) / half
    )
    args = k.float().unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _check_dim(name: str, value: int, minimum: int) -> int:
    return check_int(name, value, low=minimum)


class _Conditioning(nn.Module):
    """Step embedding plus (null-token-substituted) guidance embedding -> ``(n, cond_dim)``."""

    freqs: Tensor

    def __init__(self, *, guidance_dim: int, embed_dim: int, cond_dim: int) -> None:
        super().__init__()
        self.guidance_dim = guidance_dim
        self.embed_dim = embed_dim
        half = embed_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
        self.register_buffer("freqs", freqs.float(), persistent=False)
        self.time_mlp = nn.Sequential(
            nn.Linear(embed_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim)
        )
        if guidance_dim > 0:
            self.null_token = nn.Parameter(torch.zeros(guidance_dim))
            self.guidance_proj = nn.Linear(guidance_dim, cond_dim)

    def guidance_or_null(self, guidance: Tensor | None, drop: Tensor | None, n: int) -> Tensor:
        """Guidance ``(n, g)`` with rows replaced by the null token where ``drop`` (tau = 0)."""
        null = self.null_token.expand(n, self.guidance_dim)
        if guidance is None:
            return null
        if drop is None:
            return guidance
        return torch.where(drop.reshape(n, 1), null, guidance)

    def forward(self, k: Tensor, g: Tensor | None, n: int) -> Tensor:
        """``(n, cond_dim)`` from steps ``k`` of shape ``(n,)`` or ``()`` (one step for all
        rows, as in a sampler: the step MLP then runs on one row, not ``n``)."""
        args = k.float().reshape(-1, 1) * self.freqs  # = sinusoidal_embedding(k, embed_dim)
        c = self.time_mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))
        if g is not None:
            return c + self.guidance_proj(g)
        return c.expand(n, c.shape[-1])

    def shared(self, k: Tensor, g: Tensor) -> Tensor:
        """The conditioning of guidance rows ``g`` ``(*batch, 1, g)`` that several inputs share
        (broadcast over their sample dim): ``(*batch, 1, cond_dim)``; ``k`` is ``()``."""
        args = k.float().reshape(-1, 1) * self.freqs
        c = self.time_mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))
        return c.reshape(*k.shape, c.shape[-1]) + self.guidance_proj(g)


class _FiLMBlock(nn.Module):
    """Pre-norm residual MLP block with FiLM conditioning (scale, shift given)."""

    def __init__(self, hidden_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden_dim)
        self.fc1 = nn.Linear(hidden_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)

    def forward(self, h: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
        z = self.fc1(F.silu(self.norm(h))) * (1 + scale) + shift
        return h + self.fc2(F.silu(z))


class ResidualMLPScoreNet(nn.Module):
    """Residual MLP noise predictor; guidance by input concatenation and FiLM.

    Args:
        x_dim: size of the denoised vector (1 for the reward).
        guidance_dim: size of the concatenated guidance ``y``; 0 for unconditional.
        hidden_dim: width of the residual blocks.
        num_blocks: number of residual FiLM blocks.
        embed_dim: sinusoidal step-embedding size.

    Shapes: ``x`` ``(*batch, x_dim)``, ``k`` ``(*batch,)`` or ``()`` (one step for every
    row), ``guidance`` ``(*batch, guidance_dim)``, ``drop`` ``(*batch,)`` bool; returns
    ``(*batch, x_dim)``.

    Example:
        >>> net = ResidualMLPScoreNet(x_dim=4, guidance_dim=3)
        >>> net(torch.zeros(2, 4), torch.tensor([1, 7]), torch.zeros(2, 3)).shape
        torch.Size([2, 4])
    """

    def __init__(
        self,
        *,
        x_dim: int,
        guidance_dim: int = 0,
        hidden_dim: int = 64,
        num_blocks: int = 2,
        embed_dim: int = 32,
    ) -> None:
        super().__init__()
        self.x_dim = _check_dim("x_dim", x_dim, 1)
        self.guidance_dim = _check_dim("guidance_dim", guidance_dim, 0)
        _check_dim("hidden_dim", hidden_dim, 1)
        _check_dim("num_blocks", num_blocks, 1)
        _check_dim("embed_dim", embed_dim, 2)
        self.cond = _Conditioning(
            guidance_dim=guidance_dim, embed_dim=embed_dim, cond_dim=hidden_dim
        )
        self.in_proj = nn.Linear(x_dim + guidance_dim, hidden_dim)
        self.blocks = nn.ModuleList(_FiLMBlock(hidden_dim) for _ in range(num_blocks))
        # FiLM parameters of all blocks from one matmul (fewer kernel launches per call)
        self.film = nn.Linear(hidden_dim, 2 * hidden_dim * num_blocks)
        self.out_norm = nn.LayerNorm(hidden_dim)
        self.out = nn.Linear(hidden_dim, x_dim)
        nn.init.zeros_(self.out.weight)  # start at eps = 0: a calm first update
        nn.init.zeros_(self.out.bias)

    #: Guidance of shape ``(*batch, 1, g)`` may be shared by ``x`` rows ``(*batch, M, x_dim)``
    #: (the bisimulation's M samples): its conditioning then runs once per guidance row.
    broadcasts_guidance = True

    def forward(
        self, x: Tensor, k: Tensor, guidance: Tensor | None = None, drop: Tensor | None = None
    ) -> Tensor:
        batch = x.shape[:-1]
        if guidance is not None and drop is None and guidance.shape[:-1] != batch:
            return self._shared_guidance(x, k, guidance)
        n = batch.numel()
        x2 = x.reshape(n, self.x_dim)
        k1 = k if k.dim() == 0 else k.reshape(n)
        g = None
        if self.guidance_dim > 0:
            g_in = None if guidance is None else guidance.reshape(n, self.guidance_dim)
            g = self.cond.guidance_or_null(g_in, drop, n)
        c = self.cond(k1, g, n)
        h = self.in_proj(x2 if g is None else torch.cat([x2, g], dim=-1))
        film = self.film(F.silu(c)).chunk(2 * len(self.blocks), dim=-1)
        for i, block in enumerate(self.blocks):
            h = block(h, film[2 * i], film[2 * i + 1])
        return self.out(F.silu(self.out_norm(h))).reshape(*batch, self.x_dim)

    def _shared_guidance(self, x: Tensor, k: Tensor, guidance: Tensor) -> Tensor:
        """The forward of ``x`` ``(*batch, M, x_dim)`` with guidance ``(*batch, 1, g)`` and one
        step ``k`` for all rows: the conditioning, its FiLM parameters and the guidance's
        part of the input projection run on the guidance rows, the rest on every row."""
        if k.dim() != 0 or guidance.shape[:-2] != x.shape[:-2] or guidance.shape[-2] != 1:
            raise ValueError(
                f"shared guidance must be (*batch, 1, g) for x (*batch, M, x_dim) and one step, "
                f"got guidance {tuple(guidance.shape)}, x {tuple(x.shape)}, k {tuple(k.shape)}"
            )
        c = self.cond.shared(k, guidance)
        w_x, w_g = self.in_proj.weight.split([self.x_dim, self.guidance_dim], dim=1)
        h = F.linear(x, w_x) + F.linear(guidance, w_g, self.in_proj.bias)
        film = self.film(F.silu(c)).chunk(2 * len(self.blocks), dim=-1)
        for i, block in enumerate(self.blocks):
            h = block(h, film[2 * i], film[2 * i + 1])
        return self.out(F.silu(self.out_norm(h)))


class _ResBlock1d(nn.Module):
    """Two 3-tap convolutions with GroupNorm, FiLM from the conditioning, residual skip."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(math.gcd(4, c_in), c_in)
        self.conv1 = nn.Conv1d(c_in, c_out, 3, padding=1)
        self.film = nn.Linear(cond_dim, 2 * c_out)
        self.norm2 = nn.GroupNorm(math.gcd(4, c_out), c_out)
        self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, h: Tensor, c: Tensor) -> Tensor:
        scale, shift = self.film(F.silu(c)).unsqueeze(-1).chunk(2, dim=1)
        z = self.conv1(F.silu(self.norm1(h)))
        z = self.norm2(z) * (1 + scale) + shift
        return self.skip(h) + self.conv2(F.silu(z))


class UNet1DScoreNet(nn.Module):
    """1-D U-Net over the feature axis (the paper's choice), FiLM-conditioned.

    The vector ``x`` of size ``x_dim`` is a length-``x_dim`` sequence with one channel,
    plus a learned per-feature position embedding (features are not translation
    invariant). Downsampling is a stride-2 convolution (length ``ceil(L / 2)``, so
    ``x_dim = 1`` stays length 1); upsampling interpolates back to the skip's length.

    Args:
        x_dim: size of the denoised vector (1 for the reward).
        guidance_dim: size of the guidance ``y``; 0 for unconditional.
        channels: channels per resolution level (default ``(8, 16)``).
        embed_dim: sinusoidal step-embedding size.
        cond_dim: conditioning vector size (step + guidance).

    Shapes: as :class:`ResidualMLPScoreNet`.

    Example:
        >>> net = UNet1DScoreNet(x_dim=1, guidance_dim=3)
        >>> net(torch.zeros(5, 1), torch.full((5,), 3), torch.zeros(5, 3)).shape
        torch.Size([5, 1])
    """

    def __init__(
        self,
        *,
        x_dim: int,
        guidance_dim: int = 0,
        channels: tuple[int, ...] = (8, 16),
        embed_dim: int = 32,
        cond_dim: int = 64,
    ) -> None:
        super().__init__()
        self.x_dim = _check_dim("x_dim", x_dim, 1)
        self.guidance_dim = _check_dim("guidance_dim", guidance_dim, 0)
        if len(channels) < 1:
            raise ValueError(f"channels must be a non-empty tuple of ints, got {channels!r}.")
        for c in channels:
            _check_dim("channels[i]", c, 1)
        self.cond = _Conditioning(guidance_dim=guidance_dim, embed_dim=embed_dim, cond_dim=cond_dim)
        c0 = channels[0]
        self.conv_in = nn.Conv1d(1, c0, 3, padding=1)
        self.pos = nn.Parameter(torch.zeros(c0, x_dim))
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        prev = c0
        for i, c in enumerate(channels):
            self.down.append(_ResBlock1d(prev, c, cond_dim))
            last = i == len(channels) - 1
            self.downsample.append(nn.Identity() if last else nn.Conv1d(c, c, 3, 2, padding=1))
            prev = c
        self.mid = _ResBlock1d(prev, prev, cond_dim)
        self.up = nn.ModuleList()
        for c in reversed(channels):
            self.up.append(_ResBlock1d(prev + c, c, cond_dim))
            prev = c
        self.out_norm = nn.GroupNorm(math.gcd(4, c0), c0)
        self.conv_out = nn.Conv1d(c0, 1, 3, padding=1)
        nn.init.zeros_(self.conv_out.weight)
        if self.conv_out.bias is not None:
            nn.init.zeros_(self.conv_out.bias)

    def forward(
        self, x: Tensor, k: Tensor, guidance: Tensor | None = None, drop: Tensor | None = None
    ) -> Tensor:
        batch = x.shape[:-1]
        n = batch.numel()
        k1 = k if k.dim() == 0 else k.reshape(n)
        g = None
        if self.guidance_dim > 0:
            g_in = None if guidance is None else guidance.reshape(n, self.guidance_dim)
            g = self.cond.guidance_or_null(g_in, drop, n)
        c = self.cond(k1, g, n)
        h = self.conv_in(x.reshape(n, 1, self.x_dim)) + self.pos
        skips = []
        for block, down in zip(self.down, self.downsample, strict=True):
            h = block(h, c)
            skips.append(h)
            h = down(h)
        h = self.mid(h, c)
        for block in self.up:
            skip = skips.pop()
            if h.shape[-1] != skip.shape[-1]:
                h = F.interpolate(h, size=skip.shape[-1], mode="nearest")
            h = block(torch.cat([h, skip], dim=1), c)
        out = self.conv_out(F.silu(self.out_norm(h)))
        return out.reshape(*batch, self.x_dim)
