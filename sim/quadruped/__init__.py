"""ANYmal C on legged_gym terrain: Newton physics, the actuator network, terrain, height scan, task kernels and the
env."""
