"""Batched MiniSlope relaxation in torch: B worlds (B, N, M) at once, on any torch device.

The same fixed-point rule as the compiled kernel (``relax._relax_kernel``): heights quantized
to int32 multiples of ``QUANTUM_M`` above each world's floor, four disjoint edge classes in
symmetric order, only edges with both cells in the world's box, the box re-fitted every sweep
to the cells whose height changed plus one, the open boundary drained after the classes, and
each changed cell finally given h + (quanta gained) x QUANTUM_M. Every operation is an integer
one, or a float32 product / float64 scaling that IEEE arithmetic rounds the same way on every
device, so the result equals ``relax_batch`` bit for bit (tested on CPU; ``pbbench perf minislope
--device cuda`` checks it on the GPU in the same run). Each class is one whole-batch tensor
update masked by the boxes, so a GPU runs thousands of worlds per sweep.
"""

from __future__ import annotations

import numpy as np
import torch

from pbdata.generators.minislope.relax import (
    _LIMIT_Q,
    _PER_M,
    QUANTUM_M,
    RelaxStats,
    _half_gain,
    _relax_quanta,
    _to_quanta,
)


def _flux(ex: torch.Tensor, mov: torch.Tensor, half_gain: float | None, tol: int) -> torch.Tensor:
    """Whole-quanta flux of an excess drop ``ex`` (int32), at most ``mov``; 0 where ex <= tol
    (``relax._flux_quanta``: a shift at gain 1, else a float32 product)."""
    if half_gain is None:
        g = ex >> 1
    else:
        g = (ex.to(torch.float32) * np.float32(half_gain)).trunc().to(torch.int32)
    return torch.where(ex > tol, torch.minimum(g, mov), torch.zeros_like(ex))


