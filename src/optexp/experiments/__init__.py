"""Experiment drivers: measurements and thesis figures built on the library."""
