"""pfd: a person-following daemon for a differential-drive robot with a depth camera on a pan unit."""

__version__ = "0.1.0"
