"""Where the time of a paper run goes: wall time of one (group, seed) task by stage and by kind of work.

Runs the tables of each ``pbbench.runner.JOB_GROUPS`` group for seed 0 at paper scale, on the paper
panels, with every training stage shortened to its first epoch (``--epoch-scale``, default 1/35:
one epoch of each stage), then the group's full evaluation. Time is attributed exclusively: a
wrapped function's time goes to its kind of work minus the time of wrapped functions it calls.
Each training stage's time is scaled by (paper epochs / profiled epochs) of its config to give the
paper-scale estimate (evaluation, caches and data loading run in full and are not scaled).

Kinds of work:
  forward     module forward passes and the loss (incl. their Python dispatch), the default in a stage
  backward    torch.autograd.backward
  optimiser   gradient clip and AdamW steps
  batch       batch building: row gathers from the in-memory tensors, cache rows, batch orders,
              Event/Obs tuples, numpy -> torch
  write       belief writes (``WorldModel.write``/``write_events``) outside the world-grid scatter:
              the learned history encoders, FIFO pushes
  grid-w      world-grid scatter writes (``world_grid.register``, ``tile_pool``)
  grid-r      world-grid reads (``read_cells``, ``resample``, ``gather``, tile scores and TopK)
  load        store reads (``TransitionView.batch``)
  head        decision-head training and calibration (evaluation stage)
  other       inside the stage but in none of these: the training loops' own Python

    PBBENCH_RUNS=/tmp/runs python scripts/profile_train.py --groups ablation,tiles,revisit --out profile.md

The paper panels are generated under ``$PBBENCH_RUNS/data/paper`` when missing; checkpoints and
results go to a fresh temporary root, so nothing cached is reused.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import time
from pathlib import Path

KINDS = ("forward", "backward", "optimiser", "batch", "write", "grid-w", "grid-r", "load", "head", "other")


class Attribution:
    """Exclusive wall time per (stage, kind), measured and scaled to the paper's epochs."""

    def __init__(self) -> None:
        self.measured: dict[tuple[str, str], float] = {}
        self.scaled: dict[tuple[str, str], float] = {}
        self.stack: list[tuple[str, str, float]] = [("setup", "other", 1.0)]
        self.last = time.perf_counter()

    def _flush(self) -> None:
        now = time.perf_counter()
        stage, kind, factor = self.stack[-1]
        dt, self.last = now - self.last, now
        self.measured[(stage, kind)] = self.measured.get((stage, kind), 0.0) + dt
        self.scaled[(stage, kind)] = self.scaled.get((stage, kind), 0.0) + dt * factor

    def wrap(self, fn, stage: str | None = None, kind: str | None = None, factor=None):
        """``fn`` timed as ``kind`` (default: the caller's; a new ``stage`` starts at its default kind).
        factor(args) -> paper epochs / profiled epochs of a training stage."""

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self._flush()
            s, k, f = self.stack[-1]
            if stage is not None:
                s, k, f = stage, STAGE_KIND.get(stage, "other"), (factor(args) if factor else 1.0)
            self.stack.append((s, kind or k, f))
            try:
                return fn(*args, **kwargs)
            finally:
                self._flush()
                self.stack.pop()

        timed.__wrapped_original__ = fn
        return timed


STAGE_KIND = {"local": "forward", "residual": "forward", "rollout": "forward", "arms": "forward",
              "eval": "forward", "cache": "forward", "inputs": "forward"}


def _epoch_factor(stage: str, cfg_pos: int):
    def factor(args) -> float:
        cfg = args[cfg_pos]
        return getattr(cfg, f"{stage}_epochs") / max(cfg.epochs(stage), 1)
    return factor


def _loop_factor(args) -> float:  # train_history(name, prior, data, cfg): stages two and three together
    cfg = args[3]
    return (cfg.residual_epochs + cfg.rollout_epochs) / max(cfg.epochs("residual") + cfg.epochs("rollout"), 1)


def _replace_everywhere(orig, new) -> None:
    """Point every pbbench/baselines module attribute that is ``orig`` at ``new``."""
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(("pbbench", "baselines", "pbdata")):
            continue
        for attr, value in list(vars(mod).items()):
            if value is orig:
                setattr(mod, attr, new)


