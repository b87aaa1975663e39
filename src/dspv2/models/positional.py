"""Fixed 3D sine-cosine positional embedding of voxel tokens (reference §2, ``SparsePositionalEncoding``).

For a width D the three axes get ``Dx = Dy = 2 * floor(D / 6)`` and ``Dz = D - Dx - Dy`` channels
(170 / 170 / 172 at D = 512 and 128 / 128 / 128 at D = 384, exactly the authors' floor(D/3) split;
the factor 2 keeps every axis even so that D = 256 also works: 84 / 84 / 88). A position p on an
axis of width Da is embedded as

    PE(p)[2k] = sin(p / T^(2k / Da)),   PE(p)[2k + 1] = cos(p / T^(2k / Da)),   k < Da / 2,

interleaved, with temperature T = 10000, and the result is [PE_x | PE_y | PE_z]. Positions are
integer coordinates in *input-voxel units* (5 mm at the default voxel size), shifted by
``offset`` and clamped to ``[0, max_pos - 1]``; the defaults (400, 800) cover [-2 m, +2 m) at 5 mm.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def axis_widths(dim: int) -> tuple[int, int, int]:
    """Per-axis channel counts (x, y, z) for a total width ``dim`` (even, >= 6)."""
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 6 or dim % 2:
        raise ValueError(f"3D sine-cosine embedding needs an even width >= 6, got {dim!r}")
    d = 2 * (dim // 6)
    return d, d, dim - 2 * d


class SinCosPositionEmbedding3D(nn.Module):
    """positions (..., 3) in input-voxel units -> embeddings (..., dim). No parameters."""

    def __init__(self, dim: int, temperature: float = 10000.0, offset: int = 400, max_pos: int = 800) -> None:
        super().__init__()
        self.widths = axis_widths(dim)
        if not temperature > 1:
            raise ValueError(f"temperature must be > 1, got {temperature}")
        if max_pos < 1:
            raise ValueError(f"max_pos must be >= 1, got {max_pos}")
        self.dim, self.temperature, self.offset, self.max_pos = (
            dim,
            float(temperature),
            int(offset),
            int(max_pos),
        )

    def extra_repr(self) -> str:
        return f"dim={self.dim}, widths={self.widths}, offset={self.offset}, max_pos={self.max_pos}"

    def forward(self, positions: Tensor) -> Tensor:
        if positions.shape[-1] != 3:
            raise ValueError(f"positions must have shape (..., 3), got {tuple(positions.shape)}")
        # float64 keeps sin/cos of arguments up to ~800 accurate to ~1e-13 before the final cast
        p = (positions.to(torch.float64) + self.offset).clamp(0, self.max_pos - 1)
        parts = []
        for axis, width in enumerate(self.widths):
            k = torch.arange(width // 2, dtype=torch.float64, device=positions.device)
            angle = p[..., axis : axis + 1] / self.temperature ** (2 * k / width)
            parts.append(torch.stack([angle.sin(), angle.cos()], dim=-1).flatten(-2))
        out = torch.cat(parts, dim=-1)
        dtype = positions.dtype if positions.dtype.is_floating_point else torch.get_default_dtype()
        return out.to(dtype)
