"""``emu://NAME``: a port served by an in-process emulator (see :mod:`pfd.sim_drivers.inproc_link`)."""

from pfd.sim_drivers.inproc_link import Serial

__all__ = ["Serial"]
