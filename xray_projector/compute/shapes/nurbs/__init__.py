"""NURBS surfaces: basis functions, tessellation grids and meshes, scene objects, shape library."""
