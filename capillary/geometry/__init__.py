"""Geometry sources: synthetic villi (Gmsh OCC) and user surfaces, one set of tags."""
