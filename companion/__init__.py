"""companion: time-varying formation control for PX4 swarms (see README)."""

__version__ = "0.1.0"
