"""Acquisition in the lab: lab config and devices, the simulated lab's turntable, range scan, plan, capture."""
