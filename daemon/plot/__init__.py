"""Plotting: stroke documents, optimisation, G-code / SVG writers and GRBL streaming.

Submodules are imported explicitly (``from daemon.plot.strokes import graph_to_strokes``) so
that the vectoriser can use stroke extraction without pulling in serial or TOML machinery.
"""