def install(prof: Attribution) -> None:
    """Wrap the functions whose time the table attributes."""
    import torch

    import baselines.convgru  # noqa: F401  (imported so their names are patched too)
    import baselines.transformer  # noqa: F401
    from pbbench import data as pbdata_torch
    from pbbench.models import types, world_grid
    from pbbench.models.world_model import WorldModel
    from pbbench.protocols import ablation as p_ablation
    from pbbench.protocols import decision, onestep, persistence, rollout
    from pbbench.train import data as tdata
    from pbbench.train import stages
    from pbdata.dataset import TransitionView

    def fn(obj, attr, **kw):
        orig = getattr(obj, attr)
        new = prof.wrap(orig, **kw)
        _replace_everywhere(orig, new)
        setattr(obj, attr, new)

    def method(cls, attr, **kw):
        raw = cls.__dict__[attr]
        if isinstance(raw, classmethod):
            setattr(cls, attr, classmethod(prof.wrap(raw.__func__, **kw)))
        else:
            setattr(cls, attr, prof.wrap(raw, **kw))

    # stages
    fn(stages, "local_step", stage="local", factor=_epoch_factor("local", 3))
    fn(stages, "residual_step", stage="residual", factor=_epoch_factor("residual", 3))
    fn(stages, "rollout_step", stage="rollout", factor=_epoch_factor("rollout", 3))
    fn(stages, "train_local", stage="local-loop", factor=_epoch_factor("local", 1))
    fn(stages, "train_history", stage="history-loop", factor=_loop_factor)
    method(stages.FrozenCache, "__init__", stage="cache")
    fn(p_ablation, "train_arm", stage="arms", factor=_epoch_factor("local", 2))
    fn(p_ablation, "ablation_inputs", stage="inputs")
    fn(p_ablation, "score", stage="eval")
    for mod, names in ((onestep, ("evaluate", "tiles_touched")), (rollout, ("joint_rollout",)),
                       (decision, ("regret", "regret_variants")), (persistence, ("replay_equivalence",))):
        for n in names:
            fn(mod, n, stage="eval")
    method(tdata.TensorData, "from_view", stage="data")
    method(tdata.TensorData, "outcome_stats", stage="data")  # once per training, not per epoch
    from pbbench.train import config as tconfig
    fn(tconfig, "seeded_model", stage="setup")
    # kinds
    fn(torch.autograd, "backward", kind="backward")
    fn(torch.nn.utils, "clip_grad_norm_", kind="optimiser")
    method(torch.optim.Adam, "step", kind="optimiser")  # AdamW inherits it
    for n in ("train_decision_head", "calibrate"):
        fn(decision, n, kind="head")
    for n in ("register", "tile_pool"):
        fn(world_grid, n, kind="grid-w")
    for n in ("read_cells", "resample", "gather", "tile_scores", "topk_tiles"):
        fn(world_grid, n, kind="grid-r")
    for n in ("write", "write_events"):
        method(WorldModel, n, kind="write")
    method(tdata.TensorData, "rows", kind="batch")
    method(stages.FrozenCache, "local_rows", kind="batch")
    method(stages.FrozenCache, "read_rows", kind="batch")
    for obj, n in ((tdata, "group_batches"), (tdata, "record_batches"), (types, "events_from_batch"),
                   (types, "obs_from_batch"), (stages, "_last_event"), (pbdata_torch, "to_torch")):
        fn(obj, n, kind="batch")
    method(TransitionView, "batch", kind="load")


def profile_group(prof: Attribution, group: str, runs: Path, epoch_scale: float, scale: str = "paper") -> float:
    """Run ``group``'s tables for seed 0, attributed by ``prof`` (installed); returns the wall time."""
    from pbbench.context import RunContext
    from pbbench.runner import JOB_GROUPS
    from pbbench.tables import TABLES

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (runs / "data").mkdir(parents=True, exist_ok=True)
        (root / "data").symlink_to(runs / "data")
        ctx = RunContext(scale=scale, seeds=(0,), progress=False, root=root, epoch_scale=epoch_scale)
        for panel in JOB_GROUPS[group][1]:
            ctx.store(panel)  # generated beforehand when missing: not part of the task's time
        prof.measured.clear()
        prof.scaled.clear()
        prof.last = time.perf_counter()
        t0 = time.perf_counter()
        for name in JOB_GROUPS[group][0]:
            TABLES[name](ctx)
        prof._flush()
        return time.perf_counter() - t0


STAGES = ("data", "local-loop", "local", "cache", "inputs", "arms", "history-loop", "residual", "rollout", "eval",
          "setup")


def table(results: dict[str, tuple[dict, dict, float]]) -> str:
    """Markdown table: per group and stage the paper-scale estimate, its share and its split by kind."""
    head = "| group / stage | measured s | paper est. s | % of group | " + " | ".join(KINDS) + " |"
    lines = [head, "|" + "---|" * (4 + len(KINDS))]
    for group, (measured, scaled, _) in results.items():
        total = sum(scaled.values())
        lines.append(f"| **{group}** | {sum(measured.values()):.0f} | {total:.0f} | 100 | "
                     + " | ".join(f"{100 * sum(v for (s, k), v in scaled.items() if k == kind) / total:.0f}"
                                  for kind in KINDS) + " |")
        for stage in STAGES:
            row = {k: v for (s, k), v in scaled.items() if s == stage}
            est = sum(row.values())
            if est < 0.005 * total:
                continue
            meas = sum(v for (s, _), v in measured.items() if s == stage)
            lines.append(f"| {group} / {stage} | {meas:.1f} | {est:.0f} | {100 * est / total:.1f} | "
                         + " | ".join(f"{100 * row.get(k, 0.0) / est:.0f}" for k in KINDS) + " |")
    return "\n".join(lines)


def main() -> None:
    import os

    from pbbench import leaderboard as lb

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--groups", default="ablation,tiles,revisit")
    ap.add_argument("--epoch-scale", type=float, default=1 / 35, help="epochs of every stage x this (>= 1 each)")
    ap.add_argument("--scale", default="paper", help="smoke: a quick check of this script")
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table (and a .json beside it)")
    args = ap.parse_args()
    runs = Path(os.environ.get("PBBENCH_RUNS") or lb.RUNS)
    prof = Attribution()
    install(prof)
    results = {}
    for group in args.groups.split(","):
        wall = profile_group(prof, group, runs, args.epoch_scale, args.scale)
        results[group] = (dict(prof.measured), dict(prof.scaled), wall)
        print(f"{group}: {wall:.0f} s measured", flush=True)
    text = table(results)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(
            {g: {"wall_s": w, "measured_s": {f"{s}|{k}": v for (s, k), v in m.items()},
                 "paper_estimate_s": {f"{s}|{k}": v for (s, k), v in sc.items()}}
             for g, (m, sc, w) in results.items()}, indent=1))


if __name__ == "__main__":
    main()
