"""Rigs: the seam between control and the world (see :mod:`server.rig.base`)."""
