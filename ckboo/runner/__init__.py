"""Running jobs: a job and its key, the job store, executors (this process, local processes, Dask),
the run loop, sweeps as configuration, a local Dask cluster and the benchmark scripts' helper."""
