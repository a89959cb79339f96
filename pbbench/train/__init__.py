"""Training: every model the protocols score is trained here (paper Sec. 4.4, App. A.3, C.2, E).

- ``config``: ``TrainConfig`` (saved in every checkpoint, hashed into every cache key), seeds;
- ``data``: training data as tensors, the batch orders;
- ``losses``: the world models' loss and the decision head's;
- ``stages``: the world models' three stages, ``train_models`` and ``load_or_train``;
- ``checkpoint``: checkpoint files and the cache key;
- ``ddp``: the stages in several processes with DistributedDataParallel (``torchrun``): each rank
  reads its own shard of the records and trains on its members of every global batch; weights
  equal the one-process run's up to summation order;
- ``ablation``, ``mpm``, ``decision_head``: the information-ablation arms, one MPM fold (its
  local prior fresh or fine-tuned from given weights), the candidate-scoring head;
- ``speed``: training throughput (``pbbench perf train``).

Seeds come from ``TrainConfig.seed`` only, through ``derive_seed``. Protocols evaluate what
these functions return; nothing here imports a protocol.
"""

from __future__ import annotations

from pbbench.train.ablation import ablation_inputs, train_arm
from pbbench.train.checkpoint import CHECKPOINT_FORMAT, key_of, load_checkpoint, save_checkpoint
from pbbench.train.config import TrainConfig, configure_torch, derive_seed, seeded_model
from pbbench.train.data import TensorData, group_batches, outcome_normalisation, record_batches
from pbbench.train.decision_head import calibrate, train_decision_head
from pbbench.train.losses import decision_loss, height_l1, loss_counts, loss_terms, matched_loss, outcome_l1
from pbbench.train.mpm import train_fold
from pbbench.train.speed import measure_data_speed, measure_train_speed
from pbbench.train.stages import (
    FrozenCache,
    adamw,
    exposed_events,
    fine_tune_local,
    load_or_train,
    local_step,
    residual_step,
    rollout_step,
    train_history,
    train_local,
    train_models,
)

__all__ = [
    "TrainConfig", "configure_torch", "derive_seed", "seeded_model",
    "TensorData", "group_batches", "outcome_normalisation", "record_batches",
    "decision_loss", "height_l1", "loss_counts", "loss_terms", "matched_loss", "outcome_l1",
    "FrozenCache", "adamw", "exposed_events", "local_step", "residual_step", "rollout_step",
    "train_local", "fine_tune_local", "train_history", "train_models", "load_or_train",
    "CHECKPOINT_FORMAT", "key_of", "load_checkpoint", "save_checkpoint",
    "ablation_inputs", "train_arm", "train_fold", "train_decision_head", "calibrate",
    "measure_data_speed",
    "measure_train_speed",
]  # fmt: skip
