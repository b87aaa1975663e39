"""Sparse 3D voxel encoder: 5 mm voxels -> at most ``max_tokens`` tokens of width D (reference §2).

The authors use a MinkowskiEngine ResNet14 (stem conv3 + BN + ReLU + 2x sum pooling, then four
BasicBlock stages of stride 2 with planes 64/128/256/512, then a 1x1 conv; total stride 32, so a
token is a 16 cm cell). This module keeps that network's structure, widths, BN momenta and, most
importantly, its **coordinate semantics** — a stride-2 level keeps exactly the cells
``unique(floor(c / 2))`` of its input ("sparse, not generative"), so a 5 mm head-camera cloud
yields a few hundred tokens — on backends that are easy to install (spconv, or pure PyTorch).

Layer formulation (ours vs. the authors' ME ResNet14):

==================  =====================================  ======================================
                    authors (MinkowskiEngine)              here (spconv / pure PyTorch)
==================  =====================================  ======================================
stem                conv 3^3 s1 -> BN(0.02) -> ReLU        submanifold conv 3^3 -> BN(0.02) ->
                    -> sum-pool k2 s2                      ReLU -> sum-pool k2 s2 (identical)
block conv1         conv 3^3 **stride 2** (taps at         conv **kernel 2** stride 2 (taps at
                    2o-1, 2o, 2o+1 per axis)               2o, 2o+1: each input feeds one output)
block conv2         conv 3^3 s1 (outputs = inputs)         submanifold conv 3^3 (identical)
shortcut            conv 1^3 stride 2 (reads only the      conv kernel 2 stride 2 (reads all
                    even child of each output) + BN        <= 8 children) + BN
output sites        unique(floor(c / 2)) per level         unique(floor(c / 2)) per level (same)
final               conv 1^3 512 -> 512, bias              Linear 512 -> D per token (same op)
==================  =====================================  ======================================

Why kernel 2: spconv's strided kernel-3 conv is *generative* (an input at 2o+1 creates outputs o
and o+1), which would change the token set; kernel 2 / stride 2 gives exactly MinkowskiEngine's
output sites. In each stride-2 block the conv1 and shortcut convs read the same input with the
same kernel, so they are computed as one conv with 2 x planes output channels (``down.weight``
rows [:planes] = conv1, [planes:] = shortcut) — identical maths, and it guarantees both branches
share spconv's output ordering. Parameters: 12.5 M at the paper's widths (ME ResNet14: 14.6 M).

Tokens per sample are sorted lexicographically by their (x, y, z) cell, capped at ``max_tokens``
(when over the cap, a farthest-point subset of the cells, identical in training and at inference),
zero-padded, and returned with a 3D sine-cosine embedding of the cell's lower corner in input-voxel
units (the authors' convention) and a padding mask (True = padding). A sample with no voxels gets
one learned "empty" token (not masked), so attention downstream always has a key and the batch
stays aligned.
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dspv2 import pointcloud_jit
from dspv2.models.positional import SinCosPositionEmbedding3D, axis_widths
from dspv2.models.sparse.layers import (
    BACKENDS,
    Backend,
    DownConv3d,
    SparseBatchNorm,
    SubMConv3d,
    make_sparse_input,
    require_backend,
    sparse_sum_pool2,
    spconv_supports,
)
from dspv2.models.sparse.torch_sparse import linear_key

_MAX_GRID = 1 << 20  # voxels per axis; far beyond any crop box, keeps int64 keys safe


@dataclass
class SparseEncoderConfig:
    """Sparse encoder settings (defaults = the paper's ResNet14). The width D comes from the policy.

    ``blocks[i]`` BasicBlocks in stage i (the first has stride 2, the rest stride 1; ResNet14 = 1).
    ``voxel_size`` must match the point-cloud config; it only converts cells to metres (centres).
    ``pos_offset`` / ``pos_max``: token positions (input-voxel units) are shifted and clamped to
    ``[0, pos_max - 1]`` before the sine-cosine embedding.
    ``token_geometry`` (not in the paper; off there) adds to each token a linear embedding of where
    its input voxels lie inside its cell: their mean and spread per axis (in cell units) and their
    count. The cell's corner alone places a token to within a cell (16-32 cm), the convolutions
    have to infer the rest from summed coordinates; this hands the readout the sub-cell position.
    """

    in_channels: int = 3
    stem_channels: int = 64
    planes: tuple[int, ...] = (64, 128, 256, 512)
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    stem_bn_momentum: float = 0.02
    bn_momentum: float = 0.1
    max_tokens: int = 300
    voxel_size: float = 0.005
    pos_temperature: float = 10000.0
    pos_offset: int = 400
    pos_max: int = 800
    backend: Backend = "spconv"
    token_geometry: bool = False

    def __post_init__(self) -> None:
        self.planes = tuple(self.planes)
        self.blocks = tuple(self.blocks)
        for name in ("in_channels", "stem_channels", "max_tokens", "pos_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not self.planes or any(not isinstance(p, int) or p < 1 for p in self.planes):
            raise ValueError(f"planes must be a non-empty tuple of positive integers, got {self.planes}")
        if len(self.blocks) != len(self.planes) or any(not isinstance(b, int) or b < 1 for b in self.blocks):
            raise ValueError(
                f"blocks must give >= 1 block for each of the {len(self.planes)} stages, got {self.blocks}"
            )
        for name in ("stem_bn_momentum", "bn_momentum"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1] (PyTorch convention), got {getattr(self, name)}")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0 metres, got {self.voxel_size}")
        if not self.pos_temperature > 1:
            raise ValueError(f"pos_temperature must be > 1, got {self.pos_temperature}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {list(BACKENDS)}, got {self.backend!r}")

    @property
    def total_stride(self) -> int:
        """Input voxels per token cell edge: 2 (stem pooling) x 2 per stage = 32 by default."""
        return 2 ** (1 + len(self.planes))


@dataclass
class VoxelTokens:
    """Encoder output; T = max_tokens.

    tokens (B, T, D) features, zeros at padding; pos (B, T, D) sine-cosine embedding of each token
    cell, zeros at padding and for the empty token; padding_mask (B, T) bool, True = padding;
    centers (B, T, 3) cell centres in metres in the input frame (zeros at padding);
    num_tokens (B,) int64 cells the network produced before the cap (0 = empty cloud).
    """

    tokens: Tensor
    pos: Tensor
    padding_mask: Tensor
    centers: Tensor
    num_tokens: Tensor


def farthest_point_indices(points: Tensor, k: int) -> Tensor:
    """Indices of ``k`` of the (N, 3) ``points`` chosen by farthest point sampling, in ascending order.

    Deterministic (it starts from point 0, the lowest cell in sort order), so the tokens kept from an
    over-full cloud are the same in training and at inference, and they cover the whole cloud: a
    far object is not dropped the way a nearest-first cut would drop it.
    """
    n = points.shape[0]
    if k >= n:
        return torch.arange(n, device=points.device)
    if points.device.type == "cpu":  # the same loop compiled (or in numpy): no per-op overhead
        p = np.ascontiguousarray(points.to(torch.float32).numpy())
        if pointcloud_jit.available():
            return torch.from_numpy(np.sort(pointcloud_jit.farthest_point_indices(p, k)))
        return torch.from_numpy(_farthest_point_indices_numpy(p, k))
    p = points.to(torch.float32)
    chosen = torch.empty(k, dtype=torch.long, device=points.device)
    dist = torch.full((n,), float("inf"), device=points.device)
    last = torch.zeros((), dtype=torch.long, device=points.device)
    for j in range(k):  # no host sync inside the loop (the index stays a device tensor)
        chosen[j] = last
        dist = torch.minimum(dist, ((p - p[last]) ** 2).sum(1))
        last = torch.argmax(dist)
    return torch.sort(chosen).values


def _farthest_point_indices_numpy(p: np.ndarray, k: int) -> np.ndarray:
    """:func:`farthest_point_indices` on a float32 (N, 3) array: the same float32 arithmetic and the
    same first-maximum tie-break as ``torch.argmax``, so the same indices."""
    chosen = np.empty(k, dtype=np.int64)
    dist = np.full(p.shape[0], np.inf, dtype=np.float32)
    last = 0
    for j in range(k):
        chosen[j] = last
        d = p - p[last]
        np.minimum(dist, (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2], out=dist)
        last = int(np.argmax(dist))
    return np.sort(chosen)


class DownBlock(nn.Module):
    """BasicBlock with stride 2: relu(bn2(subm3(relu(bn1(down_a(x))))) + bn_s(down_s(x))).

    ``down`` computes the conv1 branch (``down_a``) and the shortcut (``down_s``) as one kernel-2
    stride-2 conv with 2 x planes outputs.
    """

    def __init__(self, in_channels: int, planes: int, bn_momentum: float) -> None:
        super().__init__()
        self.planes = planes
        self.down = DownConv3d(in_channels, 2 * planes)
        self.bn1 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.bn_shortcut = SparseBatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SubMConv3d(planes, planes, 3)
        self.bn2 = SparseBatchNorm(planes, momentum=bn_momentum)

    def forward(self, x):
        x = self.down(x)
        main, shortcut = x.features.split(self.planes, dim=1)
        x = self.conv2(x.replace_feature(F.relu(self.bn1(main))))
        return x.replace_feature(F.relu(self.bn2(x.features) + self.bn_shortcut(shortcut)))


class BasicBlock(nn.Module):
    """BasicBlock with stride 1 and identity shortcut: relu(x + bn2(subm3(relu(bn1(subm3(x))))))."""

    def __init__(self, planes: int, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(planes, planes, 3)
        self.bn1 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SubMConv3d(planes, planes, 3)
        self.bn2 = SparseBatchNorm(planes, momentum=bn_momentum)

    def forward(self, x):
        y = self.conv1(x)
        y = self.conv2(y.replace_feature(F.relu(self.bn1(y.features))))
        return y.replace_feature(F.relu(x.features + self.bn2(y.features)))


GEOMETRY_FEATURES = 7  # mean (3) and spread (3) of the voxels inside a cell, and their count


def cell_geometry(voxel_coords: Tensor, batch: Tensor, cells: Tensor, stride: int) -> Tensor:
    """(T, 7) where the input voxels of each token cell lie: per axis the mean position in the cell
    (-1 .. 1 edge to edge) and the standard deviation (cell units x 2), and log(count) / log(stride^3).

    Every voxel's cell ``floor(v / stride)`` is one of the tokens' cells (a stride-2 level keeps
    exactly ``unique(floor(c / 2))``), so voxels and tokens meet on one integer key.
    """
    v = voxel_coords[:, 1:].long()
    vcell = torch.div(v, stride, rounding_mode="floor")
    lo = torch.minimum(vcell.min(0).values, cells.min(0).values)
    hi = torch.maximum(vcell.max(0).values, cells.max(0).values)
    shape = tuple(int(e) for e in (hi - lo + 1).tolist())
    vkey = linear_key(torch.cat([voxel_coords[:, :1].long(), vcell - lo], 1), shape)
    tkey = linear_key(torch.cat([batch[:, None].long(), cells - lo], 1), shape)
    ukey, inverse = torch.unique(vkey, sorted=True, return_inverse=True)
    offset = ((v - vcell * stride).double() + 0.5) / stride  # (0, 1) inside the cell
    n = ukey.shape[0]
    count = offset.new_zeros(n).index_add_(0, inverse, offset.new_ones(len(v)))
    mean = offset.new_zeros((n, 3)).index_add_(0, inverse, offset) / count[:, None]
    var = offset.new_zeros((n, 3)).index_add_(0, inverse, (offset - mean[inverse]) ** 2) / count[:, None]
    per_cell = torch.cat(
        [2 * mean - 1, 2 * var.sqrt(), (count.log() / math.log(stride**3))[:, None]], 1
    ).float()
    where = torch.searchsorted(ukey, tkey)
    if bool((where >= n).any()) or bool((ukey[where.clamp(max=n - 1)] != tkey).any()):
        raise RuntimeError("sparse encoder: a token cell holds no input voxel (coordinate bookkeeping bug)")
    return per_cell[where]


class SparseEncoder(nn.Module):
    """Voxels of a batch of clouds -> padded, position-embedded tokens (see the module docstring)."""

    def __init__(self, cfg: SparseEncoderConfig, dim_model: int) -> None:
        super().__init__()
        require_backend(cfg.backend)
        axis_widths(dim_model)  # validates dim_model for the positional embedding
        self.cfg, self.dim_model = cfg, dim_model
        self.stem_conv = SubMConv3d(cfg.in_channels, cfg.stem_channels, 3)
        self.stem_bn = SparseBatchNorm(cfg.stem_channels, momentum=cfg.stem_bn_momentum)
        stages, channels = [], cfg.stem_channels
        for planes, num_blocks in zip(cfg.planes, cfg.blocks):
            blocks = [DownBlock(channels, planes, cfg.bn_momentum)]
            blocks += [BasicBlock(planes, cfg.bn_momentum) for _ in range(num_blocks - 1)]
            stages.append(nn.Sequential(*blocks))
            channels = planes
        self.stages = nn.ModuleList(stages)
        self.proj = nn.Linear(channels, dim_model)
        self.pos_embed = SinCosPositionEmbedding3D(
            dim_model, cfg.pos_temperature, cfg.pos_offset, cfg.pos_max
        )
        self.empty_token = nn.Parameter(torch.randn(dim_model) * 0.02)
        self.geometry_proj = nn.Linear(GEOMETRY_FEATURES, dim_model) if cfg.token_geometry else None
        self._warned_fallback = False
        self.cpu_inference_kernels = True  # see _backend_for

    def inference_fp32_modules(self, dtype: torch.dtype, device: torch.device) -> list[nn.Module]:
        """What stays fp32 in a low-precision inference copy (:mod:`dspv2.policies.precision`).

        The input layer always: it reads xyz in metres, which bf16 would round to ~8 mm at 1-2 m,
        coarser than a voxel. The whole encoder where inference would run spconv (CUDA, or
        ``cpu_inference_kernels`` off): spconv 2.3 has no bf16 kernels (its dtype table stops at fp16).
        """
        if device.type == "cpu" and self.cpu_inference_kernels:
            return [self.stem_conv]
        return [self] if self.cfg.backend == "spconv" and spconv_supports(device) else [self.stem_conv]

    # ------------------------------------------------------------------ inputs

    def _check_inputs(self, coords: Tensor, feats: Tensor, batch_size: int) -> None:
        if not isinstance(coords, Tensor) or coords.ndim != 2 or coords.shape[1] != 4:
            shape = tuple(coords.shape) if isinstance(coords, Tensor) else type(coords).__name__
            raise ValueError(f"voxel_coords must be an (M, 4) integer tensor [batch, x, y, z], got {shape}")
        if coords.dtype.is_floating_point or coords.dtype == torch.bool or coords.is_complex():
            raise ValueError(f"voxel_coords must be integer voxel indices, got dtype {coords.dtype}")
        c = self.cfg.in_channels
        if not isinstance(feats, Tensor) or feats.ndim != 2 or tuple(feats.shape) != (coords.shape[0], c):
            shape = tuple(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
            raise ValueError(f"voxel_feats must have shape (M={coords.shape[0]}, {c}), got {shape}")
        if not feats.dtype.is_floating_point:
            raise ValueError(f"voxel_feats must be floating point, got dtype {feats.dtype}")
        if coords.device != feats.device:
            raise ValueError(
                f"voxel_coords ({coords.device}) and voxel_feats ({feats.device}) differ in device"
            )
        if isinstance(batch_size, bool) or not isinstance(batch_size, numbers.Integral) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if coords.shape[0]:
            b = coords[:, 0]
            if int(b.min()) < 0 or int(b.max()) >= batch_size:
                got = f"{int(b.min())}..{int(b.max())}"
                raise ValueError(f"voxel_coords batch column must lie in [0, {batch_size}), got {got}")
            if not bool(torch.isfinite(feats).all()):
                raise ValueError("voxel_feats contain NaN or inf")

    def _sparse_input(self, coords: Tensor, feats: Tensor, batch_size: int):
        """Shift coordinates to >= 0 by a multiple of the total stride (floor(c / s) keeps its
        meaning), pad the grid to a multiple of the total stride (else spconv drops border voxels),
        merge duplicate coordinates by averaging their features, sort rows by key."""
        stride = self.cfg.total_stride
        xyz = coords[:, 1:].long()
        shift = torch.div(xyz.min(0).values, stride, rounding_mode="floor") * stride
        xyz = xyz - shift
        extent = xyz.max(0).values + 1
        shape = tuple(int(v) for v in ((extent + stride - 1) // stride * stride).tolist())
        if max(shape) > _MAX_GRID:
            raise ValueError(
                f"voxel_coords span {shape} voxels per axis (max {_MAX_GRID}); crop the cloud first"
            )
        idx = torch.cat([coords[:, :1].long(), xyz], dim=1)
        backend = self._backend_for(feats.device)
        key = linear_key(idx, shape)
        if key.numel() < 2 or bool((key[1:] > key[:-1]).all()):  # already unique and sorted (voxelize)
            return make_sparse_input(feats, idx, shape, batch_size, backend), shift
        key, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
        uidx = idx.new_empty((key.shape[0], 4))
        uidx[inverse] = idx
        ufeats = feats.new_zeros((key.shape[0], feats.shape[1])).index_add(0, inverse, feats)
        ufeats = ufeats / counts.to(feats.dtype)[:, None]
        return make_sparse_input(ufeats, uidx, shape, batch_size, backend), shift

    def _backend_for(self, device: torch.device) -> str:
        """``cfg.backend``, except that spconv falls back to the (identical) pure-torch operators on a
        device the installed spconv wheel does not serve (CPU-only wheel with CUDA tensors, or a
        CUDA wheel with CPU tensors); the weights are the same, only the speed differs.

        Inference on a CPU (no autograd) always takes the pure-torch operators while
        ``cpu_inference_kernels`` is True (default): their gather-GEMM form is several times faster
        than spconv's CPU path and runs in bf16, which spconv 2.3 cannot."""
        if device.type == "cpu" and self.cpu_inference_kernels and not torch.is_grad_enabled():
            return "torch"
        if self.cfg.backend == "spconv" and not spconv_supports(device):
            if not self._warned_fallback:
                warnings.warn(
                    f"spconv as installed does not serve {device.type} tensors; the sparse encoder "
                    "uses its pure-torch backend there (same results, slower)",
                    stacklevel=3,
                )
                self._warned_fallback = True
            return "torch"
        return self.cfg.backend

    # ------------------------------------------------------------------ forward

    def forward(self, voxel_coords: Tensor, voxel_feats: Tensor, batch_size: int) -> VoxelTokens:
        """voxel_coords (M, 4) int [b, x, y, z], voxel_feats (M, C) -> :class:`VoxelTokens` (B, T, D)."""
        self._check_inputs(voxel_coords, voxel_feats, batch_size)
        feats = voxel_feats.to(self.stem_conv.weight.dtype)  # fp32 also in a bf16 copy (see above)
        batch_size = int(batch_size)
        stride = self.cfg.total_stride
        if voxel_coords.shape[0] == 0:
            batch = voxel_coords.new_zeros((0,), dtype=torch.long)
            cells = voxel_coords.new_zeros((0, 3), dtype=torch.long)
            out = feats.new_zeros((0, self.dim_model), dtype=self.proj.weight.dtype)
            if torch.is_grad_enabled():  # keep every parameter in the graph (zero grads) for DDP
                out = out + 0.0 * sum(p.sum() for p in self.parameters() if p is not self.empty_token)
        else:
            x, shift = self._sparse_input(voxel_coords, feats, batch_size)
            stem = self.stem_conv(x).features.to(self.stem_bn.weight.dtype)
            x = x.replace_feature(F.relu(self.stem_bn(stem)))
            x = sparse_sum_pool2(x)
            for stage in self.stages:
                x = stage(x)
            idx = x.indices.long()
            batch = idx[:, 0]
            cells = idx[:, 1:] + torch.div(shift, stride, rounding_mode="floor")  # token grid, unshifted
            out = self.proj(x.features)
            if self.geometry_proj is not None:
                geometry = cell_geometry(voxel_coords, batch, cells, stride)
                out = out + self.geometry_proj(geometry.to(out.dtype))
        return self._pack(batch, cells, out, batch_size)

    def _pack(self, batch: Tensor, cells: Tensor, feats: Tensor, batch_size: int) -> VoxelTokens:
        """Sort per sample by cell, cap at max_tokens, pad; empty samples get the empty token."""
        cap, stride, dev = self.cfg.max_tokens, self.cfg.total_stride, feats.device
        n = feats.shape[0]
        if n:
            lo = cells.min(0).values
            shape = tuple(int(v) for v in (cells.max(0).values - lo + 1).tolist())
            order = torch.argsort(linear_key(torch.cat([batch[:, None], cells - lo], 1), shape))
            batch, cells, feats = batch[order], cells[order], feats[order]
        num_tokens = torch.bincount(batch, minlength=batch_size)
        starts = torch.cumsum(num_tokens, 0) - num_tokens
        keep = torch.ones(n, dtype=torch.bool, device=dev)
        for i in torch.nonzero(num_tokens > cap).flatten().tolist():
            # over the cap: a spatially even subset, the same in training and at inference
            a = int(starts[i])
            chosen = farthest_point_indices(cells[a : a + int(num_tokens[i])], cap)
            keep[a : a + int(num_tokens[i])] = False
            keep[a + chosen] = True
        batch, cells, feats = batch[keep], cells[keep], feats[keep]
        kept = torch.bincount(batch, minlength=batch_size)
        slot = torch.arange(batch.shape[0], device=dev) - (torch.cumsum(kept, 0) - kept)[batch]

        corner = cells * stride  # lower corner of each token cell in input-voxel units
        b, d = batch_size, self.dim_model
        tokens = feats.new_zeros((b, cap, d)).index_put((batch, slot), feats)
        pos = feats.new_zeros((b, cap, d)).index_put((batch, slot), self.pos_embed(corner).to(feats.dtype))
        centers_m = (corner.to(feats.dtype) + stride / 2) * self.cfg.voxel_size
        centers = feats.new_zeros((b, cap, 3)).index_put((batch, slot), centers_m)
        padding_mask = torch.arange(cap, device=dev)[None, :] >= kept[:, None]
        # an empty cloud -> one unmasked learned token in slot 0 (always in the graph: no unused params)
        first = (kept == 0)[:, None] & (torch.arange(cap, device=dev) == 0)[None, :]
        tokens = torch.where(first[..., None], self.empty_token.to(feats.dtype), tokens)
        padding_mask = padding_mask & ~first
        return VoxelTokens(tokens, pos, padding_mask, centers, num_tokens)
