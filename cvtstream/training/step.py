"""One optimisation step on one tuple: the paper's loss, back-propagated only where it has a
gradient.

The loss is ``sum_n max(0, margin + d(q, p*) - d(q, n))`` with p* the farthest positive. Its
gradient reaches the query, p* and the negatives whose hinge is open, and nothing else: the
other positives lose the max, closed hinges are flat. The released code runs the backward pass
(two thirds of a step) through all 13 images of a tuple. Here a forward pass without autograd
over all 13 finds p* and the open hinges, and the forward and backward passes with autograd
run over those images only, in one batch: the gradient is the full pass's up to float
rounding. When every hinge is closed the gradient is zero, on the same parameters the full
pass would reach (Adam still takes its momentum step on them).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["StepResult", "tuple_loss", "tuple_step"]


def tuple_loss(
    query: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor, margin: float = 0.5
) -> torch.Tensor:
    """The paper's loss: sum over negatives of max(0, margin + d(q, p*) - d(q, n)), with
    squared L2 distances and p* the hardest (farthest) positive."""
    d_pos = ((positives - query) ** 2).sum(dim=-1).max()
    d_neg = ((negatives - query) ** 2).sum(dim=-1)
    return torch.clamp(margin + d_pos - d_neg, min=0.0).sum()


@dataclass(frozen=True)
class StepResult:
    """The tuple's loss, and how many images the backward pass went through."""

    loss: float
    active_negatives: int
    backward_images: int


def tuple_step(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    images: torch.Tensor,
    positives: int,
    margin: float,
    *,
    bf16: bool = False,
) -> StepResult:
    """One step on ``images`` = [query, ``positives`` positives, negatives] (a [B, C, H, W]
    batch on the network's device). ``bf16``: CPU autocast."""
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        every = net(images).float()
    query, pos, neg = every[0], every[1 : 1 + positives], every[1 + positives :]
    d_pos = ((pos - query) ** 2).sum(dim=-1)
    hardest = int(torch.argmax(d_pos))
    slack = margin + d_pos[hardest] - ((neg - query) ** 2).sum(dim=-1)
    active = torch.nonzero(slack > 0).flatten().tolist()
    loss = float(torch.clamp(slack, min=0.0).sum())
    rows = [0, 1 + hardest, *(1 + positives + j for j in active)] if active else [0]
    optimizer.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        desc = net(images[rows]).float()
    # Every hinge closed: zero gradients, on the parameters the full pass would reach.
    graph = tuple_loss(desc[0], desc[1:2], desc[2:], margin) if active else desc.sum() * 0.0
    graph.backward()  # type: ignore[no-untyped-call]
    optimizer.step()
    return StepResult(loss=loss, active_negatives=len(active), backward_images=len(rows))
