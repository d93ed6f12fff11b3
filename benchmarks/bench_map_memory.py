"""Peak memory and time of a large map: chunked, so memory is bounded by the chunk
size, not by the number of points. One fresh process per size, one CPU device, no
error estimate (the fine pass alone), chunk size 256.

    python benchmarks/bench_map_memory.py                 # 1e5 points (~15 min on 2 cores)
    python benchmarks/bench_map_memory.py 1000 10000      # other sizes

Writes benchmarks/results_map_memory.md.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys
import textwrap

from nesjax.io import atomic_write_text

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from points import machine  # noqa: E402

CODE = """
import resource, sys, time
import numpy as np
import nesjax
npts = int(sys.argv[1])
n_a = int(np.sqrt(npts)); n_x = npts // n_a
t = time.perf_counter()
ds = nesjax.efficiency_map(axes={"alpha": np.geomspace(50, 2000, n_a), "xs": np.linspace(-0.5, 0.5, n_x)},
                           progress=False, chunk_size=256, estimate=False)
wall = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(ds.e_nes.size, wall, rss, int((ds.status != 0).sum()))
"""


def measure(npts: int) -> tuple[int, float, float, int]:
    """One fresh process maps about ``npts`` points: (points, wall s, peak RSS MiB,
    runs with a status bit)."""
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(CODE), str(npts)], capture_output=True, text=True,
                       check=True)  # fmt: skip
    size, wall, rss, bad = r.stdout.split()
    return int(size), float(wall), float(rss), int(bad)


def main(sizes: list[int]) -> None:
    lines = ["# Memory of large maps", "",
             f"machine: {machine()}; command: `python benchmarks/bench_map_memory.py"
             f"{' ' + ' '.join(map(str, sizes)) if sizes != [100000] else ''}`; one process, one CPU device, "
             "chunk size 256, no error estimate", "",
             "| points | wall s | points/s | peak RSS MiB | runs with a status bit |", "|---|---|---|---|---|"]  # fmt: skip
    for n in sizes:
        size, wall, rss, bad = measure(n)
        lines.append(f"| {size} | {wall:.0f} | {size / wall:.1f} | {rss:.0f} | {bad} |")
        print(lines[-1], flush=True)
    atomic_write_text(HERE / "results_map_memory.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [100000])
