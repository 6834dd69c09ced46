"""Rewrite the README's generated results: the part between ``<!-- results:begin -->`` and ``<!-- results:end -->``.

It is made from a full ``make bench`` run: ``docs/bench/results.json`` (every figure with its goal, the paper's or
the published MATLAB model's figure beside it, the machine and the command; ``bench/run_all.py``) and
``docs/comparison/<plant>/comparison.json`` with its plots (the shipped policies, the cascade and the GRU NMPC on the
same load cycle; ``h2df agent compare``). Everything outside the markers stays as written. ``make bench`` runs it last.

    python bench/readme_results.py [--results docs/bench/results.json] [--comparison docs/comparison]
                                   [--readme README.md]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

from h2df_training.comparison import NOT_JUDGED, markdown_table

REPOSITORY = pathlib.Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
COMPARISONS = {
    "gru": "the shipped GRU plant (plant_test502, the plant the policies and the NMPC's model come from), the generated "
           "validation cycle",
    "gru_bench": "the shipped GRU plant, the bench-shaped cycle (docs/load_cycles/bench_cycle.csv)",
    "virtual": "the virtual engine (physically structured, not the model any controller was made on), the generated "
               "validation cycle",
    "virtual_bench": "the virtual engine, the bench-shaped cycle",
}
"""The comparison's folders under ``docs/comparison/``, and what each compares on."""
GOALS = {
    "imep_rmse_at_most_the_nmpcs": "IMEP RMSE at most the NMPC's",
    "steady_state_rmse_within_its_limit": "steady-state RMSE within its limit (0.06 bar on the GRU, 1.25 times the "
                                          "variability floor on the virtual engine)",
    "at_most_the_best_member_plus_0_01_bar": "at most its best member's RMSE plus 0.01 bar",
    "doi_h2_change_at_most_0_03_ms": "every agent's and the cascade's DOI H2 change at most 0.03 ms per cycle",
    "zero_cycles_above_a_hard_limit": "zero cycles above a hard limit",
}
"""Each goal of ``comparison.json``'s ``cascade_goals``, in words."""


def speed_section(results: dict) -> list[str]:
    """The table of ``results.json``: figure, ours, goal, met?, the paper's or published model's figure, command."""
    m = results["machine"]
    lines = [f"**The project's figures** (`make bench` on {results['started']}: Python {m['python']}, NumPy "
             f"{m['numpy']}, {m['cpus']} CPUs, load average {m['load_average_1min']:.1f} at the end; "
             f"bench/run_all.py {results['seconds'] / 60:.1f} min; how each figure was measured, and the load "
             "while it was: [docs/bench/results.md](docs/bench/results.md))", "",
             "| figure | ours | goal | met? | the paper / the published MATLAB model | command |",
             "|---|---|---|---|---|---|"]
    for figure in results["figures"].values():
        met = {True: "yes", False: "**no**", None: "-"}[figure["met"]]
        lines.append(f"| {figure['figure']} | {figure['text']} | {figure['goal'] or '-'} | {met} | "
                     f"{figure['beside'] or '-'} | `{figure['command']}` |")
    return lines


def goal_sentence(comparison: dict) -> str:
    """The cascade's goals on one plant and cycle, each met or not, in words."""
    cascade, mpc = comparison["controllers"]["cascade"], comparison["controllers"]["mpc"]
    words = {True: "met", False: "**not met**", None: NOT_JUDGED}
    verdicts = [f"{GOALS[goal]}: {words[met]}" for goal, met in comparison["cascade_goals"].items()]
    steady = cascade["imep_rmse_steady_bar"]
    return (f"IMEP RMSE {cascade['imep_rmse_bar']:.3f} bar (the NMPC's {mpc['imep_rmse_bar']:.3f}), in steady state "
            f"{'n/a' if steady is None else f'{steady:.3f} bar'}; " + "; ".join(verdicts) + ".")


def comparison_section(comparison_dir: pathlib.Path, readme_dir: pathlib.Path) -> list[str]:
    """Per plant and load cycle: the comparison's tables, the cascade's goals, and its two plots (linked relative
    to ``readme_dir``)."""
    lines = ["**Control: PPO, TD3, PPO-H2, the cascade over them and the GRU NMPC on the same load cycle** "
             "(`h2df agent compare "
             "--plant PLANT|virtual --reference generated|docs/load_cycles/bench_cycle.csv --out RUN_DIR`; the "
             "shipped policies, the cascade over them with the selector's defaults and the shipped fallback map, "
             "the NMPC at the public formulation; [docs/comparison/](docs/comparison/)). The goals: the cascade at "
             "least as good as the NMPC in IMEP RMSE on the GRU plant, where the NMPC's model is exact, and within "
             "0.01 bar of its best member everywhere; steady state within 0.06 bar on the GRU and within 1.25 times "
             "the variability floor on the virtual engine; DOI H2 moved at most 0.03 ms per cycle on average; zero "
             "cycles above a hard limit."]
    for name, what in COMPARISONS.items():
        folder = comparison_dir / name
        comparison = json.loads((folder / "comparison.json").read_text())
        relative = pathlib.Path(os.path.relpath(folder, readme_dir)).as_posix()
        lines += ["", f"On {what}:", "", markdown_table(comparison).rstrip(), "",
                  f"The cascade here: {goal_sentence(comparison)}", "",
                  f"![reference and IMEP of each controller]({relative}/comparison_imep.png)",
                  f"![NOx and MPRR of each controller]({relative}/comparison_limits.png)"]
    return lines


def generated_part(results: dict, comparison_dir: pathlib.Path, readme_dir: pathlib.Path) -> str:
    """Everything between the markers, for a README in ``readme_dir``."""
    lines = [BEGIN, "<!-- written by bench/readme_results.py from docs/bench/ and docs/comparison/ (make bench): "
                    "edit the script, not this part -->", "", *speed_section(results), "",
             *comparison_section(comparison_dir, readme_dir), END]
    return "\n".join(lines)


def rewrite(readme: pathlib.Path, part: str) -> None:
    """Replace what lies between the markers of ``readme`` (markers included) by ``part``."""
    text = readme.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise SystemExit(f"{readme} needs one {BEGIN} followed by one {END} around the generated results")
    head, rest = text.split(BEGIN)
    readme.write_text(head + part + rest.split(END, 1)[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=pathlib.Path, default=REPOSITORY / "docs" / "bench" / "results.json")
    parser.add_argument("--comparison", type=pathlib.Path, default=REPOSITORY / "docs" / "comparison")
    parser.add_argument("--readme", type=pathlib.Path, default=REPOSITORY / "README.md")
    args = parser.parse_args()
    results = json.loads(args.results.read_text())
    if results["quick"]:
        raise SystemExit(f"{args.results} is a --quick run, whose values are not the figures: run make bench")
    rewrite(args.readme, generated_part(results, args.comparison.resolve(), args.readme.resolve().parent))
    print(f"rewrote the results in {args.readme}")


if __name__ == "__main__":
    main()
