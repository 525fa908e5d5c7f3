"""A real Dask cluster on this machine: ``dask scheduler`` and ``dask worker`` processes on
127.0.0.1, for trying ``compare.py --scheduler`` without a cluster, and for the tests and the
runner benchmark (no mocks: the same processes a cluster runs).

    with local_dask_cluster(2) as address:
        subprocess.run(["python", "compare.py", "--scheduler", address, ...])

On SLURM or PBS, start the scheduler and workers with ``dask-jobqueue`` (``SLURMCluster``,
``PBSCluster``) and pass the scheduler's address to ``--scheduler`` the same way.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ckboo.core.paths import package_data


def _dask_command() -> str:
    exe = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    if exe is None:
        raise RuntimeError("the 'dask' command (package distributed) is not installed")
    return exe


@contextmanager
def local_dask_cluster(n_workers: int = 2, threads_per_worker: int = 1,
                       start_timeout_s: float = 90.0) -> Iterator[str]:
    """Start a scheduler and ``n_workers`` single-process workers; yields the address."""
    from distributed import Client  # distributed: imported only when a cluster starts

    dask = _dask_command()
    # the workers import this very copy of the packages (a checkout that was never installed too)
    root = package_data("ckboo").parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        filter(None, [str(root), os.environ.get("PYTHONPATH", "")]))}
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as tmp:
        sched_file = Path(tmp) / "scheduler.json"
        try:
            procs.append(subprocess.Popen(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                 "--scheduler-file", str(sched_file)],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            t0 = time.time()
            while not (sched_file.exists() and sched_file.read_text().strip()):
                if time.time() - t0 > start_timeout_s or procs[0].poll() is not None:
                    raise RuntimeError("the dask scheduler did not start")
                time.sleep(0.2)
            address = json.loads(sched_file.read_text())["address"]
            for _ in range(n_workers):
                procs.append(subprocess.Popen(
                    [dask, "worker", address, "--nthreads", str(threads_per_worker),
                     "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1"],
                    cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            with Client(address, timeout=start_timeout_s) as c:
                c.wait_for_workers(n_workers, timeout=start_timeout_s)
            yield address
        finally:
            for p in procs[::-1]:
                p.terminate()
            for p in procs:
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
