"""Where the work runs: the dask cluster and its workers, and the distance map's parallel tiles."""
