"""World-map geometry: registered writes, world-to-action reads, tile scores (App. A.2).

The world map spans 30 x 30 m with 0.25 m cells (W = 120 per side) and 1 m tiles (T = 30
per side, 4 x 4 cells each). World cell ``[iy, ix]`` covers x in [ix * 0.25, (ix + 1) * 0.25)
m and y in [iy * 0.25, (iy + 1) * 0.25) m, so world maps are (B, C, W, W) with rows along y.
A crop sample at (u, v) in the action frame lies at
``entry + u (cos h, sin h) + v (-sin h, cos h)`` in the world (``pbdata.schema``).

Everything here is batched and vectorised: writes scatter all B x A x L samples at once,
reads gather or bilinearly resample them; no Python loop over cells or samples.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pbbench.features import GRID, A, L, crop_uv_m

W = GRID.world_cells  # 120 cells per side
CELL_M = GRID.world_cell_m
TILE_CELLS = int(round(GRID.tile_m / GRID.world_cell_m))  # 4
T = W // TILE_CELLS  # 30 tiles per side
SIZE_M = GRID.world_size_m


def crop_world_xy_m(transform: torch.Tensor) -> torch.Tensor:
    """(B, A, L, 2) world (x, y) of every crop sample [m] for transforms (B, 3) = (x, y, heading)."""
    u, v = crop_uv_m(transform.device)
    x0, y0, h = transform[:, 0, None, None], transform[:, 1, None, None], transform[:, 2, None, None]
    c, s = torch.cos(h), torch.sin(h)
    x = x0 + u * c - v * s
    y = y0 + u * s + v * c
    return torch.stack([x, y], dim=-1)


def world_cells(transform: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest world cell of each crop sample: flat index (B, A*L) int64 and inside (B, A*L) bool."""
    xy = crop_world_xy_m(transform).reshape(transform.shape[0], A * L, 2)  # (B, N, 2)
    ij = torch.floor(xy / CELL_M).long()  # (B, N, 2) = (ix, iy)
    inside = ((ij >= 0) & (ij < W)).all(-1)
    ij = ij.clamp(0, W - 1)
    return ij[..., 1] * W + ij[..., 0], inside


