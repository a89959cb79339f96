"""Training throughput of the four world models (``pbbench perf train``).

``measure_train_speed`` times the real update functions of ``pbbench.train.stages`` on random
batches with TransitionView's shapes: stage one (local prior, batch 64), stage two (frozen,
cached prior; PileBelief's cached parameter-free reads; dense/sparse alternating) and stage
three (rollout exposure), and converts the rates into the wall time of the paper's schedule
on the ablation panel (1280 training transitions): 35 local epochs, then 50 + 18 epochs per
history model.

Each update's floating-point work is counted once by ``torch.utils.flop_counter.FlopCounterMode``
(convolutions, matmuls and bmm of the forward and backward pass, 2 FLOP per multiply-add;
elementwise ops, reductions and the optimiser are not counted), so samples/s converts into
achieved GFLOP/s. The ceiling it is compared against is measured in the same run
(``conv_ceiling``): the local prior's four 3x3 convolutions at the same shapes, forward and
backward in a tight loop with nothing else, beside a square fp32 matmul (the arithmetic the
core can do at all).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from pbbench.features import A, L
from pbbench.models import HISTORY_MODELS, MODELS
from pbbench.models.layers import channels_last
from pbbench.models.synthetic import random_batch
from pbbench.train.config import TrainConfig, seeded_model
from pbbench.train.data import TensorData
from pbbench.train.stages import FrozenCache, adamw, local_step, residual_step, rollout_step
from pbdata import torch as pbdata_torch

PAPER_TRAIN_RECORDS = 1280
"""Training transitions of the information-ablation panel (App. B)."""
PAPER_LIMIT_S = 900.0
"""Target wall time of a paper-scale training of all four models on a 2-core CPU [s]."""


def _rate(step: Callable[[], None], samples: int, seconds: float, device: str) -> tuple[float, float]:
    """Samples per wall second and per CPU second of this process for ``step`` (2 warm-up
    calls, then at least 3 timed calls). On a busy shared machine the CPU-time rate is the
    one an idle machine would give a single-threaded run."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(2):
        step()
    sync()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < 3 or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    sync()
    return samples * n / (time.perf_counter() - t0), samples * n / max(time.process_time() - c0, 1e-9)


def step_flops(step: Callable[[], object]) -> float:
    """Floating-point operations of one call of ``step`` (``FlopCounterMode``: convolutions, matmuls,
    bmm, forward and backward; the call runs for real, so an update step updates)."""
    with FlopCounterMode(display=False) as counter:
        step()
    return float(counter.get_total_flops())


def conv_ceiling(device: str, seconds: float, batch_size: int = 64, width: int = 24,
                 matmul_size: int = 512) -> dict[str, float]:
    """GFLOP/s this device reaches on the training's arithmetic with nothing else in the loop.

    ``conv``: the local prior's convolutions (5 -> width -> width -> width -> 1, 3x3, padding 1,
    channels last) on (batch_size, 5, 33, 25), forward and backward (input without gradient, as
    in training), no activations, loss or optimiser; ``matmul``: (n, n) @ (n, n) fp32.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        convs = channels_last(nn.Sequential(*(nn.Conv2d(i, o, 3, padding=1) for i, o in
                                              ((5, width), (width, width), (width, width), (width, 1))))).to(device)
        x = torch.randn(batch_size, 5, A, L, device=device).contiguous(memory_format=torch.channels_last)
        a, b = (torch.randn(matmul_size, matmul_size, device=device) for _ in range(2))

    def conv_step() -> None:
        convs(x).sum().backward()

    # _rate with one "sample" a call: calls per wall second
    return {name: step_flops(step) * _rate(step, 1, seconds, device)[0] / 1e9
            for name, step in (("conv", conv_step), ("matmul", lambda: a @ b))}


def _put(out: dict, device: str, ceiling_gflop_per_s: float, name: str, stage: str, wall: float, cpu: float,
         flop_per_sample: float) -> None:
    """Write one stage's rates, FLOP per sample, achieved GFLOP/s and its share of the conv ceiling."""
    key = f"{device}/{name}/{stage}"
    out[f"{key}_samples_per_s"], out[f"{key}_samples_per_cpu_s"] = float(wall), float(cpu)
    out[f"{key}_mflop_per_sample"] = float(flop_per_sample) / 1e6
    out[f"{key}_gflop_per_s"] = float(flop_per_sample * wall) / 1e9
    out[f"{key}_of_conv_ceiling"] = out[f"{key}_gflop_per_s"] / ceiling_gflop_per_s


def _history_rates(model, data, cfg, seconds: float, device: str) -> tuple[np.ndarray, np.ndarray]:
    """(wall, cpu, FLOP per sample) of stage-two and stage-three updates of a history model on ``data``."""
    model.freeze_prior()
    model.train()
    cache = FrozenCache(model, data)
    idx = torch.arange(len(data), device=device)
    batch = data.rows(idx)
    opt = adamw(model.residual_parameters(), cfg.residual_lr, cfg)
    count = [0]

    def stage_two() -> None:
        mode = ("dense", "sparse")[count[0] % 2]  # alternating reads, as in training
        count[0] += 1
        model.set_read_mode(mode)
        residual_step(model, batch, opt, cfg, cache.local_rows(idx), cache.read_rows(idx, mode))

    def stage_three() -> None:
        model.set_read_mode("sparse")
        rollout_step(model, batch, opt, cfg, cache.local_rows(idx), cache.local_rows(idx, last=True),
                     cache.read_rows(idx, "sparse") if model.has_event_reads else None)

    return tuple(np.array([*_rate(step, len(data), seconds, device), step_flops(step) / len(data)])
                 for step in (stage_two, stage_three))


