"""Write the bench-shaped validation load cycle, ``docs/load_cycles/bench_cycle.csv``.

A test bench's standard load cycle, as the public NMPC's: levels from 3 to 8
bar held for seconds, steps up and down of every size, and long slow ramps,
4,900 cycles (6.5 minutes at 1500 rpm). The segments are listed below as data;
the CSV is what ``h2df agent compare --reference`` and the reference node read.

    python bench/make_bench_cycle.py [--out docs/load_cycles/bench_cycle.csv]
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

SEGMENTS: tuple[tuple[str, float, int], ...] = (
    # (kind, level at the end [bar], cycles): "hold" keeps the level, "step" jumps to it and holds, "ramp" goes there
    ("hold", 5.0, 150),
    ("step", 3.0, 250),      # the bottom of the range
    ("ramp", 8.0, 750),      # a slow ramp over the whole range, 60 s
    ("hold", 8.0, 200),
    ("step", 6.0, 200),
    ("step", 6.5, 150),      # a small step
    ("step", 4.0, 250),
    ("ramp", 7.0, 400),
    ("step", 5.0, 200),
    ("step", 7.5, 200),
    ("step", 3.5, 250),
    ("ramp", 6.0, 600),      # a slow ramp up at low load
    ("step", 5.6, 150),      # a small step down
    ("step", 8.0, 200),
    ("ramp", 3.0, 500),      # a slow ramp down over the whole range
    ("hold", 3.0, 150),
    ("step", 5.5, 300),
)
"""The cycle, segment by segment."""


def bench_cycle() -> np.ndarray:
    """The load request of each cycle [bar]."""
    values, level = [], SEGMENTS[0][1]
    for kind, target, cycles in SEGMENTS:
        if kind == "ramp":
            values.append(np.linspace(level, target, cycles + 1)[1:])
        else:
            values.append(np.full(cycles, target))
        level = target
    return np.concatenate(values)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path,
                        default=pathlib.Path(__file__).resolve().parents[1] / "docs" / "load_cycles" / "bench_cycle.csv")
    args = parser.parse_args()
    reference = bench_cycle()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("imep_ref_bar\n" + "".join(f"{value:.4f}\n" for value in reference))
    print(f"wrote {args.out}: {len(reference)} cycles, {reference.min():.1f} to {reference.max():.1f} bar")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
