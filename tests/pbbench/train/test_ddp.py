"""DDP training: each rank's part of every batch, the global loss divisors, and two gloo processes
on this CPU ending with a one-process run's weights (up to float summation order), rank 0 alone
writing the checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from conftest import single_thread
from synthetic_store import structured_store

from pbbench.cli import main as pbbench_main
from pbbench.errors import ConfigError
from pbbench.train import TensorData, TrainConfig, ddp, load_checkpoint, loss_counts, seeded_model, train_models
from pbbench.train.stages import local_terms
from pbdata.dataset import TransitionView
from pbdata.store import Store

WORLD = 2
CONFIG = dict(models=("local", "pilebelief"), local_epochs=2, residual_epochs=2, rollout_epochs=1,
              batch_size=6, groups_per_update=4)
"""A few updates of each stage on the 16 records of the fixture's store: 6-row batches leave an
uneven last one; a residual update holds all four matched groups, two on each rank, and a rank
whose two groups are first scoops (no history) takes the zero-weight path of ``ddp._Terms``."""
TOLERANCE = 1e-5
"""Largest |w_ddp - w_one| allowed on any weight: float32 sums in another order differ by ~1e-7
relative per update, and Adam's normalised steps carry that into the weights (measured at most
1.0e-6 after 30 updates of a 96-record run); wrong divisors or batch parts move weights by
~lr = 1e-4 .. 1e-3 per update."""


def _data(store_path) -> TensorData:
    return TensorData.from_view(TransitionView(Store.open(store_path), window="recent", k=3))


def _rank(rank: int, init_file: str, store_path: str, out: str) -> None:
    """One DDP process: join a gloo group through a file (no port to pick), train, keep its weights."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        models = train_models(TrainConfig(**CONFIG, ddp_world_size=WORLD), _data(store_path),
                              out_dir=os.path.join(out, f"rank{rank}"))
        torch.save({n: m.state_dict() for n, m in models.items()}, os.path.join(out, f"weights{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    """2 worlds x 4 variants x 2 scoops: four matched groups of four, two of them without history."""
    return structured_store(tmp_path_factory.mktemp("ddp") / "s.zarr", seed=0, groups=2, variants=4, length=2)


def test_split_batch_keeps_groups_whole_and_covers_every_row():
    """Every row goes to one rank, in order; a matched group never straddles ranks; parts are even."""
    groups = np.array([0, 0, 0, -1, 1, 1, -1, -1, 2, 2, -1, -1])
    rows = np.random.default_rng(0).permutation(12)
    parts = [ddp.split_batch(rows, groups, 3, r) for r in range(3)]
    assert sorted(np.concatenate(parts).tolist()) == list(range(12))
    for p in parts:
        assert (np.diff(np.flatnonzero(np.isin(rows, p))) > 0).all()  # the batch's order kept
    owner = {int(r): k for k, p in enumerate(parts) for r in p}
    for g in (0, 1, 2):
        assert len({owner[r] for r in np.flatnonzero(groups == g)}) == 1
    assert max(map(len, parts)) - min(map(len, parts)) <= 3  # at most one group (3 rows) off
    assert ddp.split_batch(np.arange(10), np.full(10, -1), 2, 1).tolist() == [5, 6, 7, 8, 9]


def test_global_divisors_make_the_parts_gradient_the_batch_gradient(store):
    """Loss terms of each rank's part over the global counts / W average to the whole batch's
    terms, and so do their gradients (the argument DDP's averaging rests on), in one process."""
    with single_thread():
        data, cfg = _data(store.path), TrainConfig(**CONFIG)
        model = seeded_model("local", cfg)
        params = list(model.prior.parameters())
        rows = np.random.default_rng(1).permutation(len(data))[:12]
        whole = local_terms(model, data.rows(rows), cfg)
        g_whole = torch.autograd.grad(whole["total"], params)
        parts = [data.rows(ddp.split_batch(rows, data.tensors["matched_group"].numpy(), WORLD, r)) for r in range(WORLD)]
        counts = sum(loss_counts(p) for p in parts).clamp_min(1) / WORLD
        terms = [local_terms(model, p, cfg, counts) for p in parts]
        grads = [torch.autograd.grad(t["total"], params) for t in terms]
    assert float(whole["matched"].detach()) > 0  # the batch holds whole matched groups
    for k in whole:
        assert torch.allclose(sum(t[k] for t in terms) / WORLD, whole[k], rtol=1e-5, atol=1e-7), k
    for a, *b in zip(g_whole, *grads):
        assert torch.allclose(sum(b) / WORLD, a, rtol=1e-4, atol=1e-7)


def test_ddp_weights_equal_one_process_run(store, tmp_path):
    """Two gloo ranks end with the one-process run's weights and losses (TOLERANCE); both ranks
    hold the same weights bit for bit; only rank 0 writes checkpoints."""
    mp.spawn(_rank, args=(str(tmp_path / "init"), str(store.path), str(tmp_path)), nprocs=WORLD, join=True)
    with single_thread():
        one = train_models(TrainConfig(**CONFIG), _data(store.path), out_dir=tmp_path / "one")
    w0, w1 = (torch.load(tmp_path / f"weights{r}.pt") for r in range(WORLD))
    assert not (tmp_path / "rank1").exists()
    worst = 0.0
    for name, model in one.items():
        ckpt = load_checkpoint(tmp_path / "rank0" / name / "seed0" / "model.pt")[1]
        ref = torch.load(tmp_path / "one" / name / "seed0" / "model.pt", weights_only=False)
        assert ckpt["train_config"]["ddp_world_size"] == WORLD
        for k, v in model.state_dict().items():
            assert torch.equal(w0[name][k], w1[name][k]) and torch.equal(ckpt["state_dict"][k], w0[name][k]), k
            worst = max(worst, (w0[name][k].double() - v.double()).abs().max().item() if v.numel() else 0.0)
        moved = max((model.state_dict()[k] - ref["state_dict"][k]).abs().max().item() for k in ref["state_dict"])
        assert moved == 0.0  # the one-process checkpoint is the returned model
        for a, b in zip(ckpt["extra"]["losses"], ref["extra"]["losses"]):  # the logged global losses
            assert a.keys() == b.keys() and all(abs(a[t] - b[t]) <= 1e-5 * max(1.0, abs(b[t])) for t in a)
    print(f"largest weight difference DDP vs one process: {worst:.2e}")
    assert worst <= TOLERANCE
    init = seeded_model("local", TrainConfig(**CONFIG)).prior.state_dict()
    assert max((one["local"].prior.state_dict()[k] - v).abs().max().item() for k, v in init.items()) > 100 * TOLERANCE


def test_ddp_world_size_enters_the_cache_key_only_above_one():
    """Existing keys stay byte-identical; a DDP run's key differs; without its processes it is an error."""
    assert "ddp_world_size" not in TrainConfig().key_dict()
    assert TrainConfig(ddp_world_size=2).key_dict()["ddp_world_size"] == 2
    with pytest.raises(ConfigError, match="ddp_world_size"):
        TrainConfig(ddp_world_size=0)
    with pytest.raises(ConfigError, match="torchrun --nproc-per-node 2"):
        ddp.Shard.of(TrainConfig(ddp_world_size=2), torch.nn.Linear(1, 1), np.zeros(1))


def test_cli_ddp_needs_torchrun(monkeypatch, capsys):
    """`pbbench run --ddp` outside torchrun, or with --jobs, is a one-line error (exit 2)."""
    for k in ddp.TORCHRUN_ENV:
        monkeypatch.delenv(k, raising=False)
    assert pbbench_main(["run", "table3", "--ddp", "--no-progress"]) == 2
    assert "start the processes with torchrun" in capsys.readouterr().err
    assert pbbench_main(["run", "table3", "--ddp", "--jobs", "2", "--no-progress"]) == 2
    assert "--ddp and --jobs" in capsys.readouterr().err


@pytest.mark.slow
def test_torchrun_table3_equals_one_process_run(tmp_path):
    """`torchrun --nproc-per-node 2 -m pbbench.cli run table3 --ddp` (rank 0 generates the panel,
    trains with rank 1, writes one table) gives the one-process run's results; weights within TOLERANCE."""
    def run(root, *launcher, extra=()):
        env = os.environ | {"PBBENCH_RUNS": str(root), "OMP_NUM_THREADS": "1"}
        r = subprocess.run([*launcher, "-m", "pbbench.cli", "run", "table3", "--no-progress", *extra], env=env,
                           capture_output=True, text=True, timeout=1200)
        assert r.returncode == 0, r.stderr[-3000:]
        return r.stdout.split()

    printed = run(tmp_path / "ddp", sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", extra=["--ddp"])
    run(tmp_path / "one", sys.executable)
    assert printed == [str(tmp_path / "ddp" / "smoke" / "table3.md")]  # rank 0 prints, once
    (a,), (b,) = ((tmp_path / r / "smoke" / "results").glob("table3-*.json") for r in ("ddp", "one"))
    assert a.name != b.name  # its own result key
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert ra.keys() == rb.keys() and all(abs(ra[k] - rb[k]) <= 1e-4 * abs(rb[k]) for k in rb)
    for name in ("local", "pilebelief"):
        (ca,), (cb,) = ((tmp_path / r / "smoke" / "ckpt").glob(f"*/{name}/seed0/model.pt") for r in ("ddp", "one"))
        wa, wb = (load_checkpoint(c)[0].state_dict() for c in (ca, cb))
        assert max((wa[k] - wb[k]).abs().max().item() for k in wb if wb[k].numel()) <= TOLERANCE
