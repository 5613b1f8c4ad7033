"""Plain-Python reference simulators, slow and obviously right, to check the JAX envs against."""
