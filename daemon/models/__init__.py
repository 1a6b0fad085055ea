"""Network definitions shared by training/ and the daemon's inference code."""