def measure_train_speed(models: Sequence[str] = tuple(MODELS), seconds: float = 2.0,
                        devices: Sequence[str] | None = None, batch_size: int = 32,
                        num_threads: int = 1, train_records: int = PAPER_TRAIN_RECORDS) -> dict[str, float | str]:
    """Training samples/s per model and stage, and the implied paper-scale training time.

    models: names to time; seconds: time budget per measurement; devices: default "cpu"
    plus "cuda" when available; batch_size: records per stage-two/three update (eight
    matched groups of four); num_threads: CPU threads (0 keeps torch's default).

    Keys: ``<device>/<model>/<stage>_samples_per_s`` (wall clock) and ``..._per_cpu_s``
    (process CPU time) with stage ``local`` | ``residual`` | ``rollout``;
    ``..._mflop_per_sample`` (``step_flops`` of one update / its samples), ``..._gflop_per_s``
    (achieved, wall clock) and ``..._of_conv_ceiling`` (that over ``<device>/ceiling/conv_gflop_per_s``,
    ``conv_ceiling`` measured in this run, beside ``<device>/ceiling/matmul_gflop_per_s``);
    ``<device>/paper_train_estimate_s`` and ``..._cpu_s`` (35 local epochs + 50 + 18 epochs
    per history model over ``train_records``) beside ``paper_train_limit_s`` (900 s).
    """
    devices = list(devices) if devices is not None else ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    threads = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(num_threads)
    out: dict[str, float | str] = {"threads": float(torch.get_num_threads()), "batch_size": float(batch_size)}
    cfg = TrainConfig()
    try:
        for device in devices:
            cfg_d = TrainConfig(device=device)
            ceiling = conv_ceiling(device, seconds, cfg.batch_size)
            out[f"{device}/ceiling/conv_gflop_per_s"] = ceiling["conv"]
            out[f"{device}/ceiling/matmul_gflop_per_s"] = ceiling["matmul"]
            put = functools.partial(_put, out, device, ceiling["conv"])

            local = seeded_model("local", cfg_d).train()
            big = {k: v.to(device) for k, v in random_batch(cfg.batch_size, seed=0).items()}
            opt = adamw(local.prior.parameters(), cfg.local_lr, cfg)
            step = functools.partial(local_step, local, big, opt, cfg)
            wall, cpu = _rate(step, cfg.batch_size, seconds, device)
            put("local", "local", wall, cpu, step_flops(step) / cfg.batch_size)
            total = cfg.local_epochs * train_records / np.array([wall, cpu])
            data = TensorData({k: v.to(device) for k, v in random_batch(batch_size, seed=1).items()})
            for name in (m for m in models if m in HISTORY_MODELS):
                model = seeded_model(name, cfg_d, local.prior)
                r2, r3 = _history_rates(model, data, cfg, seconds, device)
                for stage, r in (("residual", r2), ("rollout", r3)):
                    put(name, stage, *r)
                total = total + train_records * (cfg.residual_epochs / r2[:2] + cfg.rollout_epochs / r3[:2])
            out[f"{device}/paper_train_estimate_s"] = float(total[0])
            out[f"{device}/paper_train_estimate_cpu_s"] = float(total[1])
        out["paper_train_limit_s"] = PAPER_LIMIT_S
    finally:
        torch.set_num_threads(threads)
    return out


def measure_data_speed(store_path: str | Path, seconds: float = 2.0, workers: Sequence[int] = (0, 2),
                       batch_size: int = 64) -> dict[str, float]:
    """Samples/s of a shuffled ``pbdata.torch`` DataLoader over ``store_path`` against the rate training consumes.

    Keys: ``loader/<read>/workers<n>_samples_per_s`` for read "zarr" (each batch read from the store) and
    "in_memory" (each process reads every field once); ``train_consumption_samples_per_s``, the fastest
    CPU training stage of any model (the most a loader must feed, ``measure_train_speed``), and
    ``loader/<read>/workers<n>_ratio`` = loader rate / consumption (goal >= 10).
    """
    out: dict[str, float] = {}
    for read, in_memory in (("zarr", False), ("in_memory", True)):
        for n, rate in pbdata_torch.measure(store_path, seconds, workers=workers, batch_size=batch_size,
                                            in_memory=in_memory).items():
            out[f"loader/{read}/workers{n}_samples_per_s"] = float(rate)
    train = measure_train_speed(seconds=seconds, devices=["cpu"])
    consume = max(v for k, v in train.items() if k.endswith("_samples_per_s"))
    out["train_consumption_samples_per_s"] = float(consume)
    for key in [k for k in out if k.startswith("loader/")]:
        out[key.replace("_samples_per_s", "_ratio")] = out[key] / consume
    return out
