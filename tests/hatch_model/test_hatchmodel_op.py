"""The daemon's `hatch` op over the real protocol, its bad inputs, and missing/corrupt weights."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from daemon_harness import start_daemon, stop_daemon

from daemon.client import Client, DHIError
from daemon.weights import WEIGHTS_DIR

HAVE_WEIGHTS = (WEIGHTS_DIR / "hatch_dm.pt").exists()
needs_weights = pytest.mark.skipif(not HAVE_WEIGHTS, reason="daemon/weights/hatch_dm.pt not built")


def contour(h: int, w: int, channels: int = 1) -> np.ndarray:
    grey = np.full((h, w), 255, np.uint8)
    cv2.rectangle(grey, (w // 3, h // 3), (2 * w // 3, 2 * h // 3), 0, 2)
    if channels == 1:
        return grey[:, :, None]
    if channels == 3:
        return np.repeat(grey[:, :, None], 3, axis=2)
    rgba = np.zeros((h, w, 4), np.uint8)  # black lines on a transparent layer
    rgba[:, :, 3] = 255 - grey
    return rgba


def call(endpoint: str, args: dict, buffers: list) -> tuple[dict, dict]:
    with Client(endpoint, timeout=60) as c:
        reply = c.call("hatch", args, buffers=buffers)
    return reply.result, dict(reply.buffers)


def error_of(endpoint: str, args: dict, buffers: list) -> DHIError:
    with pytest.raises(DHIError) as err:
        call(endpoint, args, buffers)
    return err.value


LIGHT = {"azimuth": 135.0, "elevation": 40.0}


@needs_weights
@pytest.mark.parametrize("shape", [(128, 128, 1), (123, 457, 1), (300, 200, 4), (64, 96, 3)])
def test_hatchmodel_op_round_trip_keeps_the_size(daemon, shape: tuple[int, int, int]) -> None:
    h, w, c = shape
    result, out = call(daemon.endpoint, {**LIGHT, "seed": 2}, [("image", contour(h, w, c))])
    layer = np.asarray(out["layer"])
    assert layer.shape == (h, w, 4) and layer.dtype == np.uint8
    # no variant asked for: the best shipped one (SP, which ships in the repo) hatches
    assert result["width"] == w and result["height"] == h and result["variant"] == "sp"
    assert layer[:, :, 3].any()  # some hatching ink


@needs_weights
def test_hatchmodel_op_empty_canvas_and_seed(daemon) -> None:
    result, out = call(daemon.endpoint, LIGHT, [("image", np.full((40, 50, 1), 255, np.uint8))])
    assert result["empty"] is True and not np.asarray(out["layer"]).any()
    img = contour(128, 128)
    a = np.asarray(call(daemon.endpoint, {**LIGHT, "seed": 7}, [("image", img)])[1]["layer"])
    b = np.asarray(call(daemon.endpoint, {**LIGHT, "seed": 7}, [("image", img)])[1]["layer"])
    # a seed reproduces its hatching (torch and ONNX Runtime agree to rounding)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


@needs_weights
def test_hatchmodel_op_texture_buffers(daemon) -> None:
    from daemon.hatch.tam import load_texture_set

    tex = load_texture_set("diagonal")
    bufs = [
        (f"tex_{n}", tex[i][:, :, None]) for i, n in enumerate(("high", "mid", "shade", "shadow"))
    ]
    result, _ = call(daemon.endpoint, LIGHT, [("image", contour(96, 96)), *bufs])
    assert result["texture"] == "buffers"
    err = error_of(daemon.endpoint, LIGHT, [("image", contour(96, 96)), *bufs[:3]])
    assert err.code == "bad_input" and "tex_shadow" in err.message
    odd = [*bufs[:3], ("tex_shadow", tex[3][:100, :, None])]
    err = error_of(daemon.endpoint, LIGHT, [("image", contour(96, 96)), *odd])
    assert "same size" in err.message


@needs_weights
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        ({"azimuth": 10, "elevation": 95}, "elevation must be in [0, 90]"),
        ({"azimuth": 10, "elevation": -1}, "elevation must be in [0, 90]"),
        ({"azimuth": 10}, '"elevation" is required'),
        ({"azimuth": "north", "elevation": 10}, "number of degrees"),
        ({**LIGHT, "texture": "no-such-set"}, 'unknown texture "no-such-set"'),
        ({**LIGHT, "variant": "xx"}, '"variant" must be one of'),
        ({**LIGHT, "variant": "se"}, "not shipped"),
        ({**LIGHT, "seed": -3}, '"seed" must be in'),
        ({**LIGHT, "resolution": 10}, '"resolution" must be in'),
    ],
)
def test_hatchmodel_op_bad_arguments(daemon, args: dict, needle: str) -> None:
    err = error_of(daemon.endpoint, args, [("image", contour(64, 64))])
    assert err.code == "bad_input" and needle in err.message


def test_hatchmodel_op_nan_angles_in_process() -> None:
    # JSON has no NaN, so a client cannot send one over the protocol; the handler refuses it too.
    from daemon.hatch.ops import parse_light
    from daemon.protocol import BadInput

    for args in ({"azimuth": math.nan, "elevation": 10}, {"azimuth": 1, "elevation": math.inf}):
        with pytest.raises(BadInput, match="finite"):
            parse_light(args)


def test_hatchmodel_op_too_large_in_process() -> None:
    import daemon.hatch.ops as hatch_ops
    from daemon.ops import Job
    from daemon.protocol import TooLarge

    big = np.zeros((4100, 4100, 1), np.uint8)
    with pytest.raises(TooLarge, match="hatching limit"):
        hatch_ops.hatch(Job("t", "hatch", dict(LIGHT), {"image": big}))


@pytest.mark.slow  # two daemon start-ups
def test_hatchmodel_missing_and_corrupt_weights_leave_the_daemon_up(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    d = start_daemon(tmp_path, env={"DHI_WEIGHTS_DIR": str(empty)})
    try:
        with Client(d.endpoint) as c:
            models = {m["name"]: m for m in c.info()["models"]}
        assert models["hatch_dm"]["available"] is False
        assert "no weights" in models["hatch_dm"]["reason"]
        err = error_of(d.endpoint, LIGHT, [("image", contour(64, 64))])
        assert err.code == "bad_input" and "unavailable" in err.message
    finally:
        stop_daemon(d)
    if not HAVE_WEIGHTS:
        return
    bad = tmp_path / "corrupt"
    bad.mkdir()
    shutil.copy(WEIGHTS_DIR / "hatch_dm.json", bad)
    data = (WEIGHTS_DIR / "hatch_dm.pt").read_bytes()
    (bad / "hatch_dm.pt").write_bytes(data[: len(data) // 2])  # a truncated download
    d = start_daemon(tmp_path, env={"DHI_WEIGHTS_DIR": str(bad)})
    try:
        with Client(d.endpoint) as c:
            models = {m["name"]: m for m in c.info()["models"]}
        assert models["hatch_dm"]["available"] is False
        assert "corrupt" in models["hatch_dm"]["reason"]
        assert c is not None and d.alive()
    finally:
        stop_daemon(d)


def test_hatchmodel_cli_bad_inputs(tmp_path: Path, capsys) -> None:
    from daemon.cli import main

    src = tmp_path / "in.png"
    cv2.imwrite(str(src), contour(64, 64)[:, :, 0])
    assert main(["hatch", str(src), "--light", "10", "-o", str(tmp_path / "o.png")]) == 2
    assert "AZIMUTH,ELEVATION" in capsys.readouterr().err
    folder = tmp_path / "tex"
    folder.mkdir()
    for i in range(3):  # one tone short
        cv2.imwrite(str(folder / f"tone{i + 1}.png"), np.full((64, 64), 200, np.uint8))
    rc = main(["hatch", str(src), "--light", "10,20", "--texture", str(folder), "-o", "x.png"])
    assert rc == 2 and "texture folder" in capsys.readouterr().err
    rc = main(["hatch", str(tmp_path / "nope.png"), "--light", "10,20", "-o", "x.png"])
    assert rc == 2 and "no such file" in capsys.readouterr().err
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    rc = main(["hatch", str(src), "--light", "10,20", "-o", str(blocker / "o.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot write" in err and "choose another -o" in err
    assert "Traceback" not in err


@needs_weights
def test_hatchmodel_cli_writes_layer_composite_and_folders(tmp_path: Path) -> None:
    from daemon.cli import main
    from daemon.imageio import load_image

    src = tmp_path / "in"
    src.mkdir()
    for n, (h, w) in enumerate(((90, 120), (64, 64))):
        cv2.imwrite(str(src / f"d{n}.png"), contour(h, w)[:, :, 0])
    out = tmp_path / "o.png"
    assert (
        main(["hatch", str(src / "d0.png"), "--light", "45,30", "-o", str(out), "--composite"]) == 0
    )
    assert load_image(out).shape == (90, 120, 4)
    assert load_image(tmp_path / "o-composite.png").shape[:2] == (90, 120)
    assert main(["hatch", str(src), "--light", "45,30", "-o", str(tmp_path / "outs")]) == 0
    assert sorted(p.name for p in (tmp_path / "outs").iterdir()) == ["d0.png", "d1.png"]


@needs_weights
def test_hatchmodel_cli_warns_about_a_canvas_mostly_inked(tmp_path: Path, capsys) -> None:
    from daemon.cli import main

    src = tmp_path / "dark.png"
    cv2.imwrite(str(src), 255 - contour(64, 64)[:, :, 0])  # light lines on a dark page
    assert main(["hatch", str(src), "--light", "45,30", "-o", str(tmp_path / "o.png")]) == 0
    assert "invert the layer" in capsys.readouterr().err
    cv2.imwrite(str(src), contour(64, 64)[:, :, 0])
    assert main(["hatch", str(src), "--light", "45,30", "-o", str(tmp_path / "o.png")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_hatchmodel_default_variant_is_sp_else_dm(monkeypatch) -> None:
    """SP when it is loaded, DM when SP is missing or broken; the plug-in, the applet and the
    shared settings start from the same first choice."""
    from daemon.hatch import ops as hatch_ops
    from daemon.settings_ops import DEFAULTS

    loaded = object.__new__(hatch_ops.HatchModel)
    monkeypatch.setattr(hatch_ops, "MODELS", {"dm": loaded, "sp": loaded})
    assert hatch_ops.default_variant() == "sp"
    monkeypatch.setattr(hatch_ops, "MODELS", {"dm": loaded, "sp": "weights corrupt"})
    assert hatch_ops.default_variant() == "dm"
    monkeypatch.setattr(hatch_ops, "MODELS", {"dm": loaded})
    assert hatch_ops.default_variant() == "dm"
    first = hatch_ops.PREFERRED_VARIANTS[0]
    assert DEFAULTS["variant"] == first
    plugin = (Path(__file__).parents[2] / "gimp_plugin" / "dhi" / "dhi.py").read_text()
    assert f'DEFAULT_VARIANT = "{first}"' in plugin
    applet = (Path(__file__).parents[2] / "tk_applet" / "app.py").read_text()
    assert f'self.variant = "{first}"' in applet
