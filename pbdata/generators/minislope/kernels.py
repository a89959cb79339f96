"""Compiled kernels of the MiniSlope scoop stages other than relaxation (``physics.py`` calls them).

Cut (``_sweep_cells``, ``_lip_path``, ``_cross_section``, ``_station_forces``, ``_remove``,
``_label_crop``), cutting resistance under the sweep (``_resistance_kernel``, ``_gather_mean``),
loose-pocket run-out (``_pocket_kernel``), localized failure (``_fail_kernel``) and spill
(``_spill_kernel``); relaxation lives in ``relax.py``. Arrays are (N, N) world fields indexed
``[row = y, col = x]`` (``world.py``); ``labels`` (N, N) uint8 holds the bits below.

Every compiled function here calls only compiled functions of this file and reads only this
file's globals: numba's cache is invalidated by a change to a function's own source file only.
"""

from __future__ import annotations

import math

import numpy as np

from pbdata.paths import njit_cached

FOOTPRINT = 1  # label bit: cell swept by the bucket
LIP = 2  # label bit: footprint cell of the spill zone at the end of the sweep
CROP = 4  # label bit: cell centre inside the 5 x 5 m action-frame crop


@njit_cached()
def _sweep_cells(n, ex, ey, ch, sh, n_st, du, n_lat, dv, width, cell):
    """World cell (row, col) of every sweep sample, (n_st, n_lat) each; -1 where off the world."""
    rows = np.full((n_st, n_lat), -1, np.int64)
    cols = np.full((n_st, n_lat), -1, np.int64)
    for k in range(n_st):
        u = k * du
        for m in range(n_lat):
            v = -0.5 * width + (m + 0.5) * dv
            c = int(math.floor((ex + u * ch - v * sh) / cell))
            r = int(math.floor((ey + u * sh + v * ch) / cell))
            if 0 <= r < n and 0 <= c < n:
                rows[k, m] = r
                cols[k, m] = c
    return rows, cols


@njit_cached()
def _lip_path(h, rows, cols, du, travel, depth, pen_m, l_curl):
    """Lip elevation per station: line fitted to the width-averaged surface minus depth x profile.

    The profile ramps in over ``pen_m`` and, with curl, out over the last ``l_curl``. Returns
    (zb (n_st,), ok) with ok False when no sample lies on the world."""
    n_st = rows.shape[0]
    sw = su = sz = suu = suz = 0.0
    for k in range(n_st):
        tot = 0.0
        cnt = 0
        for m in range(rows.shape[1]):
            if rows[k, m] >= 0:
                tot += h[rows[k, m], cols[k, m]]
                cnt += 1
        if cnt > 0:
            u = k * du
            z = tot / cnt
            sw += 1.0
            su += u
            sz += z
            suu += u * u
            suz += u * z
    zb = np.zeros(n_st)
    if sw == 0.0:
        return zb, False
    den = sw * suu - su * su
    slope = (sw * suz - su * sz) / den if sw > 1.0 and den > 1e-12 else 0.0
    za = (sz - slope * su) / sw
    for k in range(n_st):
        u = k * du
        prof = min(1.0, u / pen_m)
        if l_curl > 0.0:
            prof *= min(1.0, (travel - u) / l_curl)
        zb[k] = za + slope * u - depth * prof
    return zb, True


@njit_cached()
def _cross_section(h, s, kres, rows, cols, k, z):
    """Cut depth summed over the lateral samples of station k for lip elevation z: (plain [m],
    weighted by each sample's cutting resistance ``kres`` (n_st, n_lat) [m kPa])."""
    a = 0.0
    aw = 0.0
    for m in range(rows.shape[1]):
        r = rows[k, m]
        if r < 0:
            continue
        c = cols[k, m]
        d = h[r, c] - max(z, s[r, c])
        if d > 0.0:
            a += d
            aw += d * kres[k, m]
    return a, aw


