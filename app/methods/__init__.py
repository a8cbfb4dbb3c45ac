"""The estimation pipeline: prepared inputs, one adapter per method (I, II, III), forward models, re-lighting."""
