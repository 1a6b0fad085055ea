"""The vectoriser's entry points: JSON schema, CLI, daemon op, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from vector_helpers import draw

from daemon.ops import Job
from daemon.protocol import BadInput, TooLarge
from daemon.vector.cli import register
from daemon.vector.graph import (
    VectoriseError,
    VectorParams,
    masks_from_labels,
    vectorise,
    vectorise_masks,
)
from daemon.vector.ops import vectorise_op

T_SHAPE = [[(20.0, 30.0), (100.0, 30.0)], [(60.0, 30.0), (60.0, 100.0)]]
T_VERTS = [(20.0, 30.0), (100.0, 30.0), (60.0, 30.0), (60.0, 100.0)]


@pytest.fixture(scope="module")
def t_image() -> np.ndarray:
    img, _ = draw(T_SHAPE, T_VERTS, pen=3)
    return img


def run_cli(*argv: str) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="dhi")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_vector_json_schema_and_pixel_centres():
    img, labels = draw(T_SHAPE, T_VERTS, pen=3)
    g = vectorise_masks(img, masks_from_labels(labels), VectorParams())
    doc = json.loads(json.dumps(g.to_json()))
    assert set(doc) == {"width", "height", "vertices", "edges", "strokes"}
    assert (doc["width"], doc["height"]) == (128, 128)
    assert all(len(v) == 2 and all(isinstance(c, float) for c in v) for v in doc["vertices"])
    assert all(len(e) == 2 and all(isinstance(i, int) for i in e) for e in doc["edges"])
    assert all(len(p) == 2 for s in doc["strokes"] for p in s)
    # Pixel-centre convention: the T's ends come back where they were drawn (x = column).
    got = np.asarray(doc["vertices"])
    for x, y in [(20, 30), (100, 30), (60, 100)]:
        assert np.min(np.hypot(got[:, 0] - x, got[:, 1] - y)) < 1.0
    assert len(doc["strokes"]) == 2  # a T: two strokes (three odd ends + the junction)


def test_vector_cli_writes_every_output(tmp_path: Path, t_image: np.ndarray):
    src = tmp_path / "t.png"
    Image.fromarray(t_image).save(src)
    out = {k: tmp_path / f"o.{k}" for k in ("json", "svg")}
    rc = run_cli(
        "vectorise",
        str(src),
        "--json",
        str(out["json"]),
        "--svg",
        str(out["svg"]),
        "--bezier",
        "--masks",
        str(tmp_path / "m.png"),
        "--overlay",
        str(tmp_path / "ov.png"),
    )
    assert rc == 0
    doc = json.loads(out["json"].read_text())
    assert doc["width"] == 128 and len(doc["edges"]) >= 3
    svg = out["svg"].read_text()
    assert svg.startswith("<svg") and svg.count("<path") == len(doc["strokes"])
    assert Image.open(tmp_path / "m.png").size == (128, 128)
    assert Image.open(tmp_path / "ov.png").size == (256, 256)


def test_vector_cli_folder_mode(tmp_path: Path, t_image: np.ndarray):
    folder = tmp_path / "in"
    folder.mkdir()
    for k in range(2):
        Image.fromarray(t_image).save(folder / f"d{k}.png")
    (folder / "notes.txt").write_text("not an image")
    assert run_cli("vectorise", str(folder), "--json", str(tmp_path / "out")) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["d0.json", "d1.json"]


def test_vector_cli_gcode_uses_the_plot_writers(tmp_path: Path, t_image: np.ndarray):
    src = tmp_path / "t.png"
    Image.fromarray(t_image).save(src)
    from daemon.plot.profiles import list_profiles

    name = next(n for n, _, p in list_profiles() if getattr(p, "format", "") == "gcode")
    rc = run_cli("vectorise", str(src), "--gcode", str(tmp_path / "t.gcode"), "--profile", name)
    assert rc == 0
    text = (tmp_path / "t.gcode").read_text()
    assert "G1" in text or "G01" in text


def save(tmp_path: Path, name: str, im: Image.Image, **kw) -> Path:
    p = tmp_path / name
    im.save(p, **kw)
    return p


def test_vector_accepts_16bit_palette_and_cmyk(tmp_path: Path, t_image: np.ndarray, capsys):
    im = Image.fromarray(t_image)
    files = [
        save(tmp_path, "a16.png", Image.fromarray(t_image.astype(np.uint16) * 257)),
        save(tmp_path, "pal.png", im.convert("RGB").convert("P", palette=Image.ADAPTIVE)),
        save(tmp_path, "cmyk.jpg", im.convert("CMYK"), quality=95),
        save(tmp_path, "rgba.png", im.convert("RGBA")),
    ]
    for f in files:
        assert run_cli("vectorise", str(f), "--json", str(tmp_path / f"{f.stem}.json")) == 0, f
        assert len(json.loads((tmp_path / f"{f.stem}.json").read_text())["edges"]) >= 3


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: np.full((64, 64), 255, np.uint8), "blank"),
        (lambda: np.zeros((64, 64), np.uint8), "--invert"),
        (lambda: np.full((1, 1), 0, np.uint8), "at least 8x8"),
    ],
)
def test_vector_refuses_what_is_no_drawing(make, message):
    with pytest.raises(VectoriseError, match=message):
        vectorise(make())


def test_vector_warns_about_a_photo():
    rng = np.random.default_rng(1)
    photo = (rng.random((96, 96)) ** 0.5 * 255).astype(np.uint8)
    g = vectorise(photo, segmenter="classical")
    assert any("photo" in w for w in g.warnings)


def test_vector_cli_bad_files(tmp_path: Path, t_image: np.ndarray, capsys):
    good = save(tmp_path, "g.png", Image.fromarray(t_image))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(good.read_bytes()[:200])
    text = tmp_path / "text.png"
    text.write_text("hello, I am not a picture")
    huge = save(tmp_path, "huge.png", Image.new("1", (20000, 20000), 1))
    for f, msg in ((corrupt, "corrupt"), (text, "not an image"), (huge, "scale it down")):
        assert run_cli("vectorise", str(f), "--json", str(tmp_path / "x.json")) == 1
        assert msg in capsys.readouterr().err
    assert run_cli("vectorise", str(tmp_path / "missing.png"), "--json", "x.json") == 2
    assert run_cli("vectorise", str(good)) == 2  # no output named
    assert run_cli("vectorise", str(good), "--json", "x.json", "--tau", "7") == 2


def make_job(image: np.ndarray, **args) -> tuple[Job, list]:
    seen: list = []
    job = Job("t1", "vectorise", args, {"image": image}, emit_progress=lambda f, s: seen.append(s))
    return job, seen


def test_vector_op_in_process(t_image: np.ndarray):
    job, stages = make_job(np.dstack([t_image] * 3), masks=True, i_max=4)
    res = vectorise_op(job)
    assert {"width", "height", "vertices", "edges", "strokes", "info"} <= set(res.result)
    assert res.result["info"]["segmenter"] in ("seg", "classical")
    assert "segmenting" in stages and "vertices" in stages and "strokes" in stages
    assert any(s.startswith("edges ") and s.endswith("/4") for s in stages)
    ((name, masks),) = res.buffers
    assert name == "masks" and masks.shape == (128, 128, 3) and masks.dtype == np.float32


def test_vector_op_bad_input():
    with pytest.raises(BadInput, match="blank"):
        vectorise_op(make_job(np.full((64, 64, 1), 255, np.uint8))[0])
    with pytest.raises(BadInput, match="tau"):
        vectorise_op(make_job(np.full((64, 64, 1), 255, np.uint8), tau="high")[0])
    huge = np.broadcast_to(np.uint8(255), (20000, 20000, 1))  # no memory behind it
    with pytest.raises(TooLarge, match="scale it down"):
        vectorise_op(make_job(huge)[0])


def test_vector_op_through_the_daemon(daemon, t_image: np.ndarray):
    from daemon.client import Client, DHIError

    with Client(daemon.endpoint, timeout=60) as client:
        stages: list[str] = []
        reply = client.call(
            "vectorise",
            {"i_max": 3},
            buffers=[("image", t_image[:, :, None])],
            on_progress=lambda p: stages.append(p.stage),
        )
        assert len(reply.result["edges"]) >= 3
        assert "edges 3/3" in stages or "edges 1/3" in stages
        with pytest.raises(DHIError) as err:
            client.call("vectorise", {}, buffers=[("image", np.zeros((32, 32, 1), np.uint8))])
        assert err.value.code == "bad_input" and "--invert" in err.value.message
        # The daemon checked the shipped weights at start (the net itself runs in a worker).
        models = {m["name"]: m for m in client.call("info").result["models"]}
        assert models["seg"]["available"] is True and models["seg"]["sha256"]


def test_vector_a_strip_longer_than_opencv_can_remap(monkeypatch):
    """cv2.remap refuses images with a side of 32767 px or more, which a strip within the
    pixel limit can have: the edge test then samples with scipy, the same bilinear values."""
    from daemon.vector import edges

    rng = np.random.default_rng(0)
    p_edge = rng.random((64, 80)).astype(np.float32)
    p_vertex = rng.random((64, 80)).astype(np.float32)
    points = rng.uniform(2, 60, (12, 2)).astype(np.float32)
    pairs = np.array([(i, j) for i in range(12) for j in range(i + 1, 12)])
    radii = np.full(12, 3.0)
    eta, gap = edges.edge_response(p_edge, p_vertex, points, radii, pairs)
    monkeypatch.setattr(edges, "REMAP_MAX_SIDE", 16)  # take the scipy path on this image
    eta2, gap2 = edges.edge_response(p_edge, p_vertex, points, radii, pairs)
    assert np.allclose(eta, eta2, atol=2e-3) and np.allclose(gap, gap2, atol=0.5)
    monkeypatch.undo()

    strip = np.full((12, 33000), 255, np.uint8)
    strip[5:7, 40:32960] = 0
    g = vectorise(strip, segmenter="classical")
    assert len(g.vertices) == 2 and len(g.edges) == 1
    assert {round(float(x), -1) for x, _ in g.vertices} == {40.0, 32960.0}
