"""The inference wrapper: any image size, tiling, bad inputs, missing or corrupt weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from daemon import weights
from daemon.models.seg_unet import NetSpec, SegUNet
from daemon.vector import segment
from daemon.vector.segment import Segmenter, SegmentError
from daemon.weights import WeightsError, sha256_file


def write_weights(folder: Path, spec: NetSpec, name: str = "segtest") -> Path:
    torch.manual_seed(0)
    state = {
        k: v.half() if v.is_floating_point() else v for k, v in SegUNet(spec).state_dict().items()
    }
    pt = folder / f"{name}.pt"
    torch.save(state, pt)
    (folder / f"{name}.json").write_text(
        json.dumps({"net": spec.as_json(), "sha256": sha256_file(pt)})
    )
    return pt


@pytest.fixture
def small(tmp_path: Path) -> Segmenter:
    write_weights(tmp_path, NetSpec(5, 3, 2, 1, width=4, max_width=8))
    return Segmenter.load("segtest", weights_dir=tmp_path)


def test_predict_returns_probabilities_at_any_size(small: Segmenter) -> None:
    for h, w in [(1, 1), (37, 61), (64, 64)]:
        gray = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
        p = small.predict(gray)
        assert p.shape == (3, h, w) and p.dtype == np.float32
        assert np.allclose(p.sum(axis=0), 1.0, atol=1e-4)
    assert small.predict(np.full((20, 20, 1), 255, np.uint8)).shape == (3, 20, 20)


def test_tiled_prediction_matches_whole_image_inside_tiles(
    small: Segmenter, monkeypatch: pytest.MonkeyPatch
) -> None:
    gray = np.random.default_rng(1).integers(0, 256, (90, 130), dtype=np.uint8)
    whole = small.predict(gray)
    monkeypatch.setattr(segment, "TILE", 64)
    monkeypatch.setattr(segment, "TILE_MARGIN", 16)
    tiled = small.predict(gray)
    assert tiled.shape == whole.shape
    # The small net's receptive field is within the margin: tiles agree away from the padding.
    assert np.abs(tiled - whole)[:, 8:-8, 8:-8].max() < 0.05


def test_onnx_runtime_matches_eager_torch(
    small: Segmenter, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # The daemon runs the net on ONNX Runtime; its probabilities must be torch's.
    monkeypatch.setenv("DHI_CACHE_DIR", str(tmp_path / "cache"))
    small.session = None
    small.pick_backend()
    assert small.backend == "onnxruntime" and small.session is not None
    assert list((tmp_path / "cache").glob("segtest-*.onnx"))
    gray = np.random.default_rng(1).integers(0, 256, (45, 70), dtype=np.uint8)
    via_onnx = small.predict(gray)
    session, small.session = small.session, None
    np.testing.assert_allclose(via_onnx, small.predict(gray), atol=1e-5)
    small.session = session


def test_backend_torch_is_kept_when_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DHI_SEG_BACKEND", "torch")
    write_weights(tmp_path, NetSpec(5, 3, 2, 1, width=4, max_width=8))
    seg = Segmenter.load("segtest", weights_dir=tmp_path)
    assert seg.backend == "torch" and seg.session is None


def test_bad_images_are_refused_by_name(small: Segmenter) -> None:
    with pytest.raises(SegmentError, match="uint8"):
        small.predict(np.zeros((8, 8), np.float32))
    with pytest.raises(SegmentError, match="one grey channel"):
        small.predict(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SegmentError, match="empty"):
        small.predict(np.zeros((0, 8), np.uint8))
    with pytest.raises(SegmentError, match="numpy array"):
        small.predict([[0]])


def test_missing_and_corrupt_weights_are_recorded_unavailable(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="cannot be used"):
        Segmenter.load("nothere", weights_dir=tmp_path)
    pt = write_weights(tmp_path, NetSpec(5, 3, 2, 1, width=4, max_width=8), "broken")
    pt.write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="sha256|corrupt"):
        Segmenter.load("broken", weights_dir=tmp_path)
    status = {s.name: s for s in weights.statuses()}
    assert not status["broken"].available and status["broken"].reason
    # A card whose net description is impossible is a clear error too.
    write_weights(tmp_path, NetSpec(5, 3, 2, 1, width=4, max_width=8), "badnet")
    card = json.loads((tmp_path / "badnet.json").read_text())
    card["net"]["k1"] = 4
    (tmp_path / "badnet.json").write_text(json.dumps(card))
    with pytest.raises(WeightsError, match="odd kernels"):
        Segmenter.load("badnet", weights_dir=tmp_path)


def test_load_default_returns_none_when_weights_are_missing(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(segment, "_DEFAULT", None)
    assert segment.load_default("seg") is None
    status = {s.name: s for s in weights.statuses()}
    assert status["seg"].available is False and "missing" in status["seg"].reason


def test_shipped_weights_load_and_segment_held_out_drawings() -> None:
    from training.lines.sample import make_sample
    from training.seg.metrics import SegScore

    seg = Segmenter.load("seg")
    assert seg.card["sha256"] == sha256_file(weights.WEIGHTS_DIR / "seg.pt")
    score = SegScore()
    for source in ("hershey", "kanjivg", "doodle"):
        s = make_sample(source, "test", 11)
        score.add(seg.predict(s.image).argmax(axis=0), s.labels)
    # A floor well under the card's measured test mIoU: catches a broken export or input convention.
    assert score.summary()["miou"] > 0.7


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        (None, None),  # no calibration: the graph stage's default
        ({"vertex_threshold": 0.55}, 0.55),
        ({"vertex_threshold": 1.5}, None),  # hand-edited nonsense is ignored, not fatal
        ({"vertex_threshold": "high"}, None),
        ({"vertex_threshold": True}, None),
        ("0.55", None),
    ],
)
def test_the_card_s_vertex_threshold_is_read_and_checked(
    tmp_path: Path, graph: object, expected: float | None, caplog: pytest.LogCaptureFixture
) -> None:
    write_weights(tmp_path, NetSpec(5, 3, 2, 1, width=4, max_width=8))
    card = json.loads((tmp_path / "segtest.json").read_text())
    if graph is not None:
        card["graph"] = graph
    (tmp_path / "segtest.json").write_text(json.dumps(card))
    seg = Segmenter.load("segtest", weights_dir=tmp_path)
    assert seg.vertex_threshold == expected
    bad = graph is not None and expected is None and isinstance(graph, dict)
    assert ("ignoring segtest.json graph.vertex_threshold" in caplog.text) == bad
