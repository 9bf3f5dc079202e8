"""The step back-propagates through the images the loss reaches only, and its gradient is the
released full backward pass's through all of them (so any optimiser moves the weights
alike)."""

from __future__ import annotations

import pytest
import torch

from cvtstream.models.cvtnet import CVTNet
from cvtstream.training.step import tuple_loss, tuple_step

POSITIVES = 2


def _grads(net: CVTNet) -> dict[str, torch.Tensor | None]:
    return {k: None if p.grad is None else p.grad.clone() for k, p in net.named_parameters()}


@pytest.fixture(scope="module")
def setup() -> tuple[CVTNet, torch.Tensor, torch.Tensor]:
    torch.manual_seed(5)
    net = CVTNet().train()
    images = torch.rand(6, 10, 32, 900) * 30  # query, 2 positives, 3 negatives
    with torch.no_grad():
        desc = net(images)
    return net, images, desc


def _full(
    net: CVTNet, images: torch.Tensor, margin: float, positives: int = POSITIVES
) -> tuple[float, dict[str, torch.Tensor | None]]:
    """The released step: one batch, one backward pass through every image."""
    net.zero_grad()
    desc = net(images)
    loss = tuple_loss(desc[0], desc[1 : 1 + positives], desc[1 + positives :], margin)
    loss.backward()  # type: ignore[no-untyped-call]
    return float(loss), _grads(net)


@pytest.mark.parametrize("opened", ["some", "none"])
def test_the_step_s_gradient_is_the_full_pass_s(
    setup: tuple[CVTNet, torch.Tensor, torch.Tensor], opened: str
) -> None:
    net, images, desc = setup
    q = desc[0]
    d_pos = ((desc[1 : 1 + POSITIVES] - q) ** 2).sum(-1).max()
    gaps = sorted((((desc[1 + POSITIVES :] - q) ** 2).sum(-1) - d_pos).tolist())
    # a margin between the negatives' gaps opens some hinges; one below them all opens none
    margin = (gaps[0] + gaps[1]) / 2 if opened == "some" else gaps[0] - 1.0
    loss, released = _full(net, images, margin)
    frozen = torch.optim.SGD(net.parameters(), lr=0.0)  # reads the gradient, moves nothing
    done = tuple_step(net, frozen, images, POSITIVES, margin)
    got = _grads(net)
    assert done.loss == pytest.approx(loss, rel=1e-5, abs=1e-7)
    if opened == "some":
        assert loss > 0 and done.active_negatives == 1 and done.backward_images == 3
    else:
        assert loss == 0 and done.active_negatives == 0 and done.backward_images == 1
    assert released.keys() == got.keys()
    for name, want in released.items():
        have = got[name]
        assert (want is None) == (have is None), name  # the same parameters take a step
        if want is None or have is None:
            continue
        # equal up to fp32 summation order, which batching changes (measured: 2.5e-3 at most,
        # on parameters whose gradient is itself 1e-7)
        error = float(torch.linalg.vector_norm(want - have))
        assert error <= 1e-2 * float(torch.linalg.vector_norm(want)) + 1e-12, name
    if opened == "some":  # and bit-identical to the released pass over the images it reaches
        d_neg = ((desc[1 + POSITIVES :] - q) ** 2).sum(-1)
        reached = [0, 1 + int(((desc[1 : 1 + POSITIVES] - q) ** 2).sum(-1).argmax())]
        reached.append(1 + POSITIVES + int(d_neg.argmin()))
        _, subset = _full(net, images[reached], margin, positives=1)
        for name, want in subset.items():
            have = got[name]
            assert (want is None) == (have is None) and (want is None or torch.equal(want, have))
