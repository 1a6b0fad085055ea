"""Hatching (SHAD3S, thesis §4): the light convention, the gnomon hint and tonal art maps.

`light` holds the one light convention; `gnomon` renders the illumination hint; `tam` holds the
hatching texture catalogue and the tonal-art-map renderer. Nothing here imports torch, and
`light` imports only `math`, so Blender's interpreter can use it as well.
"""
