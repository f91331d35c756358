"""recipes/tables.py: sweep logs (written by TorchRL's CSVLogger) -> the paper's tables."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from recipes.sac_cadiff import make_config
from recipes.tables import delta_table, read_runs, variant_table


def _fake_run(root, variant, seed, delta, returns, overrides=()):
    name = f"{variant}_{seed}_{delta}{''.join(overrides)}"
    fields = [f"variant={variant}", f"seed={seed}", f"adm.delta={delta}", *overrides]
    cfg = make_config("pendulum", fields)
    logger = CSVLogger(exp_name=name, log_dir=str(root))
    for step, value in enumerate(returns, start=1):
        logger.log_scalar("eval/return_clean", value, step=1000 * step)
    OmegaConf.save(cfg, root / name / "config.yaml")


def test_tables_average_final_returns_over_seeds(tmp_path):
    _fake_run(tmp_path, "cadiff", 0, 2, [-900.0, -300.0])
    _fake_run(tmp_path, "cadiff", 1, 2, [-800.0, -500.0])
    _fake_run(tmp_path, "cadiff", 0, 5, [-700.0, -200.0])
    _fake_run(tmp_path, "sac", 0, 2, [-1000.0, -900.0])
    runs = read_runs(tmp_path)
    assert len(runs) == 4
    table = variant_table(runs)
    assert "| Pendulum-v1-P noise=0.1 |" in table
    # cadiff final returns over its three runs: -300, -500, -200 -> mean -333.3
    assert "-333.3 ± 152.8 (n=3)" in table
    assert "-900.0 (n=1)" in table
    grid = delta_table(runs)
    assert grid.splitlines()[0] == "| task | 2 | 5 |"
    assert "-400.0 ± 141.4 (n=2)" in grid and "-200.0 (n=1)" in grid
    _fake_run(tmp_path, "cadiff", 2, 2, [-100.0], ["bisim.form=pairwise"])  # another form
    grid = delta_table(read_runs(tmp_path))
    assert grid.splitlines()[0] == "| task | 2 | 5 | 2 (cadiff[pairwise]) |"
    assert "| -400.0 ± 141.4 (n=2) | -200.0 (n=1) | -100.0 (n=1) |" in grid  # not mixed


def test_labels_name_non_default_form_zeta_grad_and_k0():
    from recipes.tables import variant_label

    assert variant_label(make_config("pendulum", ["variant=cadiff"])) == "cadiff"
    cfg = make_config("pendulum", ["bisim.form=pairwise", "zeta_grad=bisim", "adm.k0=delta"])
    assert variant_label(cfg) == "cadiff[pairwise,zeta_grad=bisim,k0=delta]"
    assert variant_label(make_config("pendulum", ["variant=sac", "bisim.form=pairwise"])) == "sac"


def test_labels_name_the_paper_method_and_denoisers_on_the_path():
    from recipes.tables import variant_label

    assert variant_label(make_config("paper")) == "cadiff[paper]"
    on_pendulum = make_config("paper", ["env.name=Pendulum-v1", "collector.total_frames=24000"])
    assert variant_label(on_pendulum) == "cadiff[paper]"  # the method, not the budget
    assert variant_label(make_config("paper", ["adm.delta=5"])) == "cadiff[on-path,zeta_grad=bisim]"
    assert variant_label(make_config("pendulum", ["adm.state_on_path=true"])) == "cadiff[on-path]"
    # a config written before the option existed: theta was on the path
    old = OmegaConf.to_container(make_config("pendulum"))
    del old["adm"]["state_on_path"]
    assert variant_label(OmegaConf.create(old)) == "cadiff[on-path]"
    # and one written under its former name
    old["adm"]["latent_on_path"] = False
    assert variant_label(OmegaConf.create(old)) == "cadiff"


def test_until_keeps_a_prefix_and_last_averages_the_final_evaluations(tmp_path):
    _fake_run(tmp_path, "cadiff", 0, 2, [-900.0, -600.0, -300.0, -100.0])
    runs = read_runs(tmp_path, until=3000)
    assert [s for s, _ in runs[0]["curve"]] == [1000, 2000, 3000]
    assert "-300.0 (n=1)" in variant_table(runs)
    assert "-600.0 (n=1)" in variant_table(runs, last=3)


def _fake_task_run(root, variant, seed, env, returns, every=5000):
    name = f"{variant}_{env}_{seed}"
    cfg = make_config("default", [f"variant={variant}", f"seed={seed}", f"env.name={env}"])
    logger = CSVLogger(exp_name=name, log_dir=str(root))
    for step, value in enumerate(returns, start=1):
        logger.log_scalar("eval/return_clean", value, step=every * step)
    OmegaConf.save(cfg, root / name / "config.yaml")


def test_reference_tables_compare_at_equal_frames_beside_the_published_lines(tmp_path):
    from recipes.ranking import normalised, reference_tables

    hopper = "HopperBulletEnv-v0"
    _fake_task_run(tmp_path, "sac", 0, hopper, [20.0, 40.0, 60.0])
    _fake_task_run(tmp_path, "sac", 1, hopper, [30.0, 50.0])  # a run that stopped earlier
    _fake_task_run(tmp_path, "cadiff", 0, hopper, [10.0, 100.0, 500.0])
    _fake_task_run(tmp_path, "sac", 0, "Pendulum-v1", [-900.0])  # no reference lines: left out
    table = reference_tables(read_runs(tmp_path))
    assert table.startswith("### HopperBulletEnv-v0-P, noise 0.5: 10,000 frames")
    assert "Pendulum" not in table
    # at 10k frames: sac finals 40 and 50, means 30 and 40; cadiff 100 and 55
    assert "| sac | 45.0 ± 7.1 (n=2) | 35.0 ± 7.1 (n=2) | 0.010 |" in table
    assert "| cadiff | 100.0 (n=1) | 55.0 (n=1) |" in table
    assert "| paper's CaDiff (Table III: 600k iterations, delta=2) | 24.18 |" in table
    assert "| Markovian SAC on -P (pomdp-baselines, clean, 1.5M steps) | 477.911 |" in table
    assert normalised(19.9634, hopper) == 0.0 and normalised(2434.0, hopper) == 1.0
    assert "| full-observation SAC (pomdp-baselines, clean, 1.5M steps) | 2434 | | 1.000 |" in table


def test_labels_name_the_algo_and_the_recurrent_control_options():
    from recipes.tables import variant_label

    label = lambda method: variant_label(make_config("pendulum", method=method))  # noqa: E731
    assert label("sac_encoder") == "sac_encoder"
    assert label("sac_encoder_separate") == "sac_encoder[separate]"
    assert label("sac_encoder_slices") == "sac_encoder[blocks=0+64]"
    assert label("td3_gru") == "sac_encoder@td3[separate,blocks=0+64]"


def test_permutation_p_counts_the_splits_at_least_as_far_apart():
    from recipes.tables import permutation_p

    assert permutation_p([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == 1 / 20  # the one extreme split
    # [1, 5, 6] vs [2, 3, 4]: gap 1, i.e. a triple summing to >= 12: 456, 356, 256, 346, 156,
    # 246, 345
    assert permutation_p([1.0, 5.0, 6.0], [2.0, 3.0, 4.0]) == 7 / 20
    # no gap: of the 6 splits of [2, 3, 2, 3] only {2, 2} against {3, 3} falls below it
    assert permutation_p([2.0, 3.0], [2.0, 3.0]) == 5 / 6
    assert permutation_p([10.0, 20.0], [0.0, 1.0, 2.0]) == 1 / 10


def test_ranking_orders_by_final_return_and_separates_only_outside_the_spread(tmp_path):
    from recipes.tables import ranking_tables

    hopper = "HopperBulletEnv-v0"
    for seed, (sac, enc, cad) in enumerate(
        [(20.0, 70.0, 60.0), (22.0, 90.0, 95.0), (21.0, 80.0, 40.0)]
    ):
        _fake_task_run(tmp_path, "sac", seed, hopper, [10.0, sac])
        _fake_task_run(tmp_path, "sac_encoder", seed, hopper, [10.0, enc])
        _fake_task_run(tmp_path, "cadiff", seed, hopper, [10.0, cad])
    table = ranking_tables(read_runs(tmp_path)).splitlines()
    assert table[0] == "### HopperBulletEnv-v0-P, noise 0.5: 10,000 frames, final clean return"
    assert table[4] == "| 1 | sac_encoder | 0, 1, 2 | 80.0 ± 10.0 (n=3) | | | leads |"
    # cadiff 65 (40, 60, 95): gap 15, i.e. a triple of {40, 60, 70, 80, 90, 95} summing to
    # >= 240: {95, 90, 80}, {95, 90, 70}, {95, 90, 60}, {95, 80, 70}, {90, 80, 70}: 5 of 20
    within = "15.0 | 0.25 | within the seeds' spread |"
    assert table[5] == f"| 2 | cadiff | 0, 1, 2 | 65.0 ± 27.8 (n=3) | {within}"
    assert (
        table[6]
        == "| 3 | sac | 0, 1, 2 | 21.0 ± 1.0 (n=3) | 59.0 | 0.05 | outside the seeds' spread |"
    )
    assert table[8] == (
        "HopperBulletEnv-v0-P, noise 0.5: sac_encoder leads (seeds 0, 1, 2)."
        " Within the seeds' spread of it: cadiff (p 0.25)."
        " Below it, outside the seeds' spread: sac (p 0.05)."
    )
    _fake_task_run(tmp_path, "dbc", 1, hopper, [10.0, 99.0])  # one seed, ahead of all
    table = ranking_tables(read_runs(tmp_path)).splitlines()
    assert table[4] == "| 1 | dbc | 1 | 99.0 (n=1) | | | leads |"
    assert table[9].startswith("HopperBulletEnv-v0-P, noise 0.5: dbc leads (seed 1). Within")
    assert "Below it" not in table[9]  # one seed against three: p >= 0.25


def test_plots_one_png_per_task(tmp_path):
    pytest.importorskip("matplotlib")  # the optional `plots` extra
    from recipes.tables import plot_curves

    _fake_task_run(tmp_path / "runs", "sac", 0, "HopperBulletEnv-v0", [20.0, 40.0])
    _fake_task_run(tmp_path / "runs", "sac", 1, "HopperBulletEnv-v0", [30.0, 50.0])
    _fake_task_run(tmp_path / "runs", "cadiff", 0, "Pendulum-v1", [-900.0])  # no reference lines
    written = plot_curves(read_runs(tmp_path / "runs"), tmp_path / "plots")
    names = sorted(p.name for p in written)
    assert names == ["HopperBulletEnv-v0-P_noise0.5.png", "Pendulum-v1-P_noise0.5.png"]
    assert all(p.stat().st_size > 1000 for p in written)


def test_readme_option_rewrites_only_its_section_with_the_report(tmp_path, monkeypatch, capsys):
    from recipes import tables

    _fake_task_run(tmp_path / "runs", "sac", 0, "HopperBulletEnv-v0", [20.0, 40.0])
    _fake_task_run(tmp_path / "runs", "cadiff", 0, "HopperBulletEnv-v0", [30.0, 60.0])
    readme = tmp_path / "README.md"
    section = f"{tables.README_START}\nold numbers\n{tables.README_END}"
    stale = f"# Title\n\n## Results\n\n{section}\n\nkept\n"
    readme.write_text(stale)
    monkeypatch.setattr("sys.argv", ["tables.py", str(tmp_path / "runs"), "--readme", str(readme)])
    tables.main()
    assert "wrote the report into" in capsys.readouterr().out
    written = readme.read_text()
    head, rest = written.split(tables.README_START)
    body, tail = rest.split(tables.README_END)
    assert head == "# Title\n\n## Results\n\n" and tail == "\n\nkept\n"
    report = tables.report(tables.read_runs(tmp_path / "runs"))
    assert body.strip("\n") == tables.readme_section(report)
    # headings one level down, the rest line for line
    lines = body.strip("\n").splitlines()
    assert lines[0] == "### Per task, beside the paper's and pomdp-baselines' lines"
    assert "#### HopperBulletEnv-v0-P, noise 0.5: 10,000 frames, final clean return" in body
    assert len(lines) == len(report.splitlines())
    assert "| 1 | cadiff | 0 | 60.0 (n=1) | | | leads |" in body
    assert "Learning curves" not in body  # no --plots, no images
    linked = tables.readme_section("## A\n| x |", ["plots/a_noise0.5.png", "plots/b.png"])
    assert linked == (
        "### A\n| x |\n\n### Learning curves\n\n"
        "![a_noise0.5](plots/a_noise0.5.png)\n\n![b](plots/b.png)"
    )
    for bad in ("no markers", f"{tables.README_END}\n{tables.README_START}", stale + stale):
        with pytest.raises(ValueError, match="readme: expected one line"):
            tables.with_readme_section(bad, "x")
    crlf = stale.replace("\n", "\r\n")  # a file with Windows line endings keeps them
    assert tables.with_readme_section(crlf, "a\nb") == (
        f"# Title\r\n\r\n## Results\r\n\r\n{tables.README_START}\r\n\r\na\r\nb\r\n\r\n"
        f"{tables.README_END}\r\n\r\nkept\r\n"
    )


def test_readme_option_refuses_a_file_without_its_markers_before_drawing(tmp_path, monkeypatch):
    from recipes import tables

    _fake_task_run(tmp_path / "runs", "sac", 0, "HopperBulletEnv-v0", [20.0, 40.0])
    readme = tmp_path / "README.md"
    readme.write_text("# no section here\n")
    argv = ["tables.py", str(tmp_path / "runs"), "--readme", str(readme)]
    drawn = []
    monkeypatch.setattr(tables, "plot_curves", lambda runs, out: drawn.append(out) or [])
    monkeypatch.setattr("sys.argv", [*argv, "--plots", str(tmp_path / "plots")])
    with pytest.raises(SystemExit, match=r"--readme .*README.md: readme: expected one line"):
        tables.main()
    assert not drawn and readme.read_text() == "# no section here\n"


def test_readme_links_the_curves_plot_curves_wrote_relative_to_the_readme(tmp_path, monkeypatch):
    """Without matplotlib: ``main`` links the paths ``plot_curves`` returns, relative to the
    README's folder, in ``plot_paths``' order (the README test reads them from there)."""
    from recipes import tables

    runs = tmp_path / "results" / "campaign"
    _fake_task_run(runs, "sac", 0, "HopperBulletEnv-v0", [20.0, 40.0])
    _fake_task_run(runs, "sac", 0, "AntBulletEnv-v0", [300.0, 400.0])
    monkeypatch.setattr(tables, "plot_curves", tables.plot_paths)  # the paths, none drawn
    readme = tmp_path / "docs" / "README.md"
    readme.parent.mkdir()
    readme.write_text(f"{tables.README_START}\n{tables.README_END}\n")
    argv = ["tables.py", str(runs), "--readme", str(readme), "--plots", str(runs / "plots")]
    monkeypatch.setattr("sys.argv", argv)
    tables.main()
    assert readme.read_text().endswith(
        "### Learning curves\n\n"
        "![AntBulletEnv-v0-P_noise0.5](../results/campaign/plots/AntBulletEnv-v0-P_noise0.5.png)"
        "\n\n![HopperBulletEnv-v0-P_noise0.5]"
        "(../results/campaign/plots/HopperBulletEnv-v0-P_noise0.5.png)"
        f"\n\n{tables.README_END}\n"
    )


def test_readme_with_plots_links_each_drawn_curve_relative_to_the_readme(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")  # the optional `plots` extra
    from recipes import tables

    runs = tmp_path / "results" / "campaign"
    _fake_task_run(runs, "sac", 0, "HopperBulletEnv-v0", [20.0, 40.0])
    _fake_task_run(runs, "sac", 0, "AntBulletEnv-v0", [300.0, 400.0])
    readme = tmp_path / "README.md"
    readme.write_text(f"{tables.README_START}\n{tables.README_END}\n")
    argv = ["tables.py", str(runs), "--readme", str(readme), "--plots", str(runs / "plots")]
    monkeypatch.setattr("sys.argv", argv)
    tables.main()
    drawn = tables.plot_paths(tables.read_runs(runs), runs / "plots")
    assert [p.name for p in drawn] == [
        "AntBulletEnv-v0-P_noise0.5.png",
        "HopperBulletEnv-v0-P_noise0.5.png",
    ]
    assert all(p.is_file() for p in drawn)
    body = readme.read_text().split(tables.README_START)[1].split(tables.README_END)[0]
    assert body.rstrip("\n").endswith(
        "### Learning curves\n\n"
        "![AntBulletEnv-v0-P_noise0.5](results/campaign/plots/AntBulletEnv-v0-P_noise0.5.png)\n\n"
        "![HopperBulletEnv-v0-P_noise0.5](results/campaign/plots/HopperBulletEnv-v0-P_noise0.5.png)"
    )


def test_grid_runs_names_each_run_of_the_sweep_and_the_unfinished_ones(tmp_path):
    from recipes.tables import grid_runs

    done = "sac_encoder_Walker2DBulletEnv-v0_P_n0.5_r0.5_dauto_s1"
    (tmp_path / done).mkdir()
    (tmp_path / done / "summary.json").write_text("{}")
    (tmp_path / "sac_HopperBulletEnv-v0_P_n0.5_r0.5_dauto_s0").mkdir()  # started, not finished
    names, unfinished = grid_runs("campaign_tier1", tmp_path)
    assert len(names) == len(set(names)) == 36  # 4 methods x 3 tasks x 3 seeds, no collision
    assert names[:2] == [
        "sac_HopperBulletEnv-v0_P_n0.5_r0.5_dauto_s0",
        "sac_HopperBulletEnv-v0_P_n0.5_r0.5_dauto_s1",
    ]  # the sweep's order: method outermost, then task, then seed
    assert names[-1] == "cadiff_zbisim_AntBulletEnv-v0_P_n0.5_r0.5_d2_s2"  # method=paper
    assert unfinished == [name for name in names if name != done]


def test_headroom_runs_get_their_own_table_and_stay_out_of_the_ranking(tmp_path):
    """sac_encoder with one input clean: labelled by its reward noise, compared with the
    control (both noisy) at equal frames, and left out of the variants' ranking."""
    from recipes.tables import report

    for seed, (noisy, clean_obs, clean_reward) in enumerate(
        [(-900, -300, -880), (-800, -250, -760)]
    ):
        _fake_run(tmp_path, "sac_encoder", seed, 2, [-1000.0, noisy])
        _fake_run(tmp_path, "sac_encoder", seed, 2, [-900.0, clean_obs], ["env.obs_noise=0"])
        _fake_run(tmp_path, "sac_encoder", seed, 2, [-950.0, clean_reward], ["env.reward_noise=0"])
    runs = read_runs(tmp_path)
    labels = {(r["noise"], r["reward_noise"]): r["variant"] for r in runs}
    assert labels[(0.0, 0.1)] == "sac_encoder[reward_noise=0.1]"
    assert labels[(0.1, 0.0)] == "sac_encoder[reward_noise=0]"
    text = report(runs)
    headroom = text.split("## Headroom")[1]
    assert "| both noisy (0.1) | 0, 1 | -850.0 ± 70.7 (n=2) |" in headroom
    # clean observations: finals -300, -250 against -900, -800: +575.0, p = 1/6 (2 vs 2 seeds)
    assert "| clean observations (rewards 0.1) | 0, 1 | -275.0 ± 35.4 (n=2) |" in headroom
    assert "| 575.0 | 0.17 | within the seeds' spread |" in headroom
    assert "| clean rewards (observations 0.1) | 0, 1 | -820.0 ± 84.9 (n=2) |" in headroom
    ranking = text.split("## Which variant leads")[1].split("## Final clean return")[0]
    assert "reward_noise" not in ranking and "sac_encoder" in ranking
