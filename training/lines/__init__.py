"""Synthetic line drawings with vertex/edge/background labels (thesis §3.4.1).

Sources (Hershey stroke fonts, KanjiVG, procedural doodles) give polylines;
`normalise` centres and scales them, `augment` applies the on-the-fly
geometric and photometric changes, `rasterise` draws the ink, `labels` finds
the vertices (endpoints, corners, intersections) and paints the label map, and
`sample.make_sample` ties it all together.
"""
