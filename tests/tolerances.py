"""Float tolerances derived from the dtype and the operation, never from one machine's kernels.

Two runs of one float computation that differ only in the order of their sums (another GEMM
blocking, another SIMD width, an input rolled so its columns are summed in another order, a
batch of another size) differ by rounding alone. For a value at the end of a chain of sums of
``n`` terms in all, the probabilistic bound of Higham & Mary (SIAM J. Sci. Comput. 41(5),
2019) keeps that difference under ``lam * sqrt(n) * u`` times the magnitude of what is summed,
``u = eps / 2``, with probability at least ``1 - 2 exp(-lam**2 / 2)`` per value. With ``lam =
6`` a miss anywhere in a suite's worth of descriptors is vanishingly rare, while a real fault
(a column dropped, a quirk lost) is orders of magnitude larger.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["LAMBDA", "cvtnet_atol", "network_terms", "reordered_sum_atol"]

LAMBDA = 6.0


def reordered_sum_atol(dtype: npt.DTypeLike, terms: int, scale: float = 1.0) -> float:
    """Bound on the difference of a sum of ``terms`` values of size ``scale``, summed twice in
    two orders, in ``dtype``."""
    unit = float(np.finfo(dtype).eps) / 2
    return LAMBDA * math.sqrt(max(terms, 1)) * unit * scale


def network_terms(net: object, columns: int) -> int:
    """The length of the chain of sums behind one output of ``net``, counted from above: every
    weight matrix's fan-in (the larger of its two sides, since layouts differ) as if every layer
    were on the path, and ``columns`` twice for the sums over columns (attention and pooling)."""
    total = 2 * columns
    for p in net.parameters():  # type: ignore[attr-defined]
        if p.ndim >= 2:
            total += max(int(p.shape[0]), int(p[0].numel()))
    return total


def cvtnet_atol(dtype: npt.DTypeLike = np.float32) -> float:
    """The bound for one CVTNet descriptor value (unit-norm blocks, so of size at most 1)."""
    from cvtstream.models.cvtnet import WIDTH, CVTNet

    return reordered_sum_atol(dtype, network_terms(CVTNet(), WIDTH))