@njit_cached()
def _station_forces(h, s, kres, rows, cols, zb, du, dv, sf, breakout_kn, overshoot, rho_g_kn, capacity):
    """Force at each station (cutting + load weight); lifts zb in place where it would exceed breakout.

    The cut cross-section is taken on the pre-scoop surface; the load is the swept volume so
    far, capped at the capacity. Where the demand exceeds the limit the lip lifts until cutting
    plus load equals it, and the recorded force is limit + ``overshoot`` x (demand - limit).
    Returns (force_kn (n_st,), last cutting force kN, max lift m, engaged length m)."""
    n_st, n_lat = rows.shape
    load = 0.0
    force = np.zeros(n_st)
    max_lift = 0.0
    f_cut = 0.0
    engaged = 0
    for k in range(n_st):
        a, aw = _cross_section(h, s, kres, rows, cols, k, zb[k])
        w_kn = rho_g_kn * min(load, capacity)
        f_cut = aw * dv * sf
        demand = f_cut + w_kn
        if demand > breakout_kn:
            allow = breakout_kn - w_kn
            lo = 0.0
            hi = 0.0
            for m in range(n_lat):
                if rows[k, m] >= 0:
                    hi = max(hi, h[rows[k, m], cols[k, m]] - zb[k])
            for _ in range(20):  # bisection on the lift
                mid = 0.5 * (lo + hi)
                _, aw2 = _cross_section(h, s, kres, rows, cols, k, zb[k] + mid)
                if aw2 * dv * sf > allow:
                    lo = mid
                else:
                    hi = mid
            zb[k] += hi
            max_lift = max(max_lift, hi)
            a, aw = _cross_section(h, s, kres, rows, cols, k, zb[k])
            f_cut = aw * dv * sf
            force[k] = breakout_kn + overshoot * (demand - breakout_kn)
        else:
            force[k] = demand
        if a > 0.0:
            engaged += 1
        load += a * dv * du
    return force, f_cut, max_lift, engaged * du


@njit_cached()
def _remove(h, s, loos, labels, rows, cols, zb, du, travel, spill_len, swell):
    """Lower every swept cell to the lowest lip elevation that passed it (not below support).

    Labels footprint (bit 1) and lip-zone (bit 2) cells and marks them loosened. Returns
    (removed height sum m, the same in loose measure m, footprint box fr0, fr1, fc0, fc1, lowest
    footprint height m): undisturbed ground swells by ``swell`` as it breaks up, loosened ground
    has already swollen by its loosened fraction of that."""
    n = h.shape[0]
    removed = 0.0
    removed_loose = 0.0
    fr0, fr1, fc0, fc1 = n, -1, n, -1
    for k in range(rows.shape[0]):
        lip = k * du >= travel - spill_len
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r < 0:
                continue
            c = cols[k, m]
            t = max(zb[k], s[r, c])
            if h[r, c] > t:
                removed += h[r, c] - t
                removed_loose += (h[r, c] - t) * (1.0 + (swell - 1.0) * (1.0 - loos[r, c]))
                h[r, c] = t
            labels[r, c] |= FOOTPRINT
            if lip:
                labels[r, c] |= LIP
            loos[r, c] = 1.0
            fr0, fr1, fc0, fc1 = min(fr0, r), max(fr1, r + 1), min(fc0, c), max(fc1, c + 1)
    hmin = np.inf
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & FOOTPRINT:
                hmin = min(hmin, h[r, c])
    return removed, removed_loose, fr0, fr1, fc0, fc1, hmin


@njit_cached()
def _label_crop(labels, ex, ey, ch, sh, cell, u0, u1, v0, v1):
    """Set bit 4 on cells whose centre lies in the crop rectangle [u0, u1] x [v0, v1]; returns its box."""
    n = labels.shape[0]
    # cells whose centres can lie in the rotated rectangle: its corners' bounding box, one cell wider
    xs = (u0 * ch - v0 * sh, u0 * ch - v1 * sh, u1 * ch - v0 * sh, u1 * ch - v1 * sh)
    ys = (u0 * sh + v0 * ch, u0 * sh + v1 * ch, u1 * sh + v0 * ch, u1 * sh + v1 * ch)
    r0 = max(0, int(math.floor((ey + min(ys)) / cell)) - 1)
    r1 = min(n, int(math.ceil((ey + max(ys)) / cell)) + 1)
    c0 = max(0, int(math.floor((ex + min(xs)) / cell)) - 1)
    c1 = min(n, int(math.ceil((ex + max(xs)) / cell)) + 1)
    lr0, lr1, lc0, lc1 = n, -1, n, -1
    for r in range(r0, r1):
        y = (r + 0.5) * cell - ey
        for c in range(c0, c1):
            x = (c + 0.5) * cell - ex
            u = x * ch + y * sh
            v = -x * sh + y * ch
            if u0 <= u <= u1 and v0 <= v <= v1:
                labels[r, c] |= CROP
                lr0, lr1, lc0, lc1 = min(lr0, r), max(lr1, r + 1), min(lc0, c), max(lc1, c + 1)
    return lr0, lr1, lc0, lc1


