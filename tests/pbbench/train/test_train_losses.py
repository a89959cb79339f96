"""World-model losses: normalisation, masks and the matched-group term (paper App. A.3)."""

from __future__ import annotations

import torch

from pbbench.models import build_model
from pbbench.models.synthetic import random_batch
from pbbench.train import TrainConfig, loss_terms, matched_loss


def test_losses_normalise_and_mask():
    """L_dH is valid-pixel L1 / 0.08 m; L_r uses measured channels; L_matched ignores group offsets."""
    b = random_batch(8)
    prior = build_model("local").prior
    b["target_valid"][:] = True
    b["target_outcome_measured"][:, 1] = False
    delta = b["target_delta_m"] + 0.04
    out = prior.normalise(b["target_outcome"])
    out[:, 1] += 100.0  # unmeasured channel: ignored
    terms = loss_terms(delta, out, b, prior, TrainConfig())
    torch.testing.assert_close(terms["height"], torch.tensor(0.5))
    assert float(terms["outcome"]) < 1e-6
    # a per-group constant offset costs nothing in the matched loss, a within-group difference does
    groups = b["matched_group"]
    offset = groups.float()[:, None, None] * 0.1
    tn = prior.normalise(b["target_outcome"])
    valid, measured = b["target_valid"], b["target_outcome_measured"]
    zero = matched_loss(b["target_delta_m"] + offset, tn + groups.float()[:, None], b["target_delta_m"], tn,
                        valid, measured, groups)
    assert float(zero) < 1e-5
    bumped = b["target_delta_m"].clone()
    bumped[0] += 0.08
    assert float(matched_loss(bumped, tn, b["target_delta_m"], tn, valid, measured, groups)) > 0.1
    alone = torch.arange(8)  # no group has two members
    assert float(matched_loss(bumped, tn, b["target_delta_m"], tn, valid, measured, alone)) == 0.0
