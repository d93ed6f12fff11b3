"""Maps on a Dask cluster, side by side in one script: a ``LocalCluster`` of one
single-threaded worker process against one of two (``nesjax.cluster.local_cluster``),
in interleaved rounds, one cluster alive at a time (an idle cluster's processes slow
the other's by a third on two cores), and the same map without a client in this
process (one CPU device) as the numbers' reference.

This process compiles the map's programs into an empty compilation cache first
(reported separately); each round starts a fresh cluster whose first call loads them
from that cache on every worker (reported separately), and the timed call follows.
Then a 1e4- and a 1e5-point map through two workers at t_end 2 (the memory check):
the peak resident memory of each worker, and this process's growth against its grid
and result arrays.

    python benchmarks/bench_cluster.py          # 32 x 32, t_end 20, defaults (~6 min)
    python benchmarks/bench_cluster.py --no-big # without the 1e5-point map

Its output is kept in benchmarks/results_cluster.md.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import statistics
import sys
import tempfile
import threading
import time

import jax
import numpy as np

import nesjax
from nesjax.atomic import atomic_write_text
from nesjax.cluster import local_cluster

ROUNDS = 5
OUT = pathlib.Path(__file__).resolve().parent / "results_cluster.md"
LINES: list[str] = []


def say(line: str = "") -> None:
    """Print a line and keep it for the results file."""
    print(line, flush=True)
    LINES.append(line)
CLUSTERS = {"1 worker": 1, "2 workers": 2}
AXES = {"alpha": np.geomspace(100, 2000, 32), "xs": np.linspace(-0.5, 0.5, 32)}


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _same(ds, ref, name: str) -> None:
    for v in ("e_nes", "status", "error_estimate", "refinements", "n_steps"):
        assert np.array_equal(ds[v].values, ref[v].values, equal_nan=True), (name, v)


def _timed(**kw):
    t = time.perf_counter()
    ds = nesjax.efficiency_map(axes=AXES, progress=False, **kw)
    return ds, time.perf_counter() - t


class _Sampler:
    """This process's resident memory, sampled every 50 ms (its peak over a call)."""

    def __init__(self):
        import psutil

        self.proc, self.peak, self.stop = psutil.Process(), 0, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.05)

    def __enter__(self):
        self.start = self.proc.memory_info().rss
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def _grid_mib(axes) -> float:
    """The caller's per-point parameter arrays of a map of these axes (MiB)."""
    from nesjax.maps.axes import system_grid
    from nesjax.params import as_system

    _, points, _ = system_grid(as_system(nesjax.Params(), 7), axes, None, check=lambda flat: None)
    return sum(np.asarray(v).nbytes for v in jax.tree_util.tree_leaves(points)) / 2**20


def big_maps(client) -> None:
    """A 1e4- and a 1e5-point map at t_end 2 through ``client``: the caller's growth
    against its arrays, and every worker's peak memory."""
    say("\n| map (t_end 2, 2 workers) | wall | points/s | flagged | caller: start / peak | caller's growth | "
          "its grid + result arrays | workers' peak memory |")  # fmt: skip
    say("|---|---|---|---|---|---|---|---|")
    for n_alpha, n_xs in ((100, 100), (400, 250)):
        axes = {"alpha": np.geomspace(100, 2000, n_alpha), "xs": np.linspace(-0.5, 0.5, n_xs)}
        n = n_alpha * n_xs
        with _Sampler() as mem:
            t = time.perf_counter()
            ds = nesjax.efficiency_map(axes=axes, t_end=2.0, progress=False, client=client)
            sec = time.perf_counter() - t
        workers = client.run(_peak_rss_mib)
        arrays = _grid_mib(axes) + sum(v.nbytes for v in ds.data_vars.values()) / 2**20
        say(f"| {n} points | {sec:.1f} s | {n / sec:.0f} | {int(ds.attrs['n_flagged'])} | "
              f"{mem.start / 2**20:.0f} / {mem.peak / 2**20:.0f} MiB | {(mem.peak - mem.start) / 2**20:.0f} MiB | "
              f"{arrays:.0f} MiB | {', '.join(f'{v:.0f}' for v in workers.values())} MiB |")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--no-big", action="store_true", help="skip the 1e5-point memory map")
    args = ap.parse_args()
    say("# Maps on a Dask cluster\n")
    say("`python benchmarks/bench_cluster.py` on this 2-core x86-64 CPU: a `LocalCluster` "
        "(`nesjax.cluster.local_cluster`) of 1 and of 2 single-threaded worker processes.\n")
    cache = tempfile.mkdtemp(prefix="nesjax-bench-cluster-")
    nesjax.configure(compilation_cache=cache)  # empty: round 1's first calls compile; the workers share it
    here, t_compile = _timed()
    _, t_here = _timed()
    n = here["e_nes"].size
    first = {name: [] for name in CLUSTERS}
    times = {name: [] for name in CLUSTERS}
    for r in range(ROUNDS):
        for name, n_workers in CLUSTERS.items():  # one cluster alive at a time: idle ones slow the other
            with local_cluster(n_workers) as client:
                ds, sec = _timed(client=client)
                first[name].append(sec)
                _same(ds, here, name)
                ds, sec = _timed(client=client)
                _same(ds, here, name)
                times[name].append(sec)
            say(f"- round {r + 1}: {name}: first call {first[name][-1]:.1f} s, timed call {sec:.2f} s")
    med = {name: statistics.median(v) for name, v in times.items()}
    say(f"\n32 x 32 map at the defaults (t_end 20), median of {ROUNDS} interleaved rounds, each on a fresh "
          "cluster; numbers identical to the map without a client (checked on every call). Compile: this "
          "process's first call, into an empty compilation cache, less its timed call; a fresh cluster's "
          "first call, less its timed call, is what its workers spend loading the programs from that cache "
          "and tracing them\n")  # fmt: skip
    say("| configuration | compile, or load on a fresh cluster | timed call | points/s | vs 1 worker |")
    say("|---|---|---|---|---|")
    say(f"| no client, this process, 1 CPU device | {t_compile - t_here:.1f} s (compile) | {t_here:.2f} s | "
          f"{n / t_here:.1f} | {med['1 worker'] / t_here:.2f}x |")  # fmt: skip
    for name in times:
        load = statistics.median(f - t for f, t in zip(first[name], times[name]))
        say(f"| LocalCluster, {name}, 1 thread each | {load:.1f} s (load) | {med[name]:.2f} s | "
              f"{n / med[name]:.1f} | {med['1 worker'] / med[name]:.2f}x |")  # fmt: skip
    if not args.no_big:
        with local_cluster(2) as client:
            big_maps(client)
    say(f"\n(python {sys.version.split()[0]}, jax {jax.__version__}, nesjax {nesjax.__version__}, "
        f"distributed {__import__('distributed').__version__})")
    if not args.no_big:
        atomic_write_text(OUT, "\n".join(LINES) + "\n")


if __name__ == "__main__":
    main()