@njit_cached()
def _fail_kernel(h, s, loos, labels, r0, r1, c0, c1, coh, hf_per_kpa, loose_coh_drop, tan_beta, tan_phi, cell, path_cells,
                 capture_frac, need_touch, hmin_ref, fr0, fr1, fc0, fc1):
    """Localized failure in the region [r0, r1) x [c0, c1) (Jacobi: all cells judged on the same surface).

    A cell fails if along its steepest-descent path (8-neighbour, at most ``path_cells``
    steps; with ``need_touch`` only after the path entered the footprint) some toe lies more
    than the cell's failure height below it and below the Rankine plane rising from the toe
    at ``tan_beta``; the wedge comes to rest on the repose plane (``tan_phi``) from the most
    critical such toe (not below its support) and its material goes to that toe. Cells are
    pre-screened against ``hmin_ref`` (the lowest footprint cell): toes lie no lower. Returns
    (moved_m, captured_m, q_fp_m, q_crop_m, box of changed cells); volumes as height sums."""
    n = h.shape[0]
    nreg = max(0, (r1 - r0) * (c1 - c0))
    src = np.empty(nreg, np.int64)
    toe = np.empty(nreg, np.int64)
    amt = np.empty(nreg)
    count = 0
    diag = cell * math.sqrt(2.0)
    for r in range(r0, r1):
        for c in range(c0, c1):
            hc = h[r, c]
            if hc <= s[r, c]:
                continue
            hf = (coh[r, c] * hf_per_kpa) * (1.0 - loose_coh_drop * loos[r, c])
            relief = hc - hmin_ref
            if relief <= hf:
                continue
            if need_touch:
                dr = max(0, fr0 - r, r - (fr1 - 1))
                dc = max(0, fc0 - c, c - (fc1 - 1))
                if math.sqrt(dr * dr + dc * dc) * cell * tan_beta >= relief:
                    continue
            pr, pc = r, c
            dist = 0.0
            touched = (not need_touch) or (labels[r, c] & 1) != 0
            best = np.inf
            rest = np.inf
            bt = -1
            for _ in range(path_cells):
                hp = h[pr, pc]
                best_sl = 0.0
                qr, qc, qd = -1, -1, 0.0
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        if dy == 0 and dx == 0:
                            continue
                        yr, xc = pr + dy, pc + dx
                        if yr < 0 or yr >= n or xc < 0 or xc >= n:
                            continue
                        dd = diag if (dy != 0 and dx != 0) else cell
                        sl = (hp - h[yr, xc]) / dd
                        if sl > best_sl:
                            best_sl, qr, qc, qd = sl, yr, xc, dd
                if qr < 0:
                    break
                pr, pc = qr, qc
                dist += qd
                if labels[pr, pc] & 1:
                    touched = True
                drop = hc - h[pr, pc]
                if touched and drop > hf and drop > dist * tan_beta:
                    # most critical toe: largest height above its Rankine plane
                    cand = h[pr, pc] + dist * tan_beta
                    if cand < best:
                        best = cand
                        bt = pr * n + pc
                        rest = h[pr, pc] + dist * tan_phi
                if dist * tan_beta >= relief:
                    break
            if bt >= 0:
                new = max(s[r, c], rest)
                if new < hc:
                    src[count] = r * n + c
                    toe[count] = bt
                    amt[count] = hc - new
                    count += 1
    moved = captured = q_fp = q_crop = 0.0
    br0, br1, bc0, bc1 = n, -1, n, -1
    for i in range(count):
        sr, sc = src[i] // n, src[i] % n
        tr, tc = toe[i] // n, toe[i] % n
        a = amt[i]
        h[sr, sc] = max(h[sr, sc] - a, s[sr, sc])  # the clamp binds only by round-off
        loos[sr, sc] = 1.0
        moved += a
        if labels[tr, tc] & FOOTPRINT:
            cap = capture_frac * a
            captured += cap
            h[tr, tc] += a - cap
        else:
            h[tr, tc] += a
        loos[tr, tc] = 1.0
        q_fp += a * ((labels[tr, tc] & 1) - (labels[sr, sc] & 1))
        q_crop += a * (((labels[tr, tc] >> 2) & 1) - ((labels[sr, sc] >> 2) & 1))
        br0, br1 = min(br0, sr, tr), max(br1, sr + 1, tr + 1)
        bc0, bc1 = min(bc0, sc, tc), max(bc1, sc + 1, tc + 1)
    return moved, captured, q_fp, q_crop, br0, br1, bc0, bc1


