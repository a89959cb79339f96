"""Warp kernels of the per-step measurements (imported only by sim.py, after warp is set up).

They keep measurement on the simulation device: the per-step collider force is reduced into
a preallocated (steps, 3) history per scene, and box membership is evaluated in the bucket
frame over one scene's particles, so a step copies nothing to the host except where the
controller needs a reading.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def accumulate_collider_force(
    impulses: wp.array(dtype=wp.vec3),
    collider_ids: wp.array(dtype=wp.int32),
    collider: wp.int32,
    inv_dt: float,
    slot: wp.int32,
    out: wp.array(dtype=wp.vec3),
):
    """out[slot] += sum of the impulses of ``collider`` / dt: force of the material on it [N]."""
    i = wp.tid()
    if collider_ids[i] == collider:
        wp.atomic_add(out, slot, impulses[i] * inv_dt)


@wp.kernel
def accumulate_collider_force_in_tile(
    impulses: wp.array(dtype=wp.vec3),
    positions: wp.array(dtype=wp.vec3),
    collider_ids: wp.array(dtype=wp.int32),
    collider: wp.int32,
    lo: wp.vec2,
    hi: wp.vec2,
    inv_dt: float,
    slot: wp.int32,
    out: wp.array(dtype=wp.vec3),
):
    """As accumulate_collider_force, counting only the collider nodes whose (x, y) lies in the
    tile [lo, hi): one scene's share of a collider that several scenes touch (the floor)."""
    i = wp.tid()
    if collider_ids[i] == collider:
        p = positions[i]
        if p[0] >= lo[0] and p[0] < hi[0] and p[1] >= lo[1] and p[1] < hi[1]:
            wp.atomic_add(out, slot, impulses[i] * inv_dt)


@wp.kernel
def box_mass(
    q: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    live: wp.array(dtype=wp.int32),
    world_to_box: wp.transform,
    lo: wp.vec3,
    hi: wp.vec3,
    inside: wp.array(dtype=wp.int32),
    total: wp.array(dtype=float),
):
    """inside[i] = 1 for live particles in the box (box frame limits lo..hi); total[0] += their mass."""
    i = wp.tid()
    inside[i] = 0
    if live[i] == 0:
        return
    p = wp.transform_point(world_to_box, q[i])
    if p[0] >= lo[0] and p[0] <= hi[0] and p[1] >= lo[1] and p[1] <= hi[1] and p[2] >= lo[2] and p[2] <= hi[2]:
        inside[i] = 1
        wp.atomic_add(total, 0, mass[i])


@wp.kernel
def mark_in_box(
    q: wp.array(dtype=wp.vec3),
    world_to_box: wp.transform,
    lo: wp.vec3,
    hi: wp.vec3,
    marked: wp.array(dtype=wp.int32),
):
    """marked[i] = 1 once a particle has been inside the box (sticky)."""
    i = wp.tid()
    p = wp.transform_point(world_to_box, q[i])
    if p[0] >= lo[0] and p[0] <= hi[0] and p[1] >= lo[1] and p[1] <= hi[1] and p[2] >= lo[2] and p[2] <= hi[2]:
        marked[i] = 1
