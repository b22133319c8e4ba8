"""Simulation of the sample task: the shared pick-and-place world (``prowam_env.world``)."""
