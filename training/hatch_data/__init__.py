"""SHAD3S synthetic hatching data (thesis §4.4): Blender passes -> masks, TAM sketches, manifest.

`synth` runs Blender workers over shards of scenes, `postprocess` turns Cycles passes into the
sample images in numpy, `manifest` keeps the JSONL index with sha256s, `preview` draws the
Fig. 4.4 grid, and `cli` adds `dhi synth` and `dhi synth-preview`. The format is FORMAT.md.
"""
