"""Multi-host maps with ``jax.distributed``: two local processes on loopback build one
map through a shared store, and the result is compared with a single-process map.

    python benchmarks/distributed_map.py

On a cluster, run the worker part once per host (same arguments, its own process_id),
with the coordinator address of host 0 and a store on a shared file system.
"""

from __future__ import annotations

import pathlib
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

AXES = {"alpha": np.geomspace(100, 2000, 6), "xs": np.linspace(-0.5, 0.5, 5)}
T_END = 5.0


def worker(process_id: int, n_processes: int, port: int, store: str) -> None:
    import jax

    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n_processes,
                               process_id=process_id)  # fmt: skip
    import nesjax

    assert jax.process_count() == n_processes
    ds = nesjax.efficiency_map(axes=AXES, t_end=T_END, chunk_size=4, store=store, progress=False)
    if jax.process_index() == 0:
        nesjax.save_map(ds, pathlib.Path(store) / "map.nc")
    print(f"process {jax.process_index()}/{jax.process_count()}: done, "
          f"{ds.attrs['n_processes']} processes shared {ds.attrs['n_points']} points", flush=True)
    jax.distributed.shutdown()


def main() -> None:
    import xarray as xr

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as store:
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(i), "2", str(port), store]) for i in range(2)]
        codes = [p.wait(timeout=600) for p in procs]
        wall = time.perf_counter() - t0
        if any(codes):
            raise SystemExit(f"a worker failed: exit codes {codes}")
        multi = xr.open_dataset(pathlib.Path(store) / "map.nc", engine="scipy").load()
    import nesjax

    single = nesjax.efficiency_map(axes=AXES, t_end=T_END, chunk_size=4, progress=False)
    xr.testing.assert_identical(multi.drop_attrs(), single.drop_attrs())
    print(f"2 processes (jax.distributed, loopback) in {wall:.1f} s: map identical to the single-process "
          f"one ({single.e_nes.size} points, max E_NES {float(single.e_nes.max()):.4f})")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
    else:
        main()
