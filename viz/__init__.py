"""Rerun recordings: the writer (recording.py) and what training and play log with it (training.py)."""
