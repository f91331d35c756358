"""Turn the logs of a sweep into the paper's tables and learning curves.

    python recipes/tables.py runs/                  # prints both tables (markdown)
    python recipes/tables.py runs/ --plots plots/   # + learning-curve PNGs (needs matplotlib)
    python recipes/tables.py runs/ --until 15000    # only the evaluations up to 15k frames
    python recipes/tables.py runs/ --readme docs/results.md  # the report into its section
    python recipes/tables.py runs/ --readme docs/results.md --plots runs/plots  # with curves
    python recipes/tables.py runs/campaign --grid campaign_tier1  # which of its runs are left
    python recipes/tables.py runs/campaign --machines  # the machine and versions of each run

Reads every ``<run>/config.yaml`` and ``<run>/scalars/eval/return_clean.csv`` (CSV logger).
The parts live by what they print: ``recipes/runs.py`` (reading the runs and their labels),
``recipes/ranking.py`` (per task, variants by final clean return with their seeds, each gap
to the leader with its exact permutation p over seeds and a sentence saying who leads and
who is within the seeds' spread of it; the return tables; the reference lines; CaDiff's
noise x delta grid, the paper's Table III), ``recipes/mechanisms.py`` (the mechanism
diagnostics, docs/recipe.md), ``recipes/headroom.py`` (the denoisers' headroom) and
``recipes/plots.py`` (learning curves). This file puts them into one report; ``--readme``
writes it (with ``--plots``, links to the curves) between the document's two
``tables.py --readme`` comment lines. A variant's label names a non-default bisimulation
form, ``zeta_grad`` or ``adm.k0`` (``cadiff[pairwise]``, ``cadiff[zeta_grad=bisim]``).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from recipes.headroom import headroom_tables, is_headroom
from recipes.mechanisms import mechanism_table
from recipes.plots import plot_curves, plot_paths
from recipes.ranking import (
    SEPARATED_P,
    delta_table,
    permutation_p,
    ranking_tables,
    reference_tables,
    variant_table,
)
from recipes.runs import grid_runs, read_runs, variant_label

__all__ = [
    "README_END",
    "README_START",
    "SEPARATED_P",
    "delta_table",
    "grid_runs",
    "mechanism_table",
    "permutation_p",
    "plot_curves",
    "plot_paths",
    "ranking_tables",
    "read_runs",
    "readme_section",
    "reference_tables",
    "report",
    "variant_label",
    "variant_table",
    "with_readme_section",
    "write_readme_section",
]


def report(runs: list[dict], per_run: bool = False) -> str:
    """The report on ``runs`` (markdown), which the command prints or writes into a README:
    the reference tables, the ranking, the return tables, the mechanisms and, where CaDiff
    ran, noise x delta; the headroom runs (one input clean) in a table of their own."""
    headroom = headroom_tables(runs)
    runs = [run for run in runs if not is_headroom(run)]
    parts = []
    references = reference_tables(runs)
    if references:
        parts += ["## Per task, beside the paper's and pomdp-baselines' lines", references]
    parts += [
        "## Which variant leads, per task (gaps to the leader against the seeds' spread)",
        "p: the share of the ways to split the two variants' pooled seeds into groups of their"
        " sizes that gives a gap at least this large; with 3 seeds each its smallest value is"
        " 0.05 (every seed of the leader above every seed of the other). A gap with p above"
        f" {SEPARATED_P} is within the seeds' spread.",
        ranking_tables(runs),
        "## Final clean return per variant",
        variant_table(runs),
        "## Clean return, mean of each run's last three evaluations",
        variant_table(runs, last=3),
        "## Clean return averaged over each run's evaluations",
        variant_table(runs, average=True),
        "## Mechanisms (docs/recipe.md)",
        mechanism_table(runs),
    ]
    if headroom:
        parts += [
            "## Headroom: recurrent SAC with one input clean, against both noisy",
            "The gap is the most a perfect denoiser of that input could win back at this "
            f"budget; with p above {SEPARATED_P} the seeds' spread hides it.",
            headroom,
        ]
    if per_run:
        parts += ["## Mechanisms per run", mechanism_table(runs, per_run=True)]
    if any(run["variant"].split("[")[0] == "cadiff" for run in runs):
        parts += ["## CaDiff: noise scale x delta (paper Table III)", delta_table(runs)]
    return "\n\n".join(parts)


# The README's results section lies between these two lines; ``--readme`` rewrites it.
README_START = "<!-- tables.py --readme: start -->"
README_END = "<!-- tables.py --readme: end -->"


def readme_section(text: str, images: list[str] | None = None) -> str:
    """The report as a README section's body: every heading one level down, then the
    learning-curve ``images`` (paths relative to the README), one per line."""
    body = "\n".join("#" + line if line.startswith("#") else line for line in text.split("\n"))
    if images:
        links = "\n\n".join(f"![{Path(image).stem}]({image})" for image in images)
        body += f"\n\n### Learning curves\n\n{links}"
    return body


def with_readme_section(readme: str, body: str) -> str:
    """``readme`` with the text between its README_START and README_END lines replaced by
    ``body`` (in the file's own line endings); refused unless each marker is there exactly
    once, start before end."""
    if (
        readme.count(README_START) != 1
        or readme.count(README_END) != 1
        or readme.index(README_START) > readme.index(README_END)
    ):
        raise ValueError(
            f"readme: expected one line {README_START!r}, then one line {README_END!r}, "
            "around the section the report goes in"
        )
    newline = "\r\n" if "\r\n" in readme else "\n"
    head, rest = readme.split(README_START)
    tail = rest.split(README_END)[1]
    body = body.replace("\n", newline)
    return f"{head}{README_START}{newline * 2}{body}{newline * 2}{README_END}{tail}"


def write_readme_section(readme: Path, body: str, *, dry_run: bool = False) -> None:
    """Rewrite ``readme``'s section as :func:`with_readme_section` does (UTF-8, its line
    endings kept); with ``dry_run``, only check that it can."""
    text = ""
    if readme.is_file():
        with readme.open(encoding="utf-8", newline="") as f:  # "\r\n" kept as read
            text = f.read()
    rewritten = with_readme_section(text, body)
    if not dry_run:
        readme.write_text(rewritten, encoding="utf-8", newline="")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", type=Path)
    parser.add_argument("--plots", type=Path, default=None, help="folder for learning-curve PNGs")
    parser.add_argument("--until", type=int, default=None, help="evaluations up to this frame")
    parser.add_argument("--per-run", action="store_true", help="mechanism table per run too")
    parser.add_argument(
        "--readme", type=Path, default=None, help="write the report into this file's section"
    )
    parser.add_argument(
        "--grid", default=None, help="an experiment (campaign_tier1): which of its runs are left"
    )
    parser.add_argument(
        "--machines", action="store_true", help="only the machine each run recorded, per run"
    )
    args = parser.parse_args()
    if args.machines:
        from recipes.machine import machine_table

        print(machine_table(args.log_dir))
        return
    if args.grid is not None:
        names, unfinished = grid_runs(args.grid, args.log_dir)
        print(f"{args.grid}: {len(names) - len(unfinished)} of {len(names)} runs finished")
        print("".join(f"  unfinished: {name}\n" for name in unfinished))
    runs = read_runs(args.log_dir, args.until)
    if not runs:
        raise SystemExit(f"no runs with config.yaml and eval/return_clean.csv under {args.log_dir}")
    text = report(runs, per_run=args.per_run)
    if args.readme is not None:  # its markers checked before anything is drawn
        try:
            write_readme_section(args.readme, "", dry_run=True)
        except ValueError as err:
            raise SystemExit(f"--readme {args.readme}: {err}") from None
    written = plot_curves(runs, args.plots) if args.plots is not None else []
    if args.readme is None:
        print(text)
    else:
        folder = args.readme.resolve().parent
        images = [Path(os.path.relpath(p.resolve(), folder)).as_posix() for p in written]
        write_readme_section(args.readme, readme_section(text, images))
        print(f"wrote the report into {args.readme}")
    for path in written:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