def register(values: torch.Tensor, valid: torch.Tensor, transform: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Registered write of crop values into world cells (App. A.2).

    Each valid crop sample goes to its nearest world cell; samples of the same event that
    land in one cell are averaged; samples outside the world are dropped.

    values: (B, C, A, L); valid: (B, A, L) bool; transform: (B, 3).
    Returns mean (B, C, W, W) (0 where unsupported) and support (B, 1, W, W) bool.
    """
    B, C = values.shape[:2]
    flat, inside = world_cells(transform)  # (B, N)
    w = (valid.reshape(B, A * L) & inside).to(values.dtype)  # (B, N)
    src = torch.cat([values.reshape(B, C, A * L) * w[:, None], w[:, None]], 1)  # (B, C + 1, N): sums and counts
    sums = values.new_zeros(B, C + 1, W * W).scatter_add_(2, flat[:, None].expand(B, C + 1, A * L), src)
    count = sums[:, C:]  # (B, 1, W*W)
    mean = sums[:, :C] / count.clamp_min(1)
    return mean.reshape(B, C, W, W), (count > 0).reshape(B, 1, W, W)


def bilinear_cells(transform: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear stencil of each crop sample on the cell grid (cell centres at (i + 0.5) * 0.25 m).

    Returns flat cell indices (B, 4, N) int64, their flat tile indices (B, 4, N) int64 and
    weights (B, 4, N), zero for corners outside the world (``grid_sample`` semantics with
    zero padding and align_corners=False).
    """
    B = transform.shape[0]
    f = crop_world_xy_m(transform).reshape(B, A * L, 2) / CELL_M - 0.5  # (B, N, 2) continuous cell coords
    f0 = torch.floor(f)
    t = f - f0
    corner = f0[:, None] + f0.new_tensor([[0, 0], [1, 0], [0, 1], [1, 1]])[None, :, None]  # (B, 4, N, 2)
    w1 = torch.stack([1 - t, t], 1)  # (B, 2, N, 2): weight of offset 0 / 1 per axis
    wts = w1[:, [0, 1, 0, 1], :, 0] * w1[:, [0, 0, 1, 1], :, 1]  # (B, 4, N)
    inside = ((corner >= 0) & (corner <= W - 1)).all(-1)
    corner = corner.clamp(0, W - 1)
    tile = torch.floor(corner / TILE_CELLS)
    idx = (corner[..., 1] * W + corner[..., 0]).long()
    return idx, (tile[..., 1] * T + tile[..., 0]).long(), wts * inside


def read_cells(world: torch.Tensor, transform: torch.Tensor, tile_keep: torch.Tensor | None = None) -> torch.Tensor:
    """World-to-action bilinear read of cell maps (B, C, W, W) -> (B, C, A, L), without
    touching the whole map: only the 4 x A x L stencil cells are gathered.

    tile_keep: optional (B, T*T) bool; cells of tiles not kept read as 0 (sparse reads).
    """
    B, C = world.shape[:2]
    idx, tile, wts = bilinear_cells(transform)  # (B, 4, N)
    if tile_keep is not None:
        wts = wts * tile_keep.gather(1, tile.flatten(1)).reshape_as(wts)
    vals = world.reshape(B, C, W * W).gather(2, idx.flatten(1)[:, None].expand(B, C, 4 * A * L))  # (B, C, 4N)
    return (vals.reshape(B, C, 4, A * L) * wts[:, None]).sum(2).reshape(B, C, A, L)


def gather(world: torch.Tensor, transform: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-cell read of world maps (B, C, W, W) at the crop of ``transform`` (B, 3).

    Returns values (B, C, A, L) and inside (B, A, L) bool (sample lies in the world).
    """
    B, C = world.shape[:2]
    flat, inside = world_cells(transform)  # (B, N)
    out = world.reshape(B, C, W * W).gather(2, flat[:, None].expand(B, C, A * L))  # (B, C, N)
    return out.reshape(B, C, A, L), inside.reshape(B, A, L)


def resample(world: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """World-to-action bilinear resampling (App. A.2): (B, C, H, H) -> (B, C, A, L).

    ``world`` covers the 30 m world at any resolution H (120 cells or 30 tiles); samples
    outside the world read 0.
    """
    xy = crop_world_xy_m(transform)  # (B, A, L, 2)
    grid = xy / SIZE_M * 2 - 1  # normalised to [-1, 1], align_corners=False convention
    return F.grid_sample(world, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def tile_pool(world: torch.Tensor) -> torch.Tensor:
    """Sum over each 1 m tile: (B, C, W, W) -> (B, C, T, T)."""
    B, C = world.shape[:2]
    rows = world.reshape(B, C, T, TILE_CELLS, W).sum(3)  # (B, C, T, W): contiguous reductions are fast
    return rows.reshape(B, C, T, T, TILE_CELLS).sum(-1)


def tile_scores(abs_sum: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Tile evidence score rho (B, T*T): mean |dH| over supported cells and event channels.

    abs_sum, count: (B, E, T, T) per-event tile sums of |dH| [m] and of supported cells.
    Tiles without a supported cell score -inf.
    """
    num, den = abs_sum.sum(1).flatten(1), count.sum(1).flatten(1)  # (B, T*T)
    return torch.where(den > 0, num / den.clamp_min(1), torch.full_like(num, float("-inf")))


def topk_tiles(score: torch.Tensor, k: int) -> torch.Tensor:
    """(B, T*T) bool: the k highest-scoring active tiles (App. A.2, K = 12)."""
    top = score.topk(min(k, score.shape[1]), dim=1)
    return torch.zeros_like(score, dtype=torch.bool).scatter(1, top.indices, torch.isfinite(top.values))
