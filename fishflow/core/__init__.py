"""The stages: pure functions of arrays and frozen parameters, one module per part of the paper (no store,
no dask, no global configuration; randomness arrives as a seed or a generator)."""
