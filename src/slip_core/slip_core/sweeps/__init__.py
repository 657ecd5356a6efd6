"""Sweeps: the Dask engine every parallel map goes through, Zarr result stores, basins and deadbeat domains."""
