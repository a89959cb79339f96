"""DDP training: each rank's static shard of the records, the global loss divisors, and two gloo
processes on this CPU, each reading only its shard from the store, ending with a one-process run's
weights (up to float summation order), rank 0 alone writing the checkpoints."""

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
from pbdata import ops
from pbdata.dataset import TransitionView
from pbdata.store import Store

WORLD = 2
CONFIG = dict(models=("local", "pilebelief"), local_epochs=2, residual_epochs=2, rollout_epochs=1,
              batch_size=6, groups_per_update=3)
"""A few updates of each stage on the 18 records of the fixture's store (3 worlds x 2 variants x
3 scoops; a world's episodes form one unit, so rank 0 holds six records, rank 1 twelve): 6-row
batches of stage one leave an uneven split, and of the three-group updates of stages two and
three some hold no member of rank 0 and some only first scoops (no history) on one rank, the two
zero-weight paths of ``ddp._Terms`` (``test_ddp_weights_equal_one_process_run`` checks both occur)."""
TOLERANCE = 1e-4
"""|w_ddp - w_one| allowed on all but a few elements of a weight. Float32 sums in another order
differ by ~1e-7 relative per update, and Adam's normalised step turns that into a full step where
an element's gradient is near zero, so a few such elements can end up to ~lr x steps apart while
every other weight stays within ~1e-5. Measured: on an AVX2 CPU two of the 576 elements of
PileBelief's ``response_mlp.2.weight`` moved 6.8e-6 apart between two one-process runs that
differed only in the order of the rows inside each batch, and the two-rank run ended 1.5e-5 from
the one-process run; on an AVX-512 CPU (other kernels, other summation order) 3 of those 576 and
4 of the 288 of ``response_mlp.0.weight`` end 4.0e-4 and 2.2e-4 apart, every other weight within
7.0e-6. Each rank dividing by its own counts (the usual DDP mean) ends 5.0e-3 away."""
OUTLIERS = 0.02
"""Share of a weight's elements that may exceed ``TOLERANCE`` (the near-zero-gradient ones)."""
OUTLIER_TOLERANCE = 1e-3
"""|w_ddp - w_one| no element may exceed: a few Adam steps of lr 1e-3 at most, under the 5.0e-3 of
the own-count divisor."""
CROP_FIELDS = ("pre_height_m", "post_height_m", "pre_valid", "post_valid")
"""The per-record fields that make a record's memory (a crop each); the store's index is read whole."""


def _view(store_path) -> TransitionView:
    return TransitionView(Store.open(store_path), window="recent", k=3)


def _rank(rank: int, init_file: str, store_path: str, out: str) -> None:
    """One DDP process: join a gloo group through a file (no port to pick), train on a view of the
    store, keep its weights, the records it read of every crop field, and its part of every batch."""
    torch.set_num_threads(1)
    read, parts = {}, []
    store_read, batch_rows = Store.read, TensorData.batch_rows

    def logged_read(self, name, sel=slice(None)):
        if name in CROP_FIELDS:
            whole = isinstance(sel, slice)
            read.setdefault(name, []).extend(["whole"] if whole else np.asarray(sel).tolist())
        return store_read(self, name, sel)

    def logged_rows(self, batch):
        idx = batch_rows(self, batch)
        parts.append([len(idx), bool(self.tensors["hist_mask"][torch.as_tensor(idx)].any())])
        return idx

    Store.read, TensorData.batch_rows = logged_read, logged_rows  # this spawned process only
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        models = train_models(TrainConfig(**CONFIG, ddp_world_size=WORLD), _view(store_path),
                              out_dir=os.path.join(out, f"rank{rank}"))
        torch.save({n: m.state_dict() for n, m in models.items()}, os.path.join(out, f"weights{rank}.pt"))
        with open(os.path.join(out, f"log{rank}.json"), "w") as f:
            json.dump({"read": read, "parts": parts}, f)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    """3 worlds x 2 variants x 3 scoops: nine matched groups of two, three of them without history;
    the training records' statistics saved, as ``pbdata stats`` or a first training run leaves them."""
    s = structured_store(tmp_path_factory.mktemp("ddp") / "s.zarr", seed=0, groups=3, variants=2, length=3)
    ops.stats(s, records=_view(s.path).records)
    return Store.open(s.path)