@njit_cached()
def _spill_kernel(h, loos, labels, fr0, fr1, fc0, fc1, spill_m):
    """Spread ``spill_m`` (volume / cell area) evenly over the lip cells (else all footprint cells)."""
    for bit in (2, 1):
        cnt = 0
        for r in range(fr0, fr1):
            for c in range(fc0, fc1):
                if labels[r, c] & bit:
                    cnt += 1
        if cnt > 0:
            dz = spill_m / cnt
            for r in range(fr0, fr1):
                for c in range(fc0, fc1):
                    if labels[r, c] & bit:
                        h[r, c] += dz
                        loos[r, c] = 1.0
            return True
    return False


@njit_cached()
def _pocket_kernel(h, s, loos, pocket, pid, labels, rows, cols, reach_cells, capture_frac, dry):
    """Run-out of the loose pockets the sweep cuts into (``dry``: only measure it).

    Every pocket (8-connected label) with material under a swept sample runs: each of its cells
    within ``reach_cells`` (Chebyshev) of a swept sample loses its pocket material (not below the
    support), which flows into the trench, spread evenly over the swept cells; ``capture_frac`` of
    it falls into the bucket. Returns (moved m, captured m, net flux into the footprint m, net flux
    into the crop m, box of changed cells); volumes as height sums."""
    n = h.shape[0]
    r0, r1, c0, c1 = n, -1, n, -1
    ids = np.zeros(0, np.int32)
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r < 0:
                continue
            c = cols[k, m]
            r0, r1, c0, c1 = min(r0, r), max(r1, r + 1), min(c0, c), max(c1, c + 1)
            if pocket[r, c] > 0.0 and pid[r, c] > 0:
                found = False
                for i in range(ids.size):
                    if ids[i] == pid[r, c]:
                        found = True
                if not found:
                    ids = np.append(ids, pid[r, c])
    if ids.size == 0 or r1 <= r0:
        return 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0
    fr0, fr1, fc0, fc1 = r0, r1, c0, c1
    # the swept samples' cells, dilated by the reach: which cells are near enough to run
    near = np.zeros((fr1 - fr0 + 2 * reach_cells, fc1 - fc0 + 2 * reach_cells), np.bool_)
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            r = rows[k, m]
            if r >= 0:
                c = cols[k, m]
                near[r - fr0:r - fr0 + 2 * reach_cells + 1, c - fc0:c - fc0 + 2 * reach_cells + 1] = True
    moved = out_fp = out_crop = 0.0
    br0, br1, bc0, bc1 = n, -1, n, -1
    for i in range(near.shape[0]):
        r = fr0 - reach_cells + i
        if r < 0 or r >= n:
            continue
        for j in range(near.shape[1]):
            c = fc0 - reach_cells + j
            if c < 0 or c >= n or not near[i, j] or pocket[r, c] <= 0.0:
                continue
            hit = False
            for t in range(ids.size):
                if pid[r, c] == ids[t]:
                    hit = True
            if not hit:
                continue
            a = min(pocket[r, c], h[r, c] - s[r, c])
            if a <= 0.0:
                continue
            moved += a
            if (labels[r, c] & 1) == 0:
                out_fp += a
            if (labels[r, c] & 4) == 0:
                out_crop += a
            if not dry:
                h[r, c] -= a
                pocket[r, c] = 0.0
                loos[r, c] = 1.0
                br0, br1, bc0, bc1 = min(br0, r), max(br1, r + 1), min(bc0, c), max(bc1, c + 1)
    captured = capture_frac * moved
    cnt = 0
    cnt_crop = 0
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & 1:
                cnt += 1
                if labels[r, c] & 4:
                    cnt_crop += 1
    # net flux into the crop: what lands on swept cells inside it minus what left crop cells
    q_crop = moved * cnt_crop / max(cnt, 1) - (moved - out_crop)
    if dry or moved == 0.0:
        return moved, captured, out_fp, q_crop, 0, 0, 0, 0
    dz = (moved - captured) / cnt
    for r in range(fr0, fr1):
        for c in range(fc0, fc1):
            if labels[r, c] & 1:
                h[r, c] += dz
                loos[r, c] = 1.0
    return moved, captured, out_fp, q_crop, min(br0, fr0), max(br1, fr1), min(bc0, fc0), max(bc1, fc1)


