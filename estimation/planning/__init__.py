"""Lamp planning (seed paper 2.3) and what a scene needs before it is estimated."""
