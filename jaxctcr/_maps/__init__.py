"""Delay-plane maps: the certified grid, tiled sweeps with checkpoints, HDF5 storage, file info."""
