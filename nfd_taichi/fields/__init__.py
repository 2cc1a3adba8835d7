"""Torch adapters over the Taichi field kernels: the pusher rasterizer, distance fields and
the task costs. Every op is differentiable where the planner needs it and checked against a
dense torch or scipy reference in the tests."""
