"""Many scans on Dask: the batch file, the cluster, one child process per scan."""
