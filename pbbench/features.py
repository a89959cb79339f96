"""Model inputs shared by every world model: crop channels, action and response features.

Shape letters: B batch, A = 33 along-track and L = 25 lateral crop samples (``CropGrid``:
``u_a = -1 + a * 5/32`` m along the heading, ``v_l = -2.5 + l * 5/24`` m to the left; the
action entry is at u = v = 0).

Crop channels (paper App. A.1), ``crop_channels(...) -> (B, 5, A, L)``:

0. anchor-relative height / 3 m (0 where invalid);
1. validity;
2. sweep weight: the planned bucket footprint, u in [0, travel], |v| <= bucket width / 2,
   with a linear one-sample edge so the raster changes smoothly with travel;
3. depth-weighted sweep: sweep weight * depth / 1.5 m;
4. along-track progress u / travel, clipped to [0, 1], inside the sweep (0 outside).

Explicit current-view priors of the information ablation (paper App. "Cumulative
information ablation"), ``prior_channels(...) -> (B, 4, A, L)``:

0-1. height gradient d(h)/du, d(h)/dv [m/m] by central differences over valid neighbours;
2.   fill: material above the nominal cut path inside the sweep, sweep * max(0, h_rel + depth) / 1.5 m;
3.   inflow: material above the sweep's mean height outside it, decaying over INFLOW_DECAY_M from
     the footprint, max(0, h - h_sweep) / 3 m * exp(-d / INFLOW_DECAY_M) (what can slide into the cut).

Action features (App. A.1), ``action_features(action) -> (B, 6)``: heading sin, cos,
travel / 5 m, depth / 1.2 m, speed / 2.5 m/s, curl / 60 deg.

Response features (App. A.3), ``response_features(outcome, measured) -> (..., 4)``:
[V, F, q, R] divided by the joint-score scales c = [1.5 m3, 100 kN, 0.5 m3, 0.5 m3],
unmeasured channels zeroed.
"""

from __future__ import annotations

import torch

from pbdata.schema import CROP_SHAPE, CropGrid

GRID = CropGrid()
A, L = CROP_SHAPE
CHANNEL_COUNT = 5
ACTION_FEATURE_COUNT = 6

HEIGHT_SCALE_M = 3.0
"""Divisor of anchor-relative height in crop channel 0 [m] (App. A.1)."""
SWEEP_DEPTH_SCALE_M = 1.5
"""Divisor of nominal depth in the depth-weighted sweep channel [m] (App. A.1)."""
BUCKET_WIDTH_M = 1.4
"""Lateral width of the rasterised sweep [m] (MiniSlope's bucket cuts 1.35 m)."""
ANCHOR_RADIUS_M = 0.75
"""Cells within this distance of the entry define the height anchor [m]."""
INFLOW_DECAY_M = 1.0
"""Distance over which the inflow prior decays away from the sweep footprint [m]."""
ACTION_SCALES = (1.0, 1.0, 5.0, 1.2, 2.5, 60.0)
"""Divisors of [sin, cos, travel_m, depth_m, speed_mps, curl_deg] (App. A.1)."""
JOINT_SCALES = (1.5, 100.0, 0.5, 0.5)
"""Outcome scales c of the joint score J: [1.5 m3, 100 kN, 0.5 m3, 0.5 m3] (Eq. 5)."""
DELTA_SCALE_M = 0.08
"""Terrain-change scale of J and of the deformation-evidence input [m] (Eq. 5, App. A.3)."""


