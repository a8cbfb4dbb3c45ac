"""Geometry and the reflectance model every method shares: rig, rays, surface, observations, flags, metrics."""