def _first_last(any_: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(first, last) True index along dim 1 of ``any_`` (B, K) bool (meaningless where none)."""
    k = any_.shape[1]
    first = torch.argmax(any_.to(torch.int8), dim=1)
    last = k - 1 - torch.argmax(any_.flip(1).to(torch.int8), dim=1)
    return first, last


def relax_batch_torch(
    height_m: torch.Tensor,
    support_m: torch.Tensor,
    repose_deg: np.ndarray | float,
    cell_size_m: float,
    boxes: np.ndarray | None = None,
    flux_gain: float = 1.0,
    tol_m: float = 1e-4,
    max_sweeps: int = 20000,
    floor_m: np.ndarray | float = 0.0,
) -> list[RelaxStats]:
    """``relax_batch`` for torch float64 tensors: ``height_m`` (B, N, M) relaxed in place over ``support_m``.

    ``repose_deg``, ``floor_m`` scalars or (B,); ``boxes`` (B, 4) int (r0, r1, c0, c1) half-open
    (default: whole grids). Returns one ``RelaxStats`` per world, equal to ``relax_batch``'s."""
    for name, a in (("height_m", height_m), ("support_m", support_m)):
        if not (isinstance(a, torch.Tensor) and a.dtype == torch.float64 and a.ndim == 3):
            raise ValueError(f"{name} must be a 3-D float64 torch tensor (B, N, M)")
    if support_m.shape != height_m.shape or support_m.device != height_m.device:
        raise ValueError(f"support_m must have shape {tuple(height_m.shape)} on {height_m.device}")
    h, s = height_m, support_m
    if bool((h < s).any()):
        raise ValueError("height_m must be >= support_m everywhere (material cannot lie below the support)")
    nb, nr, nc = h.shape
    dev = h.device
    reposes = np.broadcast_to(np.asarray(repose_deg, np.float64), (nb,))
    crit = torch.tensor([_relax_quanta(float(r), cell_size_m, tol_m)[0] for r in reposes], dtype=torch.int32,
                        device=dev).view(nb, 1, 1)
    tol = _to_quanta(tol_m)
    half_gain = _half_gain(flux_gain)
    floor = torch.as_tensor(np.broadcast_to(np.asarray(floor_m, np.float64), (nb,)).copy(), device=dev).view(nb, 1, 1)
    q0 = torch.floor((h - floor) * _PER_M + 0.5)
    if bool((q0.abs() >= _LIMIT_Q).any()):
        raise ValueError("relax: a height is 512 m or more from floor_m (fixed-point range); shift the heights or floor_m")
    q = q0.to(torch.int32)
    sq = (q0 - torch.floor((h - s) * _PER_M)).to(torch.int32)
    if boxes is None:
        bx = torch.tensor([[0, nr, 0, nc]] * nb, dtype=torch.int64)
    else:
        b = torch.as_tensor(np.asarray(boxes, np.int64).reshape(nb, 4))
        bx = torch.stack([b[:, 0].clamp(min=0), b[:, 1].clamp(max=nr), b[:, 2].clamp(min=0), b[:, 3].clamp(max=nc)], 1)
    bx = bx.to(dev)
    r0, r1, c0, c1 = (bx[:, i].clone() for i in range(4))
    active = (r1 > r0) & (c1 > c0)
    converged = ~active
    big = 1 << 30
    ur0 = torch.full((nb,), big, dtype=torch.int64, device=dev)
    uc0 = ur0.clone()
    ur1 = torch.full((nb,), -1, dtype=torch.int64, device=dev)
    uc1 = ur1.clone()
    sweeps = torch.zeros(nb, dtype=torch.int64, device=dev)
    updates = torch.zeros_like(sweeps)
    left = torch.zeros_like(sweeps)
    rows = torch.arange(nr, device=dev).view(1, nr, 1)
    cols = torch.arange(nc, device=dev).view(1, 1, nc)
    # each class as (a, b) index pairs: y-edges (i, i + 1) of rows i = k mod 2, x-edges of columns
    my = [len(range(k, nr - 1, 2)) for k in range(2)]
    mx = [len(range(k, nc - 1, 2)) for k in range(2)]
    views = [(lambda t, k=k: (t[:, k:k + 2 * my[k]:2], t[:, k + 1:k + 1 + 2 * my[k]:2])) for k in range(2)]
    views += [(lambda t, k=k: (t[:, :, k:k + 2 * mx[k]:2], t[:, :, k + 1:k + 1 + 2 * mx[k]:2])) for k in range(2)]
    sides = (lambda t: t[:, 0, :], lambda t: t[:, nr - 1, :], lambda t: t[:, :, 0], lambda t: t[:, :, nc - 1])
    crit_side = crit.view(nb, 1)
    sweep = 0
    while sweep < max_sweeps and bool(active.any()):
        sweep += 1
        sweeps += active
        updates += torch.where(active, (r1 - r0) * (c1 - c0), 0)
        live = active.view(nb, 1, 1)
        inbox = (rows >= r0.view(nb, 1, 1)) & (rows < r1.view(nb, 1, 1)) & (cols >= c0.view(nb, 1, 1)) \
            & (cols < c1.view(nb, 1, 1)) & live
        prev = q.clone()
        for i in range(4):
            k = i if sweep & 1 else 3 - i
            (qa, qb), (sa, sb), (ma, mb) = views[k](q), views[k](sq), views[k](inbox)
            if qa.numel() == 0:
                continue
            d = qa - qb
            pos = d > 0
            f = _flux(d.abs() - crit, torch.where(pos, qa - sa, qb - sb), half_gain, tol)
            f = torch.where(ma & mb, f, 0)
            fs = torch.where(pos, f, -f)
            qa.sub_(fs)
            qb.add_(fs)
        for side in sides:  # open boundary: top, bottom, left, right (a corner drains twice)
            a, sa, m = side(q), side(sq), side(inbox)
            f = torch.where(m, _flux(a - crit_side, a - sa, half_gain, tol), 0)
            a.sub_(f)
            left += f.sum(1, dtype=torch.int64)
        chg = q != prev
        any_r, any_c = chg.any(2), chg.any(1)
        has = any_r.any(1)
        done = active & ~has
        converged |= done
        active &= has
        fr0, fr1 = _first_last(any_r)
        fc0, fc1 = _first_last(any_c)
        ur0 = torch.where(active, torch.minimum(ur0, fr0), ur0)
        ur1 = torch.where(active, torch.maximum(ur1, fr1 + 1), ur1)
        uc0 = torch.where(active, torch.minimum(uc0, fc0), uc0)
        uc1 = torch.where(active, torch.maximum(uc1, fc1 + 1), uc1)
        r0 = torch.where(active, (fr0 - 1).clamp(min=0), r0)
        r1 = torch.where(active, (fr1 + 2).clamp(max=nr), r1)
        c0 = torch.where(active, (fc0 - 1).clamp(min=0), c0)
        c1 = torch.where(active, (fc1 + 2).clamp(max=nc), c1)
    gained = q.to(torch.float64) - q0
    h.copy_(torch.where(gained != 0, torch.maximum(h + gained * QUANTUM_M, s), h))
    area = cell_size_m**2
    out = torch.stack([sweeps, updates, converged.to(torch.int64), left, ur0, ur1, uc0, uc1], 1).cpu().numpy()
    return [RelaxStats(int(o[0]), int(o[1]), bool(o[2]), int(o[3]) * QUANTUM_M * area,
                       (int(o[4]), int(o[5]), int(o[6]), int(o[7])) if o[5] >= 0 else (0, 0, 0, 0)) for o in out]

