"""Training: the loss by hand, tuples from poses, a short run that checkpoints and resumes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from cvtstream.errors import ConfigError
from cvtstream.models import load_model
from cvtstream.projection import preset
from cvtstream.training.data import ScanCache, build_cache
from cvtstream.training.step import tuple_loss
from cvtstream.training.trainer import TrainConfig, _validate, train
from cvtstream.training.tuples import TupleSampler, overlap
from tests.conftest import run_cli


def test_the_loss_is_the_paper_s() -> None:
    q = torch.tensor([0.0, 0.0])
    pos = torch.tensor([[1.0, 0.0], [0.0, 2.0]])  # squared distances 1 and 4: the hardest is 4
    neg = torch.tensor([[2.0, 0.0], [3.0, 0.0], [0.0, 0.5]])  # 4, 9, 0.25
    # sum over negatives of max(0, 0.5 + 4 - d_neg): 0.5 + 0 + 4.25
    assert float(tuple_loss(q, pos, neg, margin=0.5)) == pytest.approx(4.75)


def test_overlap_counts_pixels_whose_ranges_agree() -> None:
    a = np.array([[5.0, 10.0, -1.0, 20.0]])
    b = np.array([[5.5, 12.0, 3.0, 20.1]])
    assert overlap(a, b) == pytest.approx(2 / 3)  # the empty pixel (-1) does not count


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory, training_fleet: Path):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("cache") / "c"
    return build_cache([training_fleet / "00-base.mcap"], out, preset("vlp16"))


@pytest.mark.ci  # slow and narrow: run by .ci/run (make test-ci), not make test
def test_validation_embeds_a_copy_alike_on_either_runtime_and_caches_nothing(
    cache: ScanCache, tmp_path: Path, training_fleet: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cvtstream.models.cvtnet import CVTNet

    monkeypatch.setenv("CVTSTREAM_CACHE", str(tmp_path / "model-cache"))
    pytest.importorskip("openvino")
    val = build_cache([training_fleet / "01-reverse.mcap"], tmp_path / "v", preset("vlp16"))
    torch.manual_seed(3)
    net = CVTNet().train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    config = TrainConfig(sessions=[training_fleet / "00-base.mcap"], out=tmp_path / "m.pth.tar",
                         precision="fp32", backend="torch")  # fmt: skip
    on_torch, descriptors = _validate(net, cache, val, 15.0, config)
    on_openvino, _ = _validate(
        net, cache, val, 15.0, config.model_copy(update={"backend": "openvino"})
    )
    assert on_torch is not None and on_torch == on_openvino
    assert descriptors.shape == (len(cache), 768)  # the training scans', for hard mining
    # the network in training is left as it was: fp32, train mode, the same weights
    assert net.training and all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    # weights that change every epoch are converted in memory, not into the model cache
    assert not list((tmp_path / "model-cache").glob("openvino/cvtnet-*"))


def test_the_cache_holds_every_scan_and_is_reused(  # type: ignore[no-untyped-def]
    cache, tmp_path: Path, training_fleet: Path
) -> None:
    assert len(cache) == 18 and cache.images.shape == (18, 10, 32, 900)
    assert cache.images.dtype == np.float16
    assert np.isfinite(cache.position).all() and set(cache.session.tolist()) == {"00-base"}


@pytest.mark.parametrize("labels", ["distance", "overlap"])
def test_tuples_hold_positives_near_and_negatives_far(cache, labels: str) -> None:  # type: ignore[no-untyped-def]
    sampler = TupleSampler(cache, positive_m=5.0, negative_m=20.0, labels=labels)  # type: ignore[arg-type]
    anchors = sampler.anchors(every=3)
    assert anchors
    for i in anchors:
        q, pos, neg = sampler.tuple(i)

        def gap(j: int, q: int = q) -> float:
            return float(np.linalg.norm(cache.position[j] - cache.position[q]))

        far = int((np.linalg.norm(cache.position - cache.position[q], axis=1) > 20.0).sum())
        assert q == i and i not in pos and 1 <= len(pos) <= 6 and len(neg) == min(6, far)
        assert len(set(neg)) == len(neg) and all(gap(j) > 20.0 for j in neg)
        if labels == "distance":
            assert all(gap(j) <= 5.0 for j in pos)


def test_a_short_run_checkpoints_in_the_released_format_and_resumes(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    out = tmp_path / "model.pth.tar"
    config = TrainConfig(
        sessions=[training_fleet / "00-base.mcap"], val=[validation_log], out=out,
        epochs=1, preset="vlp16", anchors_every=10, max_steps=2, precision="fp32", positives=2,
        negatives=2, positive_m=3.0, negative_m=8.0,
    )  # fmt: skip
    first = train(config)
    start, epoch = first.history
    assert first.epochs_run == 1 and start["epoch"] == 0 and start["loss"] is None
    # The start is validated too, and epoch 1 is the best only if it beats it.
    assert first.best_epoch == (1 if epoch["recall_at_1"] > start["recall_at_1"] else 0)
    assert first.best_recall == max(start["recall_at_1"], epoch["recall_at_1"])
    model = load_model(out, precision="fp32")  # the released strict load accepts it
    assert model.metadata["epoch"] == first.best_epoch and not model.random_init
    payload = torch.load(out.with_name(out.name + ".last"), weights_only=True)
    assert set(payload) >= {"epoch", "state_dict", "optimizer"}
    before = {k: v.clone() for k, v in payload["state_dict"].items()}
    again = train(config.model_copy(update={"epochs": 2}))
    assert again.epochs_run == 1 and again.history[0]["epoch"] == 2  # resumed, not restarted
    after = torch.load(out.with_name(out.name + ".last"), weights_only=True)["state_dict"]
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it learned something
    with pytest.raises(ConfigError, match=r"cannot resume, .*\(lr: 5e-06 then, 0\.001 now\)"):
        train(config.model_copy(update={"epochs": 3, "lr": 1e-3}))  # not silently mixed
    # the validation runtime is not a training setting: another one resumes
    third = train(config.model_copy(update={"epochs": 3, "backend": "torch"}))
    assert third.epochs_run == 1 and third.history[0]["epoch"] == 3


def test_validation_without_a_true_match_keeps_the_latest(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    out = tmp_path / "m.pth.tar"
    config = TrainConfig(sessions=[training_fleet / "00-base.mcap"],
                         val=[validation_log], out=out, epochs=1, preset="vlp16",
                         anchors_every=10, max_steps=1, precision="fp32", positives=2, negatives=2,
                         val_radius_m=0.001)  # fmt: skip
    done = train(config)  # no lane scan lies within 1 mm of a training scan: nothing to measure
    assert [r["recall_at_1"] for r in done.history] == [None, None]
    assert done.best_epoch == 1 and torch.load(out, weights_only=True)["epoch"] == 1


def test_no_positives_is_a_clear_error(tmp_path: Path, training_fleet: Path) -> None:
    config = TrainConfig(sessions=[training_fleet / "00-base.mcap"], out=tmp_path / "m.pth.tar",
                         preset="vlp16", positive_m=0.01, epochs=1)  # fmt: skip
    with pytest.raises(ConfigError, match=r"no scan has another within 0\.01 m"):
        train(config)


def test_train_on_the_command_line(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    out = tmp_path / "cli.pth.tar"
    log = str(training_fleet / "00-base.mcap")
    run = ["train", "--sessions", log, "--out", str(out)]
    run += ["--epochs", "1", "--preset", "vlp16", "--anchors-every", "15", "--max-steps", "1"]
    run += ["--precision", "fp32", "--augment", "--val", str(validation_log)]
    done = run_cli(*run)
    assert done.returncode == 0, done.stderr
    assert "start: Recall@1" in done.stdout and "epoch 1: loss" in done.stdout and out.exists()
    assert re.search(r"best: (epoch 1|the start: no epoch beat it) \(Recall@1", done.stdout)
    # augmented: the points were cached beside the projections, and the checkpoint says so
    assert out.with_name(out.name + ".train-cache.xyz").stat().st_size > 0
    settings = torch.load(out.with_name(out.name + ".last"), weights_only=True)["optimizer"]
    assert settings["cvtstream_settings"]["augment"]["dropout"] == 0.2
    bad = run_cli("train", "--sessions", "x.mcap", "--out", out, "--labels", "vibes")
    assert bad.returncode == 2 and "labels" in bad.stderr


def test_training_runs_on_the_real_kitti_sessions(tmp_path: Path) -> None:
    from tests.conftest import shared_path

    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    b = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    out = tmp_path / "kitti.pth.tar"
    config = TrainConfig(sessions=[a], val=[b], out=out, epochs=1, preset="hdl64e",
                         anchors_every=1, max_steps=1, precision="fp32")  # fmt: skip
    result = train(config)
    # Session A's frames 0/5, 94/95 and 198/199 are each other's positives; B's one scan
    # (frame 4501) has frame 52 within 15 m.
    assert result.epochs_run == 1 and result.history[0]["recall_at_1"] in (0.0, 1.0)
    assert load_model(out, precision="fp32").metadata["epoch"] == result.best_epoch


def _log(path: Path, poses: list[np.ndarray] | None, count: int = 2) -> Path:
    """A log of ``count`` small scans, posed by ``poses`` (world_from_sensor) or not at all."""
    from cvtstream.sources.session_writer import SessionWriter

    rng = np.random.default_rng(0)
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as w:
        for k in range(count):
            points = rng.uniform(-20, 20, (2000, 4)).astype(np.float32)
            w.write_scan(
                1_772_438_400 * 10**9 + k * 10**8, points, None if poses is None else poses[k]
            )
    return path


def test_a_session_without_poses_is_refused_in_one_line(
    tmp_path: Path, training_fleet: Path
) -> None:
    blind = _log(tmp_path / "blind.mcap", None)
    with pytest.raises(
        ConfigError, match=r"training sessions without poses: blind \(2 scans, none posed\)"
    ) as err:
        build_cache([training_fleet / "00-base.mcap", blind], tmp_path / "c", preset("vlp16"))
    assert "\n" not in str(err.value)
    assert not (tmp_path / "c.f16").exists()  # nothing half-written left behind


def test_sessions_that_give_no_positives_are_named(tmp_path: Path, training_fleet: Path) -> None:
    far = [np.eye(4), np.eye(4)]
    far[0][:3, 3], far[1][:3, 3] = (5000.0, 0.0, 0.0), (5100.0, 0.0, 0.0)  # 100 m apart
    lonely = _log(tmp_path / "lonely.mcap", far)
    config = TrainConfig(sessions=[training_fleet / "00-base.mcap", lonely],
                         out=tmp_path / "m.pth.tar", preset="vlp16", epochs=1, max_steps=1,
                         precision="fp32")  # fmt: skip
    assert train(config).without_positives == ["lonely"]
    only = config.model_copy(update={"sessions": [lonely], "out": tmp_path / "o.pth.tar"})
    with pytest.raises(ConfigError, match=r"give no positives \(lonely\)"):
        train(only)


@pytest.mark.ci  # slow and narrow: run by .ci/run (make test-ci), not make test
def test_patience_stops_by_validation_and_the_checkpoint_records_the_schedule(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    out = tmp_path / "model.pth.tar"
    # A learning rate too small to change Recall@1: no epoch beats the start, which stays
    # the best, and patience 1 stops after the first epoch.
    config = TrainConfig(
        sessions=[training_fleet / "00-base.mcap"], val=[validation_log], out=out,
        epochs=3, preset="vlp16", anchors_every=10, max_steps=1, precision="fp32", positives=2,
        negatives=2, lr=1e-12, patience=1,
    )  # fmt: skip
    done = train(config)
    assert done.stopped_early and done.epochs_run == 1 and done.best_epoch == 0
    assert done.history[0]["recall_at_1"] == done.history[1]["recall_at_1"] == done.best_recall
    saved = torch.load(out, weights_only=True)
    best = saved["cvtstream"]["training"]
    assert saved["epoch"] == 0 and best["best_epoch"] == 0 and best["lr"] == 1e-12
    assert best["lr_gamma"] == 0.9 and best["patience"] == 1 and not best["stopped_early"]
    last = torch.load(out.with_name(out.name + ".last"), weights_only=True)
    assert last["epoch"] == 1 and last["cvtstream"]["training"]["stopped_early"]
    again = train(config)  # an ended run stays ended: a pipeline re-run changes nothing
    assert again.epochs_run == 0 and again.stopped_early and not again.history
    more = train(config.model_copy(update={"patience": None}))  # without patience it goes on
    assert more.epochs_run == 2 and not more.stopped_early and more.best_epoch == 0
    with pytest.raises(ConfigError, match="patience stops by validation"):
        TrainConfig(sessions=[training_fleet / "00-base.mcap"], out=out, patience=1)


def test_hard_negatives_are_the_nearest_far_scans_in_descriptor_space(cache) -> None:  # type: ignore[no-untyped-def]
    from cvtstream.errors import InvalidArgumentError

    sampler = TupleSampler(cache, positive_m=3.0, negative_m=8.0, negatives=6)
    q = sampler.anchors()[0]
    far = np.flatnonzero(np.linalg.norm(cache.position - cache.position[q], axis=1) > 8.0)
    assert len(far) >= 6
    descriptors = np.ones((len(cache), 4), np.float32)
    descriptors[q] = 0.0
    chosen = far[[-1, -2, 0]]  # three far scans made to look like the query, nearest first
    descriptors[chosen] = np.array([[0.01], [0.02], [0.03]], np.float32)
    sampler.refresh(descriptors)
    _, _, negatives = sampler.tuple(q)
    assert negatives[:3] == chosen.tolist() and len(set(negatives)) == 6
    assert all(np.linalg.norm(cache.position[j] - cache.position[q]) > 8.0 for j in negatives)
    with pytest.raises(InvalidArgumentError, match="3 descriptors for 18 scans"):
        sampler.refresh(descriptors[:3])


def test_hard_mining_refreshes_every_epoch_from_the_validation_embedding(
    tmp_path: Path, training_fleet: Path, validation_log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    refreshed: list[np.ndarray] = []
    original = TupleSampler.refresh

    def spy(self: TupleSampler, descriptors: np.ndarray) -> None:
        refreshed.append(descriptors)
        original(self, descriptors)

    monkeypatch.setattr(TupleSampler, "refresh", spy)
    config = TrainConfig(sessions=[training_fleet / "00-base.mcap"],
                         val=[validation_log], out=tmp_path / "m.pth.tar",
                         preset="vlp16", epochs=2, anchors_every=10, max_steps=2,
                         precision="fp32", positives=2, negatives=2, mining="hard",
                         positive_m=3.0, negative_m=8.0, lr=1e-3)  # fmt: skip
    done = train(config)
    assert done.history[1]["loss"] > 0  # epoch 1 had a gradient
    # Each epoch's negatives come from the embedding validation made of the weights it
    # starts with (the start's, then epoch 1's), not from a second embedding.
    assert len(refreshed) == 2 and all(d.shape == (18, 768) for d in refreshed)
    assert not np.array_equal(refreshed[0], refreshed[1])  # epoch 1 changed the weights
    assert all(r["mining_seconds"] < 0.05 for r in done.history)
    # A resumed run has no embedding of its start yet: it makes one.
    resumed = train(config.model_copy(update={"epochs": 3}))
    assert resumed.history[0]["epoch"] == 3 and resumed.history[0]["mining_seconds"] > 0
    assert len(refreshed) == 3
    plain = train(config.model_copy(update={"mining": "random", "out": tmp_path / "r.pth.tar",
                                            "val": [], "epochs": 1}))  # fmt: skip
    assert plain.history[0]["mining_seconds"] < 0.01 and len(refreshed) == 3


def test_a_trained_checkpoint_carries_its_projection_and_provenance_into_index(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    from cvtstream import __version__
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs
    from tests.conftest import shared_path

    out = tmp_path / "model.pth.tar"
    base, lane = training_fleet / "00-base.mcap", validation_log
    config = TrainConfig(sessions=[base], val=[lane], out=out, epochs=1, preset="vlp16",
                         anchors_every=10, max_steps=1, precision="fp32", positives=2,
                         negatives=2)  # fmt: skip
    done = train(config)
    for path in (out, out.with_name(out.name + ".last")):
        block = torch.load(path, weights_only=True)["cvtstream"]  # as the strict loader reads
        projection, training = block["projection"], block["training"]
        assert projection["preset"] == "vlp16"
        assert projection["config"] == preset("vlp16").model_dump(mode="json")
        assert projection["sensor"]["preset"] == "vlp16"  # measured on the training scans
        assert training["sessions"] == [str(base.resolve())]
        assert training["val"] == [str(lane.resolve())] and training["epochs"] == 1
        assert training["best_recall_at_1"] == done.best_recall and block["version"] == __version__
    best = torch.load(out, weights_only=True)["cvtstream"]["training"]
    assert best["recall_at_1"] == done.best_recall
    assert load_model(out, precision="fp32").metadata["epoch"] == done.best_epoch
    spec = IndexSpec(weights=out, precision="fp32")  # no preset given: the checkpoint's
    assert spec.preset == "vlp16"
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    assert index_logs([log], tmp_path / "idx", spec).exit_code == 0
    made = json.loads((tmp_path / "idx" / "index.json").read_text())
    assert made["projection"]["preset"] == "vlp16"
    assert IndexSpec.of_index(tmp_path / "idx").preset == "vlp16"  # and a resume keeps it
    assert index_logs([log], tmp_path / "idx", spec).already_done == 1