def crop_uv_m(device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop sample coordinates: u (A, 1) along the heading and v (1, L) to the left [m]."""
    u = GRID.u0_m + GRID.du_m * torch.arange(A, device=device, dtype=torch.float32)
    v = GRID.v0_m + GRID.dv_m * torch.arange(L, device=device, dtype=torch.float32)
    return u[:, None], v[None, :]


def anchor_height_m(height_m: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B,) anchor height [m]: valid mean within ANCHOR_RADIUS_M of the entry, else the
    valid crop mean, else 0.

    height_m: (B, A, L) absolute height [m]; valid: (B, A, L) bool.
    """
    u, v = crop_uv_m(height_m.device)
    near = ((u**2 + v**2) <= ANCHOR_RADIUS_M**2).float()  # (A, L)
    w = valid.float()
    h = torch.where(valid, height_m, torch.zeros_like(height_m))
    near_n = (w * near).sum((1, 2))
    all_n = w.sum((1, 2))
    near_mean = (h * near).sum((1, 2)) / near_n.clamp_min(1)
    all_mean = h.sum((1, 2)) / all_n.clamp_min(1)
    return torch.where(near_n > 0, near_mean, torch.where(all_n > 0, all_mean, torch.zeros_like(all_mean)))


def sweep_channels(action: torch.Tensor) -> torch.Tensor:
    """(B, 3, A, L) sweep weight, depth-weighted sweep and progress from action (B, 8)."""
    u, v = crop_uv_m(action.device)
    travel = action[:, 2].clamp_min(1e-3)[:, None, None]  # (B, 1, 1)
    depth = action[:, 3][:, None, None]
    half = BUCKET_WIDTH_M / 2
    along = ((u + GRID.du_m / 2) / GRID.du_m).clamp(0, 1) * ((travel - u + GRID.du_m / 2) / GRID.du_m).clamp(0, 1)
    across = ((half - v.abs() + GRID.dv_m / 2) / GRID.dv_m).clamp(0, 1)  # (1, L)
    weight = along * across  # (B, A, L)
    progress = (u / travel).clamp(0, 1) * (weight > 0)
    return torch.stack([weight, weight * depth / SWEEP_DEPTH_SCALE_M, progress], dim=1)


def crop_channels(height_m: torch.Tensor, valid: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """(B, 5, A, L) local-prior input channels (module docstring) from a pre-action crop.

    height_m: (B, A, L) absolute height [m] (any value where invalid); valid: (B, A, L) bool;
    action: (B, 8) planned action (``pbdata.schema.ACTION_NAMES``).
    """
    anchor = anchor_height_m(height_m, valid)[:, None, None]  # (B, 1, 1)
    rel = torch.where(valid, (height_m - anchor) / HEIGHT_SCALE_M, torch.zeros_like(height_m))
    return torch.cat([rel[:, None], valid[:, None].float(), sweep_channels(action)], dim=1)


def prior_channels(height_m: torch.Tensor, valid: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """(B, 4, A, L) gradient (2), fill and inflow priors (module docstring); 0 where invalid.

    height_m: (B, A, L) absolute height [m]; valid: (B, A, L) bool; action: (B, 8).
    """
    anchor = anchor_height_m(height_m, valid)[:, None, None]
    v = valid.float()
    h = torch.where(valid, height_m - anchor, torch.zeros_like(height_m))  # (B, A, L) [m]

    def central(x: torch.Tensor, w: torch.Tensor, dim: int, step_m: float) -> torch.Tensor:
        # zero padding: a neighbour outside the crop counts as invalid
        pad = (0, 0, 1, 1) if dim == 1 else (1, 1, 0, 0)
        xp, wp = torch.nn.functional.pad(x, pad), torch.nn.functional.pad(w, pad)
        fwd, bwd = xp.narrow(dim, 2, x.shape[dim]), xp.narrow(dim, 0, x.shape[dim])
        wf, wb = wp.narrow(dim, 2, x.shape[dim]) * w, wp.narrow(dim, 0, x.shape[dim]) * w
        # central where both neighbours are valid, one-sided where one is, 0 where none is
        return (wf * (fwd - x) + wb * (x - bwd)) / ((wf + wb).clamp_min(1.0) * step_m)

    grad_u = central(h, v, 1, GRID.du_m)
    grad_v = central(h, v, 2, GRID.dv_m)
    sweep = sweep_channels(action)[:, 0]  # (B, A, L)
    depth = action[:, 3][:, None, None]
    fill = sweep * (h + depth).clamp_min(0) * v / SWEEP_DEPTH_SCALE_M
    u, vv = crop_uv_m(height_m.device)
    travel = action[:, 2][:, None, None]
    du = (u - travel).clamp_min(0) + (-u).clamp_min(0)  # distance to [0, travel] along u
    dv = (vv.abs() - BUCKET_WIDTH_M / 2).clamp_min(0)
    dist = torch.sqrt(du**2 + dv**2)  # (B, A, L) distance to the footprint [m]
    w_sweep = sweep * v
    h_sweep = (h * w_sweep).sum((1, 2), keepdim=True) / w_sweep.sum((1, 2), keepdim=True).clamp_min(1e-6)
    inflow = (h - h_sweep).clamp_min(0) / HEIGHT_SCALE_M * torch.exp(-dist / INFLOW_DECAY_M) * v * (sweep < 1)
    return torch.stack([grad_u, grad_v, fill, inflow], dim=1)


def action_features(action: torch.Tensor) -> torch.Tensor:
    """(..., 6) normalised action features from actions (..., 8)."""
    scale = action.new_tensor(ACTION_SCALES)
    return action[..., :6] / scale


def response_features(outcome: torch.Tensor, measured: torch.Tensor) -> torch.Tensor:
    """(..., 4) outcomes [V, F, q, R] / c with unmeasured channels zeroed."""
    scaled = outcome / outcome.new_tensor(JOINT_SCALES)
    return torch.where(measured, scaled, torch.zeros_like(scaled))
