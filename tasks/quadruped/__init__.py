"""Quadruped locomotion: ``info`` (report metadata, no simulator) and ``task`` (config and env factories)."""
