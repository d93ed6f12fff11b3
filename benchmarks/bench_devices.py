"""CPU cores for maps, side by side: one process on one CPU device, one process on two
in-process CPU devices (``jax_num_cpu_devices=2``, the chunks sharded over them).
Worker processes (a Dask cluster) are measured by ``bench_cluster.py``. Each configuration
runs in its own process (the device count is fixed when the backend starts), in
interleaved rounds; each process runs the map once to compile, then times it.

    python benchmarks/bench_devices.py   # 32 x 32 map, t_end 20, with estimates (~3 min)

Its output is kept in benchmarks/results_devices.md.
"""

from __future__ import annotations

import subprocess
import sys
import time

CONFIGS = [(1, 1), (2, 1)]  # (in-process CPU devices, processes)
ROUNDS = 3


def child(n_devices: int, workers: int) -> None:
    import jax

    jax.config.update("jax_num_cpu_devices", n_devices)
    import numpy as np

    import nesjax

    def run(axes):
        t = time.perf_counter()
        ds = nesjax.efficiency_map(axes=axes, progress=False)
        return ds, time.perf_counter() - t

    axes = {"alpha": np.geomspace(50, 2000, 32), "xs": np.linspace(-0.5, 0.5, 32)}
    run(axes)  # compile every program of the map (its refinement rounds' lane counts included)
    ds, sec = run(axes)
    ok = int(np.sum((ds["status"].values & ~16) == 0))  # bit 16: estimate above accuracy, not a failure
    print(f"RESULT {ds.e_nes.size / sec:.1f} {sec:.2f} {float(ds.e_nes.mean()):.9f} {ok}/{ds.e_nes.size} "
          f"{ds.attrs['fine_seconds']:.2f} {ds.attrs.get('refine_seconds', 0.0):.2f}", flush=True)  # fmt: skip


def main() -> None:
    results: dict[tuple[int, int], list[float]] = {c: [] for c in CONFIGS}
    phases: dict[tuple[int, int], list[tuple[float, float]]] = {c: [] for c in CONFIGS}
    means = set()
    for r in range(ROUNDS):
        for n_devices, workers in CONFIGS:
            out = subprocess.run([sys.executable, __file__, "--child", str(n_devices), str(workers)],
                                 capture_output=True, text=True, timeout=900, check=True).stdout  # fmt: skip
            rate, sec, mean, ok, fine, refine = next(ln for ln in out.splitlines() if ln.startswith("RESULT")).split()[1:]
            results[(n_devices, workers)].append(float(rate))
            phases[(n_devices, workers)].append((float(fine), float(refine)))
            means.add(mean)
            print(f"round {r + 1}: {n_devices} device(s), {workers} process(es): {rate} points/s ({sec} s, "
                  f"{ok} points ran; first pass {fine} s, refinement {refine} s)", flush=True)  # fmt: skip
    base = max(results[(1, 1)])
    print("\n| configuration | points/s (best of 3) | vs 1 process, 1 device | first pass, refinement (s, that run) |\n"
          "|---|---|---|---|")  # fmt: skip
    for (n_devices, workers), rates in results.items():
        fine, refine = phases[(n_devices, workers)][rates.index(max(rates))]
        print(f"| {n_devices} CPU device(s), {workers} process(es) | {max(rates):.1f} | {max(rates) / base:.2f}x | "
              f"{fine:.2f}, {refine:.2f} |")  # fmt: skip
    # Lockstep groups are chunk_size consecutive points per device whatever the number
    # of devices: the maps take the same steps and agree to round-off.
    print(f"\nMean E_NES per run: {sorted(means)}")


if __name__ == "__main__":
    if "--child" in sys.argv:
        i = sys.argv.index("--child")
        child(int(sys.argv[i + 1]), int(sys.argv[i + 2]))
    else:
        main()
