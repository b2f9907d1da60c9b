"""Probes: small diagnostics of the physics and of determinism (``python -m apps.probe.quadruped``, ``python -m
apps.probe.determinism``)."""
