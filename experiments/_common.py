"""Shared command line of the experiment scripts: each runs one artefact of
``nesjax.reproduce`` (the same code as ``nesjax reproduce``) into an output folder."""

import argparse
import sys

from nesjax.reproduce import run


def main(name: str) -> int:
    p = argparse.ArgumentParser(description=f"nesjax artefact {name!r}: figures and data into --out")
    p.add_argument("--out", default="experiments-out", help="output folder (default experiments-out)")
    p.add_argument("--full", action="store_true", help="the paper's resolution (default: quick)")
    args = p.parse_args()
    (art,) = run(args.out, quick=not args.full, only=[name], progress=False)
    print(f"{art.title}: {art.seconds:.1f} s")
    for q, paper, ours, comment in art.rows:
        print(f"  {q}: paper {paper} | nesjax {ours}" + (f" ({comment})" if comment else ""))
    print("wrote " + ", ".join(f"{args.out}/{f}" for f in art.files))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
