"""Mitsuba 3 as an independent renderer of the simulated world (the optional extra refscan[mitsuba])."""
