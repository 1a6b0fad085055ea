"""The DHI Tk applet (`dhi applet`): light, texture and model picker beside GIMP.

A thin client of the daemon, in plain Tk: every network call runs on a worker thread
(`link.py`), and the Tk main loop only polls a queue with `after()`, so a slow or missing
daemon never freezes the window. The gnomon preview is rendered by the same code that
draws the training data's illumination hint (`daemon.hatch.gnomon`).
"""
