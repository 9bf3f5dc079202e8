"""Index settings: the preset comes with the weights, a random CVTNet only when asked for, and
the pose source is typed."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cvtstream.descriptors.cvtnet import NO_WEIGHTS
from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.models.registry import add_weights
from cvtstream.pipeline import index_logs, load_pipeline
from cvtstream.sources.pose_source import Auto, NoPoses, Topic
from cvtstream.store.parquet import part_metadata
from tests.conftest import shared_path, trained_like


def test_the_preset_is_the_one_the_weights_were_trained_with(
    tmp_path: Path, reference_weights: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    trained = trained_like(tmp_path / "m.pth.tar", "vlp16")
    assert IndexSpec(weights=trained).preset == "vlp16"
    assert IndexSpec(weights=trained, preset="auto").preset == "vlp16"
    said = r"\.pth\.tar: these weights were trained with preset 'vlp16', not the 'hdl64e' asked"
    with pytest.raises(ConfigError, match=said):
        IndexSpec(weights=trained, preset="hdl64e")
    forced = IndexSpec(weights=trained, preset="hdl64e", force_preset=True)
    assert forced.preset == "hdl64e"
    assert IndexSpec(**forced.model_dump(mode="json")).preset == "hdl64e"  # as workers rebuild it
    # The released layout records none: official-nclt, as before; a preset asked for is taken.
    assert IndexSpec(weights=reference_weights).preset == "official-nclt"
    assert IndexSpec(weights=reference_weights, preset="vlp16").preset == "vlp16"
    # Registered names carry the checkpoint's preset, and refuse one that contradicts it.
    monkeypatch.setenv("CVTSTREAM_CACHE", str(tmp_path / "cache"))
    assert add_weights("ours", trained).preset == "vlp16"
    assert IndexSpec(weights="ours").preset == "vlp16"  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=said):
        IndexSpec(weights="ours", preset="hdl64e")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="trained with preset 'vlp16', not the 'hdl64e'"):
        add_weights("theirs", trained, preset="hdl64e")
    # Pipeline models too.
    pipeline = tmp_path / "p.yaml"
    models = {"m": {"weights": str(trained), "preset": "hdl64e"}}
    pipeline.write_text(json.dumps({"index": {"sources": [str(tmp_path)], "out": "o",
                                              "models": models}}))  # fmt: skip
    with pytest.raises(ConfigError, match=said):
        load_pipeline(pipeline)
    models["m"]["force_preset"] = True  # type: ignore[assignment]
    pipeline.write_text(json.dumps({"index": {"sources": [str(tmp_path)], "out": "o",
                                              "models": models}}))  # fmt: skip
    assert load_pipeline(pipeline).index.models["m"].preset == "hdl64e"


def test_cvtnet_without_weights_is_refused_before_any_work(tmp_path: Path) -> None:
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    with pytest.raises(ConfigError, match=re.escape(NO_WEIGHTS)):
        index_logs([log], tmp_path / "idx", IndexSpec(preset="hdl64e"))
    assert not (tmp_path / "idx").exists()
    assert "--weights random" in NO_WEIGHTS and "cvtstream weights add NAME FILE" in NO_WEIGHTS
    assert "cvtstream train" in NO_WEIGHTS and "\n" not in NO_WEIGHTS
    # A pipeline says so before its synth and train stages run, naming the model...
    pipeline = tmp_path / "p.yaml"
    pipeline.write_text(f"index: {{sources: ['{log}'], out: o}}\n")
    with pytest.raises(ConfigError, match=r"index\.models\.cvtnet: CVTNet needs weights"):
        load_pipeline(pipeline)
    # ...but a model its train stage trains, and Scan Context, need none.
    pipeline.write_text(f"train: {{sessions: ['{log}'], out: m.pth.tar}}\n"
                        f"index: {{sources: ['{log}'], out: o, models: {{cvtnet: {{}}, "
                        "sc: {descriptor: scancontext}}}\n")  # fmt: skip
    assert set(load_pipeline(pipeline).index.models) == {"cvtnet", "sc"}


def test_a_random_cvtnet_is_asked_for_and_recorded_as_random(tmp_path: Path) -> None:
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    spec = IndexSpec(weights="random", preset="hdl64e", precision="fp32")
    assert spec.checkpoint is None
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        assert index_logs([log], tmp_path / "idx", spec).exit_code == 0
    (part,) = (tmp_path / "idx" / "descriptors").rglob("part-*.parquet")
    descriptor = part_metadata(part)["descriptor"]
    assert descriptor["random_init"] is True and descriptor["random_seed"] == 0
    assert descriptor["weights"] is None
    again = IndexSpec.of_index(tmp_path / "idx")  # Index.add re-indexes with this
    assert again.weights == "random" and again.preset == "hdl64e"


def test_the_pose_source_is_parsed_once_and_dumped_as_its_string() -> None:
    spec = IndexSpec(descriptor="scancontext", poses="topic:/odom")
    assert spec.poses == Topic("/odom")
    assert spec.model_dump()["poses"] == "topic:/odom"
    dumped = spec.model_dump(mode="json")
    assert dumped["poses"] == "topic:/odom"
    assert IndexSpec(**dumped) == spec  # what the Ray engine ships to its workers
    assert IndexSpec(descriptor="scancontext").poses == Auto()
    assert IndexSpec(descriptor="scancontext", poses=NoPoses()).poses == NoPoses()
    with pytest.raises(ConfigError, match="poses: pose source 'topic:'"):
        IndexSpec(descriptor="scancontext", poses="topic:")
    with pytest.raises(ConfigError, match="poses: pose source must be a string"):
        IndexSpec(descriptor="scancontext", poses=3)