def test_owners_keep_units_whole_in_contiguous_blocks():
    """Every row goes to one rank; an episode or a matched group never straddles ranks; ranks hold
    contiguous blocks of about N / W rows, at least one unit each; too few units is an error."""
    episode = np.repeat(np.arange(8), 3)  # 8 episodes of 3 scoops
    groups = np.full(24, -1)
    groups[[3, 6]] = 0  # ties episodes 1 and 2
    groups[[10, 13, 16]] = 1  # ties episodes 3, 4, 5
    units = ddp.units(episode, groups)
    assert units.tolist() == [0] * 3 + [1] * 6 + [2] * 9 + [3] * 3 + [4] * 3
    for w in (2, 3, 5):
        own = ddp.owners(episode, groups, w)
        assert (np.diff(own) >= 0).all() and set(own.tolist()) == set(range(w))  # contiguous, none empty
        for key in (episode, np.where(groups >= 0, groups, -1 - np.arange(24))):
            assert all(len(set(own[key == k])) == 1 for k in np.unique(key))
    assert np.bincount(ddp.owners(episode, groups, 2)).tolist() == [9, 15]  # unit 2 (rows 9..17) has its middle past row 12
    assert ddp.owners(np.arange(10), np.full(10, -1), 3).tolist() == [0] * 3 + [1] * 4 + [2] * 3
    with pytest.raises(ConfigError, match="fewer than the 6 processes"):
        ddp.owners(episode, groups, 6)


def test_global_divisors_make_the_parts_gradient_the_batch_gradient(store):
    """Loss terms of each rank's part over the global counts / W average to the whole batch's
    terms, and so do their gradients (the argument DDP's averaging rests on), in one process."""
    with single_thread():
        view, cfg = _view(store.path), TrainConfig(**CONFIG)
        data = TensorData.from_view(view)
        own = ddp.owners(view.index["episode_id"].to_numpy()[view.records], data.groups, WORLD)
        model = seeded_model("local", cfg)
        params = list(model.prior.parameters())
        rows = np.random.default_rng(1).permutation(len(data))[:12]
        whole = local_terms(model, data.rows(rows), cfg)
        g_whole = torch.autograd.grad(whole["total"], params)
        parts = [data.rows(rows[own[rows] == r]) for r in range(WORLD)]
        counts = sum(loss_counts(p) for p in parts).clamp_min(1) / WORLD
        terms = [local_terms(model, p, cfg, counts) for p in parts]
        grads = [torch.autograd.grad(t["total"], params) for t in terms]
    assert float(whole["matched"].detach()) > 0  # the batch holds whole matched groups
    for k in whole:
        assert torch.allclose(sum(t[k] for t in terms) / WORLD, whole[k], rtol=1e-5, atol=1e-7), k
    for a, *b in zip(g_whole, *grads):
        assert torch.allclose(sum(b) / WORLD, a, rtol=1e-4, atol=1e-7)


