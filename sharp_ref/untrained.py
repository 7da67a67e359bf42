"""Deterministic initialisation for models exported without weights.

A seeded init alone leaves eval-mode BatchNorm with running stats (0, 1), and activations of a deep
untrained net then vanish or explode, which makes parity checks on them meaningless. Calibrating the
BN running statistics on one fixed, seeded noise batch (data-dependent init, like LSUV) keeps every
activation at unit scale. The result is still untrained and is marked so everywhere.
"""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def calibrate_batchnorm(model: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
    """Set every BatchNorm's running mean/var to the statistics of one forward pass over `inputs`."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    was_training = model.training
    model.eval()
    saved = []
    for bn in bns:
        bn.reset_running_stats()
        saved.append(bn.momentum)
        bn.momentum = None  # cumulative average: after one batch, exactly that batch's statistics
        bn.train()
    model(*inputs)
    for bn, momentum in zip(bns, saved):
        bn.momentum = momentum
        bn.num_batches_tracked.zero_()
    model.train(was_training)
