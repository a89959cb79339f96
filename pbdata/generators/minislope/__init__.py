"""MiniSlope: reduced-order 2.5D excavation simulator (paper Sec. 5.1, SPEC §5).

Typical use::

    cfg = MiniSlopeConfig()
    rng = np.random.default_rng(seed)
    world = make_world(cfg, rng)                      # settled pile, hidden material and fields
    action = sample_action(world, cfg, rng)
    pre = world.copy()                                # scoop mutates in place
    result = scoop(world, action, cfg, rng)           # result.outcome = [V m3, F kN, q m3, R m3]
    window = scan_window_ahead(action.entry_x_m, action.entry_y_m, action.heading_rad, cfg.sensing)
    crop, valid = crop_observation(pre.height_m, window, action.entry_x_m, action.entry_y_m,
                                   action.heading_rad, cfg.sensing)

The relaxation rule alone (``relax.relax``, ``relax.relax_batch``, the numpy reference) is in the
``relax`` submodule, its torch twin in ``relax_torch``.
"""

from pbdata.generators.minislope.config import (
    BucketConfig,
    FailureConfig,
    MaterialConfig,
    MeasureConfig,
    MiniSlopeConfig,
    RelaxConfig,
    SensingConfig,
    WorldConfig,
)
from pbdata.generators.minislope.physics import (
    Action,
    ScoopLedger,
    ScoopResult,
    bucket_capacity_m3,
    sample_action,
    scoop,
    settle,
)
from pbdata.generators.minislope.relax import QUANTUM_M, RelaxStats
from pbdata.generators.minislope.sensing import (
    ScanWindow,
    action_to_world,
    crop_observation,
    crop_points,
    crop_support_mask,
    crop_to_world_cells,
    scan_window_ahead,
    world_to_action,
    world_to_crop_index,
)
from pbdata.generators.minislope.world import (
    Geometry,
    Material,
    World,
    hidden_params,
    make_world,
    render_geometry,
    sample_geometry,
    sample_material,
    smooth_field,
)

__all__ = [
    "QUANTUM_M",
    "Action",
    "BucketConfig",
    "FailureConfig",
    "Geometry",
    "Material",
    "MaterialConfig",
    "MeasureConfig",
    "MiniSlopeConfig",
    "RelaxConfig",
    "RelaxStats",
    "ScanWindow",
    "ScoopLedger",
    "ScoopResult",
    "SensingConfig",
    "World",
    "WorldConfig",
    "action_to_world",
    "bucket_capacity_m3",
    "crop_observation",
    "crop_points",
    "crop_support_mask",
    "crop_to_world_cells",
    "hidden_params",
    "make_world",
    "render_geometry",
    "sample_action",
    "sample_geometry",
    "sample_material",
    "scan_window_ahead",
    "scoop",
    "settle",
    "smooth_field",
    "world_to_action",
    "world_to_crop_index",
]
