"""The committed campaign (benchmarks/results/campaign): a run's first two evaluations
reproduce bit-identically from its committed config (slow: reruns the first two evaluations
of the fastest variant's seed-0 run on each tier-1 task); every config loads into today's
schema; docs/results.md's results section is the tables' output, and the README's headline
numbers are its; a 150k run begins as the 50k
run of its name."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recipes import tables
from recipes.config import load_run_config
from recipes.sac_cadiff import main

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "campaign"
PLOTS = "benchmarks/results/campaign/plots"
RESULTS_DOC = "docs/results.md"
#: (group, saved name) -> today's name of an option renamed since (load_run_config maps it)
RENAMED = {("adm", "latent_on_path"): "state_on_path"}
WRITE = (
    f"python recipes/tables.py benchmarks/results/campaign --readme {RESULTS_DOC} --plots {PLOTS}"
)


def committed(variant: str) -> list[Path]:
    return sorted(p.parent for p in RESULTS.glob(f"{variant}_*/config.yaml"))


@pytest.mark.slow
@pytest.mark.parametrize("task", ["HopperBulletEnv-v0", "Walker2DBulletEnv-v0", "AntBulletEnv-v0"])
def test_a_committed_run_reproduces_its_first_two_evaluations(tmp_path, task):
    """Tier 1's sac run of seed 0 on each task, from its config (written before the reseed
    period was its own setting: it loads with its checkpoint period as its segments)."""
    runs = [p for p in committed("sac") if p.name == f"sac_{task}_P_n0.5_r0.5_dauto_s0"]
    assert runs, f"no committed sac run of {task} under {RESULTS}"
    folder = runs[0]
    cfg = load_run_config(folder / "config.yaml")  # options added since take their defaults
    frames = 2 * cfg.eval.every_frames
    cfg.collector.total_frames = frames
    cfg.resume = cfg.code_commit = None  # the code under test records its own commit
    cfg.logger.log_dir = str(tmp_path)
    main(cfg)
    for name in ("return_clean", "return_perturbed"):
        rerun = (tmp_path / folder.name / "scalars" / "eval" / f"{name}.csv").read_text()
        rows = (folder / "scalars" / "eval" / f"{name}.csv").read_text().splitlines()
        assert rerun.splitlines() == rows[:2], name


def test_a_committed_config_loads_into_todays_schema(tmp_path):
    """Every committed campaign config loads: what it saved is kept, options added since take
    their defaults; a config without its code commit, or with a field the schema no longer
    has, is refused naming the field."""
    from omegaconf.errors import ConfigKeyError

    from recipes.config import structured

    configs = sorted(RESULTS.glob("*/config.yaml"))
    assert configs, f"no committed run under {RESULTS}"
    defaults = OmegaConf.to_container(structured())
    for path in configs:
        saved = OmegaConf.to_container(OmegaConf.load(path))
        loaded = OmegaConf.to_container(load_run_config(path))
        assert loaded.keys() == defaults.keys()
        for group, value in saved.items():
            if isinstance(value, dict):
                value = {RENAMED.get((group, k), k): v for k, v in value.items()}
                assert {k: loaded[group][k] for k in value} == value, (path, group)
                assert loaded[group].keys() == defaults[group].keys()
            else:
                assert loaded[group] == value, (path, group)
    saved = OmegaConf.load(configs[0])
    OmegaConf.save(
        OmegaConf.masked_copy(saved, [k for k in saved if k != "code_commit"]),
        tmp_path / "old.yaml",
    )
    with pytest.raises(ValueError, match="code_commit: expected the commit"):
        load_run_config(tmp_path / "old.yaml")
    saved.network.retired_option = 1
    OmegaConf.save(saved, tmp_path / "unknown.yaml")
    with pytest.raises(ConfigKeyError, match="retired_option"):
        load_run_config(tmp_path / "unknown.yaml")


def test_the_results_section_is_the_tables_output_once_tier_1_is_complete():
    """When every run of tier 1's grid has its summary committed, docs/results.md has its
    results section, and that section is ``tables.py --readme docs/results.md --plots
    <PLOTS>`` on the committed runs, to the character, with every learning curve it links
    committed (linked relative to docs/). Before, a section there must match the committed
    runs all the same."""
    doc = (ROOT / RESULTS_DOC).read_text()
    names, missing = tables.grid_runs("campaign_tier1", RESULTS)
    assert len(missing) < len(names), "no committed run has a tier-1 name: has naming changed?"
    if tables.README_START not in doc:
        assert missing, (
            f"tier 1 is complete: put a line {tables.README_START!r} and a line "
            f"{tables.README_END!r} where {RESULTS_DOC}'s results go, then run {WRITE}"
        )
        return
    runs = tables.read_runs(RESULTS)
    plots = tables.plot_paths(runs, RESULTS / "plots")
    missing_plots = [str(p.relative_to(ROOT)) for p in plots if not p.is_file()]
    assert not missing_plots, f"learning curves not committed: {missing_plots}"
    folder = (ROOT / RESULTS_DOC).parent
    images = [Path(os.path.relpath(p, folder)).as_posix() for p in plots]
    body = tables.readme_section(tables.report(runs), images)
    assert doc == tables.with_readme_section(doc, body), (
        f"{RESULTS_DOC}'s results section is not the committed runs' tables: rerun {WRITE}"
    )


def test_the_readmes_headroom_numbers_are_the_results_tables():
    """Every ``mean ± std`` and every gap of the README's headroom summary is in the headroom
    tables of docs/results.md's generated section."""
    import re

    readme = (ROOT / "README.md").read_text()
    doc = (ROOT / RESULTS_DOC).read_text()
    generated = doc.split(tables.README_START)[1].split(tables.README_END)[0]
    headroom = generated.split("### Headroom")[1].split("\n### ")[0]
    tables_part = generated.split("### Headroom")[1]
    summary = readme.split("<!-- headroom: start -->")[1].split("<!-- headroom: end -->")[0]
    pairs = re.findall(r"\d+\.\d ± \d+\.\d", summary)
    gaps = re.findall(r"\+\d+\.\d", summary)
    assert pairs and gaps and headroom
    for number in pairs:
        assert number in tables_part, number
    for gap in gaps:
        assert f"| {gap[1:]} |" in tables_part, gap


