"""Fig. 4.8's progressive study (thesis §4.7.1): five held-out sets of growing variety.

POSE           one cube, one light, one texture; only the camera moves
POSE+LIT       one cube, one texture; camera and light move
POSE+LIT+SHAP  one primitive of any kind, one texture; camera and light move
TXR            one primitive, every bundled texture
ALL            composites of up to six solids, every texture (the training distribution)

The seed trains a model per set; DHI evaluates its shipped models on each (`dhi eval-hatch
--progressive DIR`), which shows where the difficulty lies. Every scene is held out: the
study has its own run seed, so no scene repeats a training scene, and a test fraction of 1.
"""

from __future__ import annotations

from blender_scripts.grammar import PRIMITIVES

CANONICAL_TEXTURE = "diagonal"  # the light probe's texture (training.hatch.light_consistency)
CANONICAL_LIGHT = "135,40"  # upper left, behind the object: the probe's elevation
STUDY_SEED = 4808  # not the training sets' run seed (0)

_CUBE_ONLY = ",".join(f"{p}={1 if p == 'cube' else 0}" for p in PRIMITIVES)

# (folder, title, `dhi synth` arguments)
STUDY: list[tuple[str, str, list[str]]] = [
    (
        "pose",
        "POSE",
        [
            "--subset",
            "1",
            "--pmf",
            _CUBE_ONLY,
            "--texture",
            CANONICAL_TEXTURE,
            "--light",
            CANONICAL_LIGHT,
        ],
    ),
    (
        "pose_lit",
        "POSE+LIT",
        ["--subset", "1", "--pmf", _CUBE_ONLY, "--texture", CANONICAL_TEXTURE],
    ),
    ("pose_lit_shap", "POSE+LIT+SHAP", ["--subset", "1", "--texture", CANONICAL_TEXTURE]),
    ("txr", "TXR", ["--subset", "1"]),
    ("all", "ALL", ["--subset", "1-6"]),
]


def synth_commands(out: str, scenes: int, poses: int, size: int, workers: int) -> list[list[str]]:
    """The `dhi synth` argument lists that make the study under `out` (one folder per set)."""
    common = ["--poses", str(poses), "--size", str(size), "--seed", str(STUDY_SEED)]
    common += ["--test-fraction", "1", "--workers", str(workers)]
    cmds = []
    for folder, _, args in STUDY:
        # --scenes counts per solid count: ALL spreads the same number over its six
        n = scenes if args[args.index("--subset") + 1] != "1-6" else -(-scenes // 6)
        cmds.append(["synth", *args, "--scenes", str(n), *common, "--out", f"{out}/{folder}"])
    return cmds
