"""The built-in world: object catalog and meshes, the synthetic grasp-and-relocate generator, the renderer."""
