"""The vectoriser (thesis §3.3): segment -> vertices -> edges -> strokes."""