@njit_cached()
def _resistance_kernel(kmap, loos, rows, cols, log_keep):
    """``_sample_resistance``: exp(L log_keep) by its Taylor series (|L log_keep| <= 2.3 for drops up to
    0.9; 24 terms leave < 1e-16 relative), multiplies and divides only, so every CPU gives the same bits.
    Firm cells (L = 0: factor exactly 1) and fully loose ones (L = 1: one shared factor) skip the
    series; the rest run it term by term across all samples at once, which the compiler vectorises
    (element-wise IEEE operations give the same bits at any vector width)."""
    n = rows.size
    out = np.zeros(n)
    idx = np.empty(n, np.int64)
    x = np.empty(n)
    full = 1.0
    term = 1.0
    for j in range(1, 25):
        term = term * log_keep / j
        full += term
    count = 0
    for i in range(n):
        r = rows.flat[i]
        if r < 0:
            continue
        c = cols.flat[i]
        lv = loos[r, c]
        if lv == 0.0:
            out[i] = kmap[r, c]
        elif lv == 1.0:
            out[i] = kmap[r, c] * full
        else:
            idx[count] = i
            x[count] = lv * log_keep
            count += 1
    term_v = np.ones(count)
    total = np.ones(count)
    xs = x[:count]
    for j in range(1, 25):
        for k in range(count):
            term_v[k] = term_v[k] * xs[k] / j
            total[k] += term_v[k]
    for k in range(count):
        i = idx[k]
        out[i] = kmap[rows.flat[i], cols.flat[i]] * total[k]
    return out.reshape(rows.shape)


@njit_cached(inline="always")
def _pairwise_leaf(a, i0, n):
    """numpy's pairwise sum of a[i0:i0 + n] for n <= 128: eight partial sums, then the rest in order."""
    if n < 8:
        res = -0.0
        for i in range(i0, i0 + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[i0], a[i0 + 1], a[i0 + 2], a[i0 + 3]
    r4, r5, r6, r7 = a[i0 + 4], a[i0 + 5], a[i0 + 6], a[i0 + 7]
    i = 8
    while i < n - n % 8:
        j = i0 + i
        r0, r1, r2, r3 = r0 + a[j], r1 + a[j + 1], r2 + a[j + 2], r3 + a[j + 3]
        r4, r5, r6, r7 = r4 + a[j + 4], r5 + a[j + 5], r6 + a[j + 6], r7 + a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i0 + i]
        i += 1
    return res


@njit_cached()
def _pairwise_sum(a, n):
    """Sum of a[:n] in numpy's pairwise order (halves cut to multiples of 8 down to blocks of 128), so
    a mean computed here has the bits ``np.mean`` gives. Iterative: numba's cache cannot hold a
    self-recursive function (loading one crashed the process)."""
    start = np.empty(128, np.int64)
    size = np.empty(128, np.int64)
    done = np.zeros(128, np.bool_)
    part = np.empty(128)
    top, parts = 0, 0
    start[0], size[0] = 0, n
    while top >= 0:
        i0, m = start[top], size[top]
        if m <= 128:
            part[parts] = _pairwise_leaf(a, i0, m)
            parts += 1
            top -= 1
        elif done[top]:
            part[parts - 2] = part[parts - 2] + part[parts - 1]  # left half + right half
            parts -= 1
            top -= 1
        else:
            done[top] = True
            m2 = m // 2
            m2 -= m2 % 8
            start[top + 1], size[top + 1], done[top + 1] = i0 + m2, m - m2, False  # right: evaluated second
            start[top + 2], size[top + 2], done[top + 2] = i0, m2, False
            top += 2
    return part[0]


@njit_cached()
def _gather_mean(field, rows, cols):
    """(count, mean) of ``field`` at the sweep samples on the world (rows >= 0), in sample order."""
    buf = np.empty(rows.size)
    count = 0
    for k in range(rows.shape[0]):
        for m in range(rows.shape[1]):
            if rows[k, m] >= 0:
                buf[count] = field[rows[k, m], cols[k, m]]
                count += 1
    if count == 0:
        return 0, 0.0
    return count, _pairwise_sum(buf, count) / count


@njit_cached()
def _any_nonzero(a):
    """``a.any()`` for a 2-D float array, stopping at the first non-zero cell."""
    for r in range(a.shape[0]):
        for c in range(a.shape[1]):
            if a[r, c] != 0.0:
                return True
    return False
