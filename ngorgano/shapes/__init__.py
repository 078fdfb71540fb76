"""Shapes: from a ``[geometry]`` section to a first mesh with named regions.

``geometry``: the builder registry, presets, meshing and the element geometry every other
part uses (vertices, tetrahedra, determinants, barycentric gradients, quality);
``organs``: the lung-bud and limb-bud builders; ``surfaces``: closed surface files (STL,
OBJ, PLY, OFF) checked, repaired and meshed; ``meshcache``: first meshes cached on disk.
"""
