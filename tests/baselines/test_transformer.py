"""History Transformer baseline: token memory, block-causal mask, relative pose (paper App. C.1)."""

from __future__ import annotations

import torch

from baselines.transformer import HistoryTransformer, P, relative_pose
from pbbench.models import events_from_batch
from pbbench.models.synthetic import random_batch


def test_memory_keeps_the_latest_max_events():
    """With max_events = 2, a third write drops the oldest event's tokens."""
    model = HistoryTransformer(config=HistoryTransformer.config_class(max_events=2)).eval()
    with torch.no_grad():
        belief = model.write_events(model.init_belief(2, track_height=False), events_from_batch(random_batch(2, k=3)))
    assert P == 20 and belief.memory["tokens"].shape == (2, 2, P, model.config.d_model)
    assert belief.memory["index"].tolist() == [[1, 2], [1, 2]]


def test_mask_is_block_causal():
    """Events read events written no later than themselves; queries read every present event, never absent ones."""
    mask = HistoryTransformer._mask(torch.tensor([[True, True, False]]))[0]  # (3P + P + 1, 3P + P + 1)
    ev = slice(0, P), slice(P, 2 * P), slice(2 * P, 3 * P)
    query = slice(3 * P, None)
    assert mask[ev[1], ev[0]].all() and not mask[ev[0], ev[1]].any()
    assert not mask[ev[0], query].any()  # events never read the query tokens
    assert mask[query, : 2 * P].all() and not mask[query, ev[2]].any()
    assert mask[query, query].all()


def test_relative_pose_of_the_query_itself_is_the_identity():
    """An event at the query's own pose has zero offset and zero heading change."""
    tf = torch.tensor([[10.0, 12.0, 0.7], [3.0, 25.0, -2.0]])
    torch.testing.assert_close(relative_pose(tf[:, None], tf), torch.tensor([[[0.0, 0.0, 0.0, 1.0]]] * 2))
