"""The 3D model of a surveyed area: dense stereo depth, TSDF fusion, targets placed in it,
the overview render and the surface-error metrics (processing layer: arrays in, arrays out)."""