def test_the_readmes_headline_numbers_are_the_results_tables():
    """Every ``mean ± std`` of the README's headline table is in docs/results.md's generated
    tables (its row's task, its column's variant)."""
    readme = (ROOT / "README.md").read_text()
    doc = (ROOT / RESULTS_DOC).read_text()
    generated = doc.split(tables.README_START)[1].split(tables.README_END)[0]
    final = generated.split("### Final clean return per variant")[1].split("###")[0]
    table = {}
    for line in final.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| task"):
            header = cells
        elif line.startswith("| ") and "noise=" in line:
            table[cells[0]] = dict(zip(header, cells, strict=True))
    headline = readme.split("<!-- headline: start -->")[1].split("<!-- headline: end -->")[0]
    rows = [line for line in headline.splitlines() if line.startswith("| ") and "Bullet" in line]
    assert len(rows) >= 3
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        task = cells[0].strip("`")
        for variant, cell in zip(
            ["sac", "sac_encoder", "cadiff", "cadiff[paper]"], cells[1:5], strict=True
        ):
            assert table[f"{task} noise=0.5"][variant].startswith(cell), (task, variant, cell)


def prefix_mismatches(longer: Path, shorter: Path) -> list[str]:
    """The runs under ``longer`` whose evaluations do not begin with those of the run of the
    same name under ``shorter`` (runs without a namesake there are not compared)."""
    mismatched = []
    for run in sorted(p.parent for p in longer.glob("*/config.yaml")):
        namesake = shorter / run.name
        if not (namesake / "summary.json").is_file():
            continue
        for name in ("return_clean", "return_perturbed"):
            rows = (run / "scalars" / "eval" / f"{name}.csv").read_text().splitlines()
            first = (namesake / "scalars" / "eval" / f"{name}.csv").read_text().splitlines()
            if rows[: len(first)] != first:
                mismatched.append(f"{run.name}: {name}")
    return mismatched


def test_a_150k_run_begins_as_the_committed_50k_run_with_its_seed(tmp_path):
    """Nothing in a run depends on its budget but where it stops, so each committed run of
    ``campaign_tier2_150k`` or ``campaign_tier2_denoiser_150k`` repeats the committed 50k run
    of its name for 50k frames."""
    for root, rows in ((tmp_path / "short", ["5000,1.0"]), (tmp_path / "long", ["5000,1.5"])):
        for name in ("return_clean", "return_perturbed"):
            path = root / "run_s0" / "scalars" / "eval" / f"{name}.csv"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("\n".join([*rows, "10000,2.0"]) + "\n")
        (root / "run_s0" / "config.yaml").write_text("seed: 0\n")
        (root / "run_s0" / "summary.json").write_text("{}")
    assert prefix_mismatches(tmp_path / "long", tmp_path / "short") == [
        "run_s0: return_clean",
        "run_s0: return_perturbed",
    ]
    (tmp_path / "long" / "run_s0" / "scalars" / "eval" / "return_clean.csv").write_text(
        "5000,1.0\n10000,2.0\n15000,3.0\n"
    )
    assert prefix_mismatches(tmp_path / "long", tmp_path / "short") == ["run_s0: return_perturbed"]
    longer = RESULTS.parent / "campaign_150k"
    committed = sorted(p.parent.name for p in longer.glob("*/config.yaml"))
    grid = {
        name
        for experiment in ("campaign_tier2_150k", "campaign_tier2_denoiser_150k")
        for name in tables.grid_runs(experiment, longer)[0]
    }
    assert set(committed) <= grid, "a 150k run outside its experiments' grids"
    unmatched = [name for name in committed if not (RESULTS / name / "summary.json").is_file()]
    assert not unmatched, f"150k runs without a committed 50k namesake: {unmatched}"
    assert prefix_mismatches(longer, RESULTS) == []
