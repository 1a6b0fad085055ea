"""`make demo` step: vectorise the bundled line drawings in samples/lines/.

Writes, for each drawing, the JSON graph, an SVG and a review overlay under out/vector/.
``python -m daemon.vector.demo --make-samples`` re-renders the bundled drawings from the
held-out test split (needs the training package).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from daemon.demo import SAMPLES

LINES = SAMPLES / "lines"
# (source, test-split index, pen width px) of the bundled 512-px drawings.
BUNDLED = [
    ("hershey", 3, 2.0),
    ("kanjivg", 2, 4.0),
    ("doodle", 4, 4.0),
    ("doodle", 7, 8.0),
    ("kanjivg", 5, 8.0),
    ("hershey", 6, 4.0),
]


def make_samples(folder: Path = LINES) -> list[Path]:
    from daemon.imageio import save_png
    from training.lines.sample import make_sample

    written = []
    for source, index, pen in BUNDLED:
        s = make_sample(source, "test", index, size=512, pen_width=pen, augment=True)
        written.append(save_png(folder / f"{source}_{index}_pen{pen:g}.png", s.image))
    return written


def demo(out: Path) -> list[Path]:
    from daemon.imageio import load_image
    from daemon.vector import outputs
    from daemon.vector.graph import to_gray, vectorise

    files = sorted(LINES.glob("*.png"))
    if not files:
        raise FileNotFoundError(f"no sample drawings in {LINES}")
    folder = out / "vector"
    written: list[Path] = []
    for f in files:
        image = load_image(f)
        graph = vectorise(image)
        written.append(outputs.write_json(folder / f"{f.stem}.json", graph.to_json()))
        written.append(outputs.write_svg(folder / f"{f.stem}.svg", graph, bezier=True))
        written.append(
            outputs.write_overlay(folder / f"{f.stem}_overlay.png", to_gray(image), graph)
        )
        print(
            f"   {f.name}: {len(graph.vertices)} vertices, {len(graph.edges)} edges, "
            f"{len(graph.strokes)} strokes, segmenter {graph.segmenter}, "
            f"{graph.timings['total'] * 1000:.0f} ms"
        )
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--make-samples", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("out"))
    args = parser.parse_args(argv)
    files = make_samples() if args.make_samples else demo(args.out)
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
