"""Transition data: the crash-safe HDF5 format (``dataset``) and random-push generation in
pybullet (``generate``)."""
