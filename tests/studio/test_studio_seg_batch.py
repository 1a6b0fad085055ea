"""`vectorise` batching through a real daemon: concurrent clients whose drawings pad to the
same net input size share one forward pass in the worker process, each gets the graph it
gets alone, and a bad request in the batch gets its own error."""

from __future__ import annotations

import numpy as np
import pytest
from studio_harness import concurrent_calls

from daemon import weights
from daemon.client import Client, DHIError
from daemon.imageio import load_image

pytestmark = pytest.mark.skipif(
    not (weights.WEIGHTS_DIR / "seg.pt").exists(), reason="no seg weights"
)
SAMPLES = weights.WEIGHTS_DIR.parents[1] / "samples" / "lines"
ARGS = {"i_max": 4}


@pytest.fixture(scope="module")
def segd(tmp_path_factory):
    """A daemon with one worker process, batching on, waiting long enough to fill a batch."""
    from daemon_harness import start_daemon, stop_daemon

    d = start_daemon(
        tmp_path_factory.mktemp("segd"),
        *("--workers", "2", "--procs", "1", "--max-batch", "8", "--max-wait-ms", "150"),
    )
    yield d
    stop_daemon(d)


def crop(name: str, h: int, w: int, y: int = 0, x: int = 0) -> np.ndarray:
    img = load_image(SAMPLES / name)
    return np.ascontiguousarray(img[y : y + h, x : x + w])


def graph_of(result: dict) -> dict:
    """The documented graph JSON, without `info` (timings and the batch size differ)."""
    return {k: v for k, v in result.items() if k != "info"}


def test_batched_vectorise_equals_unbatched(segd):
    # 128x128, 120x128 and 128x116 crops all pad to the net's 128x128 input: one batch.
    jobs: dict[int, tuple[dict, np.ndarray]] = {
        0: (ARGS, crop("kanjivg_5_pen8.png", 128, 128, 128, 128)),
        1: ({**ARGS, "masks": True}, crop("hershey_6_pen4.png", 128, 128, 192, 192)),
        2: (ARGS, crop("doodle_7_pen8.png", 120, 128, 128, 128)),
        3: (ARGS, crop("kanjivg_2_pen4.png", 128, 116, 160, 160)),
        4: ({**ARGS, "tolerance": 1.0}, crop("hershey_3_pen2.png", 128, 128, 192, 192)),
    }
    jobs[9] = (ARGS, np.full((128, 128, 1), 255, np.uint8))  # a blank page: bad input
    with Client(segd.endpoint, timeout=180) as c:  # the worker loads the net once, first
        c.call("vectorise", ARGS, [("image", jobs[0][1])])
    got = concurrent_calls(
        segd.endpoint,
        "vectorise",
        jobs,
        180,
        lambda r: (r.result, {n: np.asarray(b).copy() for n, b in r.buffers.items()}),
    )
    assert isinstance(got[9], DHIError) and got[9].code == "bad_input", got[9]
    assert "blank" in got[9].message
    batched = {k: v for k, v in got.items() if k != 9}
    assert all(isinstance(v, tuple) for v in batched.values()), batched
    assert max(r["info"]["batch"] for r, _ in batched.values()) > 1, "nothing was batched"
    with Client(segd.endpoint, timeout=180) as c:
        for k, (result, buffers) in batched.items():
            args, img = jobs[k]
            r = c.call("vectorise", args, [("image", img)])  # alone: a batch of one
            info = r.result["info"]
            assert info["batch"] == 1 and info["segmenter"] == result["info"]["segmenter"] == "seg"
            assert info["backend"] == result["info"]["backend"] == "onnxruntime"
            assert graph_of(r.result) == graph_of(result), k  # the same graph, exactly
            assert r.result["edges"], k
            if "masks" in buffers:
                # Tolerance: a batched convolution may sum in another order (measured: equal).
                np.testing.assert_allclose(buffers["masks"], r.buffers["masks"], atol=1e-5)
        sizes = {int(n) for n in c.stats()["ops"]["vectorise"]["batches"]}
    assert max(sizes) > 1 and 1 in sizes


def test_classical_and_bad_arguments_are_answered_alone(segd):
    img = crop("kanjivg_5_pen8.png", 96, 96, 160, 160)
    with Client(segd.endpoint, timeout=180) as c:
        with pytest.raises(DHIError) as err:  # refused at admission, before any queue
            c.call("vectorise", {"tau": "high"}, [("image", img)])
        assert err.value.code == "bad_input" and "tau" in err.value.message
        r = c.call("vectorise", {**ARGS, "segmenter": "classical"}, [("image", img)])
        assert r.result["info"]["segmenter"] == "classical"
        assert r.result["info"]["backend"] == "classical" and r.result["info"]["batch"] == 1
