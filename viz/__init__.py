"""pyvista scenes of grids, meshes and cameras (the `viz` extra). pyvista is imported only here."""
