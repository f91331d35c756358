"""recipes/tables.py: sweep logs (written by TorchRL's CSVLogger) -> the paper's tables."""

from __future__ import annotations

from omegaconf import OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from recipes.sac_cadiff import make_config
from recipes.tables import delta_table, read_runs, variant_table


def _fake_run(root, variant, seed, delta, returns):
    name = f"{variant}_{seed}_{delta}"
    cfg = make_config("pendulum", [f"variant={variant}", f"seed={seed}", f"adm.delta={delta}"])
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


def test_labels_name_non_default_form_zeta_grad_and_k0():
    from recipes.tables import variant_label

    assert variant_label(make_config("pendulum", ["variant=cadiff"])) == "cadiff"
    cfg = make_config("pendulum", ["bisim.form=pairwise", "zeta_grad=bisim", "adm.k0=delta"])
    assert variant_label(cfg) == "cadiff[pairwise,zeta_grad=bisim,k0=delta]"
    assert variant_label(make_config("pendulum", ["variant=sac", "bisim.form=pairwise"])) == "sac"
