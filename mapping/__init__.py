"""RGB-D frames -> world points -> voxel map -> OrthoMap; owns the workspace grid (mapping.workspace)."""
