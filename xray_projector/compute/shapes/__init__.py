"""Shapes: triangle-mesh primitives and NURBS surfaces (evaluation, tessellation, libraries)."""
