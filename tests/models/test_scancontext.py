"""The Scan Context baseline behind the same interface as CVTNet."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.models import PlaceModel, ScanContextModel


def test_flatten_and_normalise() -> None:
    model = ScanContextModel()
    assert isinstance(model, PlaceModel)
    assert (model.name, model.dim, model.input_shape) == ("scancontext", 1200, (1, 20, 60))
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 8, (3, 1, 20, 60)).astype(np.float32)
    images[2] = 0.0  # an empty scan stays a zero vector instead of dividing by zero
    out = model.embed(images)
    assert out.shape == (3, 1200) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out[:2], axis=1), 1.0, rtol=1e-6)
    assert not out[2].any()
    # row-major flattening: ring r, sector s is element r * 60 + s
    expected = images[0, 0, 4, 7] / np.linalg.norm(images[0])
    assert out[0, 4 * 60 + 7] == pytest.approx(expected, rel=1e-6)
    assert model.metadata["shift_search"] is False


@pytest.mark.parametrize("shape", [(20, 60), (1, 20, 60), (2, 1, 60, 20), (2, 3, 20, 60)])
def test_shape_is_checked(shape: tuple[int, ...]) -> None:
    with pytest.raises(InvalidArgumentError, match=r"\[B, 1, 20, 60\]"):
        ScanContextModel().embed(np.zeros(shape, np.float32))


def test_importing_models_does_not_need_torch_for_scan_context() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from cvtstream.models import ScanContextModel; import numpy as np; "
        "ScanContextModel().embed(np.ones((1, 1, 20, 60), np.float32)); "
        "print('torch' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
