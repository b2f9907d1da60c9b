"""Warp kernels and env classes of both tasks, and the env protocol (sim.protocol) the learner and the ISB use."""
