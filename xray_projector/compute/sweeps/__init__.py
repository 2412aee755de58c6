"""Sweeps: many views over the devices of one host, or over a Dask cluster."""
