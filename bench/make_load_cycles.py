"""Write the load cycles of ``docs/load_cycles/``: the bench-shaped validation cycle and cycles of other shapes.

``bench_cycle.csv`` is a test bench's standard load cycle, as the public NMPC's: levels from 3 to 8 bar held for
seconds, steps up and down of every size, and long slow ramps, 4,900 cycles (6.5 minutes at 1500 rpm). The others
(``shapes/``) each stress one thing a bench's cycle may do that the two validation cycles do little of; the
figures of the controllers on them are in ``docs/control.md`` ("Load cycles of other shapes"). Every cycle is
listed below as data (segments, or levels drawn with a fixed seed); the CSVs are what ``h2df agent compare
--reference`` and the reference node read.

    python bench/make_load_cycles.py [--out-dir docs/load_cycles]
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

Segment = tuple[str, float, int]
"""(kind, level at the end [bar], cycles): "hold" keeps the level, "step" jumps to it and holds, "ramp" goes there."""

BENCH_CYCLE: tuple[Segment, ...] = (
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
"""The bench-shaped validation cycle, segment by segment."""

LEVELS_SEED = 2026
"""The seed of the levels drawn for ``high_start`` and ``fast_steps``."""


def drawn_steps(first: Segment, levels: int, cycles: int, seed: int) -> tuple[Segment, ...]:
    """``first``, then steps to ``levels`` levels drawn uniformly in 3 to 9 bar (to 0.01 bar), ``cycles`` each."""
    drawn = np.random.default_rng(seed).uniform(3.0, 9.0, levels).round(2)
    return (first, *(("step", float(level), cycles) for level in drawn))


def staircase(low: float, high: float, step: float, cycles: int) -> tuple[Segment, ...]:
    """Steps of ``step`` bar from ``low`` up to ``high`` and down again, ``cycles`` each."""
    up = np.arange(low, high + step / 2, step)
    return tuple(("step", float(level), cycles) for level in np.concatenate([up, up[-2::-1]]))


SHAPES: dict[str, tuple[Segment, ...]] = {
    # the engine asked for high load from its first cycle, then 2 s holds anywhere in the range
    "high_start": drawn_steps(("hold", 8.5, 300), 10, 150, LEVELS_SEED),
    # a new level every 2 s (25 cycles), 120 of them: transients all the way
    "fast_steps": drawn_steps(("hold", 6.0, 25), 119, 25, LEVELS_SEED + 1),
    # ramps over the whole range, 2 minutes each way
    "triangle": (("hold", 3.0, 200), ("ramp", 9.0, 1500), ("ramp", 3.0, 1500), ("hold", 3.0, 200)),
    # 0.25 bar steps, 40 cycles (3.2 s) each, 3 to 9 bar and back
    "staircase": staircase(3.0, 9.0, 0.25, 40),
    # holds of minutes, as a bench's steady-state points: 4, 2 and 2 minutes at 5, 7 and 3.5 bar
    "long_holds": (("hold", 5.0, 3000), ("step", 7.0, 1500), ("step", 3.5, 1500)),
    # holds beyond the 3 to 9 bar the policies were trained on, below it and above the IMEP soft limit
    "beyond_range": (("hold", 5.0, 200), ("step", 2.0, 300), ("step", 2.5, 200), ("step", 1.5, 200),
                     ("step", 6.0, 200), ("step", 9.5, 300), ("step", 10.5, 200), ("step", 4.0, 300)),
}
"""The cycles of ``shapes/``, by file name."""


def load_cycle(segments: tuple[Segment, ...]) -> np.ndarray:
    """The load request of each cycle [bar] of ``segments``; the first segment's level is where it starts."""
    values, level = [], segments[0][1]
    for kind, target, cycles in segments:
        if kind == "ramp":
            values.append(np.linspace(level, target, cycles + 1)[1:])
        else:
            values.append(np.full(cycles, target))
        level = target
    return np.concatenate(values)


def write_load_cycle(path: pathlib.Path, segments: tuple[Segment, ...]) -> None:
    """``path``: the CSV of ``segments``' cycle, one ``imep_ref_bar`` row per engine cycle; a line saying so."""
    reference = load_cycle(segments)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("imep_ref_bar\n" + "".join(f"{value:.4f}\n" for value in reference))
    print(f"wrote {path}: {len(reference)} cycles, {reference.min():.1f} to {reference.max():.1f} bar")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=pathlib.Path,
                        default=pathlib.Path(__file__).resolve().parents[1] / "docs" / "load_cycles")
    args = parser.parse_args()
    write_load_cycle(args.out_dir / "bench_cycle.csv", BENCH_CYCLE)
    for name, segments in SHAPES.items():
        write_load_cycle(args.out_dir / "shapes" / f"{name}.csv", segments)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
