"""The simulator: the quadrotor, the world it flies in, what its sensors see, and the gymnasium env."""
