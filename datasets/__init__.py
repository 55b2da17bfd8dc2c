"""The simulated studio: rigs, scenes, a ray-cast marker renderer, takes on disk."""
