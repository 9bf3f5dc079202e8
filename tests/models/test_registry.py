"""Weights by name: resolved in the user's weights folder, checked by sha256, preset with them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cvtstream.errors import CheckpointError, ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.models.registry import add_weights, known_weights, sha256_of
from cvtstream.training.trainer import TrainConfig
from tests.conftest import run_cli


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("CVTSTREAM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "weights"


def test_a_name_is_its_checked_file_and_its_preset(cache: Path, reference_weights: Path) -> None:
    entry = add_weights("fleet-v1", reference_weights, preset="hdl64e", source="our trainer")
    assert entry.sha256 == sha256_of(reference_weights) and (cache / "fleet-v1.pth.tar").is_file()
    spec = IndexSpec(weights="fleet-v1")  # type: ignore[arg-type]
    assert spec.weights == cache / "fleet-v1.pth.tar" and spec.preset == "hdl64e"
    assert IndexSpec(weights="fleet-v1", preset="vlp16").preset == "vlp16"  # type: ignore[arg-type]
    start = TrainConfig(sessions=[Path("a.mcap")], out=Path("m.pth.tar"), weights="fleet-v1")  # type: ignore[arg-type]
    assert start.weights == cache / "fleet-v1.pth.tar"
    with (cache / "fleet-v1.pth.tar").open("ab") as f:
        f.write(b"\0")  # the file changes under the name
    with pytest.raises(ConfigError, match=r"sha256 .* is not the .* that weights 'fleet-v1' must"):
        IndexSpec(weights="fleet-v1")  # type: ignore[arg-type]


def test_a_packaged_name_needs_its_file_and_keeps_its_metadata(
    cache: Path, reference_weights: Path
) -> None:
    released = known_weights()["cvtnet-nclt-released"]
    assert released.preset == "official-nclt" and released.file == "pretrained_model.pth.tar"
    with pytest.raises(ConfigError, match=r"are not in .*: get the file and run cvtstream weights"):
        IndexSpec(weights="cvtnet-nclt-released")  # type: ignore[arg-type]
    add_weights("cvtnet-nclt-released", reference_weights)
    spec = IndexSpec(weights="cvtnet-nclt-released")  # type: ignore[arg-type]
    assert spec.weights == cache / "pretrained_model.pth.tar" and spec.preset == "official-nclt"


def test_unknown_names_and_bad_adds_are_refused(
    cache: Path, tmp_path: Path, reference_weights: Path
) -> None:
    with pytest.raises(ConfigError, match=r"does not exist .and names no weights"):
        IndexSpec(weights="no-such-model")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="no such weights file"):
        add_weights("x", tmp_path / "missing.pth.tar", preset="vlp16")
    with pytest.raises(ConfigError, match="say which projection preset"):
        add_weights("x", reference_weights)  # released layout: it records none
    (tmp_path / "w.pth.tar").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"w\.pth\.tar: "):  # read before it is added
        add_weights("x", tmp_path / "w.pth.tar", preset="vlp16")
    with pytest.raises(ConfigError, match="means an untrained CVTNet"):
        add_weights("random", reference_weights, preset="vlp16")
    with pytest.raises(ConfigError, match="use lower-case letters"):
        add_weights("Has Space", tmp_path / "w.pth.tar", preset="vlp16")


def test_weights_on_the_command_line(cache: Path, reference_weights: Path) -> None:
    run = ["weights"]
    added = run_cli(*run, "add", "fleet-v2", str(reference_weights), "--preset", "vlp16", "--json")
    assert added.returncode == 0, added.stderr
    assert json.loads(added.stdout)["sha256"] == sha256_of(reference_weights)
    listed = run_cli(*run, "list", "--json")
    names = {e["name"]: e for e in map(json.loads, listed.stdout.splitlines())}
    assert names["fleet-v2"]["here"] and names["fleet-v2"]["preset"] == "vlp16"
    assert not names["cvtnet-nclt-released"]["here"]
    junk = cache.parent / "junk.pth.tar"
    junk.write_bytes(b"junk")
    refused = run_cli(*run, "add", "j", str(junk), "--preset", "vlp16")
    assert refused.returncode != 0 and len(refused.stderr.strip().splitlines()) == 1
