"""The tiny straight villus of the end-to-end tests (tests/test_run.py,
tests/test_figures.py): R0 = 5, d = 5, L = 30 um; ~1.5k tetrahedra; about
12 facets around; P1 oxygen; dP = 0.5 and 5 Pa."""

TINY = """
[geometry]
kind = "straight"
[geometry.straight]
radius = 5.0
thickness = 5.0
length = 30.0
[mesh]
size = 4.0
wall_size = 2.5
wall_distance = 4.0
curvature = 12
[transport]
degree = 1
[sweep]
values = [0.5, 5.0]
[output]
directory = "unused"
"""
