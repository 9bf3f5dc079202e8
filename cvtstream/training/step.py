"""One optimisation step on one tuple: the paper's loss, back-propagated only where it has a
gradient.

The loss is ``sum_n max(0, margin + d(q, p*) - d(q, n))`` with p* the farthest positive. Its
gradient reaches the query, p* and the negatives whose hinge is open, and nothing else: the
other positives lose the max, closed hinges are flat. The released code still runs the backward
pass through all 13 images of a tuple; here each image is a graph of its own, so the backward
pass (two thirds of a step) runs through the images that matter only. The weights move exactly
as with the full backward pass, up to float rounding: when every hinge is closed the gradient
is zero for the same parameters, and Adam still takes its (momentum) step on them.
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
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        desc = [net(images[i : i + 1]).float()[0] for i in range(images.shape[0])]
    with torch.no_grad():
        every = torch.stack(desc)
        query, pos, neg = every[0], every[1 : 1 + positives], every[1 + positives :]
        d_pos = ((pos - query) ** 2).sum(dim=-1)
        hardest = int(torch.argmax(d_pos))
        slack = margin + d_pos[hardest] - ((neg - query) ** 2).sum(dim=-1)
        active = torch.nonzero(slack > 0).flatten().tolist()
        loss = float(torch.clamp(slack, min=0.0).sum())
    optimizer.zero_grad()
    if active:
        graph = tuple_loss(
            desc[0],
            desc[1 + hardest][None],
            torch.stack([desc[1 + positives + j] for j in active]),
            margin,
        )
        images_back = 2 + len(active)
    else:  # every hinge closed: zero gradients, on the parameters the full pass would reach
        graph = desc[0].sum() * 0.0
        images_back = 1
    del desc, every
    graph.backward()  # type: ignore[no-untyped-call]
    optimizer.step()
    return StepResult(loss=loss, active_negatives=len(active), backward_images=images_back)