def test_ddp_weights_equal_one_process_run(store, tmp_path):
    """Two gloo ranks, each reading only its shard of the records, end with the one-process run's
    weights and losses (TOLERANCE); both ranks hold the same weights bit for bit; only rank 0
    writes checkpoints."""
    mp.spawn(_rank, args=(str(tmp_path / "init"), str(store.path), str(tmp_path)), nprocs=WORLD, join=True)
    with single_thread():
        one = train_models(TrainConfig(**CONFIG), _view(store.path), out_dir=tmp_path / "one")
    w0, w1 = (torch.load(tmp_path / f"weights{r}.pt") for r in range(WORLD))
    logs = [json.loads((tmp_path / f"log{r}.json").read_text()) for r in range(WORLD)]
    assert not (tmp_path / "rank1").exists()

    # each rank read the crops of its own records only: its targets and their histories, no overlap
    view = _view(store.path)
    own = ddp.owners(view.index["episode_id"].to_numpy()[view.records], view.index["matched_group"].to_numpy()[view.records], WORLD)
    needed = [set(view.records[own == r]) | set(view.history[own == r][view.history[own == r] >= 0].tolist())
              for r in range(WORLD)]
    assert [len(n) for n in needed] == [6, 12] and not needed[0] & needed[1]
    assert needed[0] | needed[1] == set(range(store.n_records))  # the training set: every record here
    for log, want in zip(logs, needed):
        assert set(log["read"]) == set(CROP_FIELDS)
        for name in CROP_FIELDS:
            assert "whole" not in log["read"][name] and set(log["read"][name]) == want, name
    # the batches both ranks walked: the same global batches, parts of every size, none included
    p0, p1 = (np.array(log["parts"]) for log in logs)
    assert len(p0) == len(p1) and (p0[:, 0] + p1[:, 0] > 0).all()
    assert ((p0[:, 0] == 0) | (p1[:, 0] == 0)).any()  # a rank without a member of a batch joins with zero gradient
    assert ((p0[:, 0] > 0) & (p0[:, 1] == 0)).any() or ((p1[:, 0] > 0) & (p1[:, 1] == 0)).any()  # rows, no history

    worst, off = 0.0, {}
    for name, model in one.items():
        ckpt = load_checkpoint(tmp_path / "rank0" / name / "seed0" / "model.pt")[1]
        ref = torch.load(tmp_path / "one" / name / "seed0" / "model.pt", weights_only=False)
        assert ckpt["train_config"]["ddp_world_size"] == WORLD
        assert ckpt["extra"]["train_records"] == ref["extra"]["train_records"] == len(view)
        for k, v in model.state_dict().items():
            assert torch.equal(w0[name][k], w1[name][k]) and torch.equal(ckpt["state_dict"][k], w0[name][k]), k
            d = (w0[name][k].double() - v.double()).abs()
            if v.numel():
                worst = max(worst, d.max().item())
                off[f"{name}.{k}"] = (d > TOLERANCE).double().mean().item()
        moved = max((model.state_dict()[k] - ref["state_dict"][k]).abs().max().item() for k in ref["state_dict"])
        assert moved == 0.0  # the one-process checkpoint is the returned model
        for a, b in zip(ckpt["extra"]["losses"], ref["extra"]["losses"]):  # the logged global losses
            assert a.keys() == b.keys() and all(abs(a[t] - b[t]) <= 1e-5 * max(1.0, abs(b[t])) for t in a)
    print(f"largest weight difference DDP vs one process: {worst:.2e}")
    assert worst <= OUTLIER_TOLERANCE
    assert max(off.values()) <= OUTLIERS, {k: v for k, v in off.items() if v > OUTLIERS}
    init = seeded_model("local", TrainConfig(**CONFIG)).prior.state_dict()
    assert max((one["local"].prior.state_dict()[k] - v).abs().max().item() for k, v in init.items()) > 100 * TOLERANCE


def test_ddp_shards_data_in_memory_alike(store):
    """Data already in memory under DDP: a rank keeps only its rows, batches over all of them,
    and keeps the whole training set's outcome statistics (a shard of tensors without a store)."""
    view = _view(store.path)
    full = TensorData.from_view(view)
    own = ddp.owners(view.index["episode_id"].to_numpy()[view.records], full.groups, WORLD)
    held = np.flatnonzero(own == 1)
    read = TensorData.from_view(view, rows=held)
    bare = TensorData({k: v for k, v in full.tensors.items()})
    for part in (read, full.shard(held), bare.shard(held)):
        assert len(part) == 12 and part.n_total == 18 and torch.equal(part.tensors["record"], full.tensors["record"][held])
        assert part.batch_rows(np.array([held[3], 0, held[1]])).tolist() == [3, 1]
        for a, b in zip(part.outcome_stats(), full.outcome_stats()):
            assert torch.allclose(a, b, rtol=1e-6)
    assert full.batch_rows(np.array([5, 2])).tolist() == [5, 2] and full.n_total == 18


def test_ddp_world_size_enters_the_cache_key_only_above_one():
    """Existing keys stay byte-identical; a DDP run's key differs; without its processes it is an error."""
    assert "ddp_world_size" not in TrainConfig().key_dict()
    assert TrainConfig(ddp_world_size=2).key_dict()["ddp_world_size"] == 2
    with pytest.raises(ConfigError, match="ddp_world_size"):
        TrainConfig(ddp_world_size=0)
    with pytest.raises(ConfigError, match="torchrun --nproc-per-node 2"):
        ddp.Shard.of(TrainConfig(ddp_world_size=2), torch.nn.Linear(1, 1))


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
        worst = max((wa[k] - wb[k]).abs().max().item() for k in wb if wb[k].numel())
        print(f"table3 {name}: largest weight difference DDP vs one process {worst:.2e}")
        assert worst <= TOLERANCE
