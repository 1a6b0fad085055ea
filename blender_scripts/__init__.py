"""Standalone scripts for Blender (`blender -b -P ...`): the SHAD3S scene synthesis.

`grammar` and `cameras` are pure Python (tested outside Blender); `scene` needs bpy;
`render_shad3s` and `render_gnomon` are the entry points Blender runs.
"""
