"""Same-seed fingerprints of every variant: a digest of each short run's logged scalars, to
compare two versions of the code (a refactor must leave them identical).

    python benchmarks/fingerprint.py > after.txt                       # this checkout
    python benchmarks/fingerprint.py --code ../old-worktree > before.txt
    diff before.txt after.txt

Each case is ``preset=pendulum`` (Pendulum-P, noise 0.1) for ``--frames`` frames with two
evaluations, one torch thread, seed 0: every variant on SAC, ``sac`` / ``cadiff`` on TD3
and CrossQ, the window encoder, cadiff on the latent and ``method=paper``. A line per case:
the digest of every ``scalars/**.csv`` (train and eval) and the final clean return
(``--resolved``: of what the case builds, without training).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: Cases beyond the variants' defaults: the window encoder (``network.encoder=window``) and
#: cadiff with theta on the latent (``method=cadiff_latent``, the default cadiff before it
#: was the Kalman step on the observation, which the window encoder cannot have).
WINDOW = "network.encoder=window"
LATENT = "adm.state_space=latent"


def cases() -> list[str]:
    """Every variant on SAC, then ``sac`` and ``cadiff`` on TD3 and CrossQ, then the
    encoder variants with the window encoder, then cadiff on the latent and the paper's
    method."""
    from typing import get_args

    from recipes.config import Variant

    variants = get_args(Variant)
    return (
        [f"{v}@sac" for v in variants]
        + [f"{v}@{a}" for a in ("td3", "crossq") for v in ("sac", "cadiff")]
        + [f"cadiff@sac/{LATENT}/{WINDOW}", f"sac_encoder@sac/{WINDOW}"]
        + [f"cadiff@{a}/{LATENT}" for a in ("sac", "td3", "crossq")]
        + ["paper@sac"]
    )


def parse_case(case: str) -> tuple[str, str, list[str]]:
    """``name[@algo][/override,...]`` -> ``(name, algo, overrides)``: ``name`` a variant or a
    ``method=`` of the recipe (``paper``, a denoiser's candidate)."""
    head, *overrides = case.split("/")
    variant, _, algo = head.partition("@")
    return variant, algo or "sac", overrides


def fingerprint(
    name: str,
    algo: str,
    frames: int,
    overrides: list[str],
    exclude: list[str] = (),
    resolved: bool = False,
    keep: Path | None = None,
) -> tuple[str, str]:
    """The case's digest and final clean return; ``resolved``: without training, the digest
    of what the run would build (its resolved settings, the variant's name left out, and
    its agent spec) and its folder name. ``keep``: the run's scalars are copied there, to
    compare two versions file by file where their digests differ."""
    from typing import get_args

    from recipes.config import CollectorConfig, Variant
    from recipes.sac_cadiff import main, make_config

    # a variant by its field (as every version has fingerprinted it), else a method
    method = None if name in get_args(Variant) else name
    variant = [] if method else [f"variant={name}"]

    # segments of half the run, as before the reseed period was its own setting (the
    # checkpoint period then set them), so that every version fingerprints the same run
    if "reseed_every_frames" in CollectorConfig.__dataclass_fields__:
        overrides = [f"collector.reseed_every_frames={frames // 2}", *overrides]

    with tempfile.TemporaryDirectory() as log_dir:
        cfg = make_config(
            "pendulum",
            [
                *variant,
                f"algo={algo}",
                f"collector.total_frames={frames}",
                "collector.init_random_frames=400",
                f"eval.every_frames={frames // 2}",
                "eval.episodes=2",
                f"checkpoint.every_frames={frames // 2}",
                "logger.progress_bar=false",
                f"logger.log_dir={log_dir}",
                "logger.exp_name=run",
                "code_commit=fingerprint",
                *overrides,
            ],
            method=method,
        )
        if resolved:
            from recipes.rundir import default_exp_name
            from recipes.settings import resolve_run

            cfg.logger.exp_name = None
            run = resolve_run(cfg)
            built = {k: v for k, v in run.settings.items() if k != "variant"}
            text = repr(sorted(built.items())) + repr(run.spec)
            name = default_exp_name(cfg).removeprefix(str(cfg.variant))
            return hashlib.sha256(text.encode()).hexdigest()[:16], name
        summary = main(cfg)
        if keep is not None:
            shutil.copytree(Path(log_dir) / "run" / "scalars", keep, dirs_exist_ok=True)
        digest = hashlib.sha256()
        for path in sorted((Path(log_dir) / "run" / "scalars").rglob("*.csv")):
            if any(part in path.name for part in exclude):
                continue
            digest.update(str(path.relative_to(log_dir)).encode() + path.read_bytes())
        return digest.hexdigest()[:16], f"{summary['eval/return_clean']:.6f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--code", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--frames", type=int, default=1600)
    parser.add_argument("--cases", default=None, help="comma-separated variant[@algo][/override]")
    parser.add_argument(
        "--exclude",
        default="",
        help="comma-separated parts of scalar file names left out of the digest (a diagnostic "
        "added since: every other file must stay byte for byte)",
    )
    parser.add_argument(
        "--resolved",
        action="store_true",
        help="no training: a digest of each case's resolved settings and agent spec, and its "
        "run folder's name after the variant (a change of the config alone must leave them)",
    )
    parser.add_argument(
        "--keep", type=Path, default=None, help="copy each case's scalars to KEEP/<case>"
    )
    args = parser.parse_args()
    code = args.code.resolve()
    import recipes

    if Path(recipes.__file__).resolve().parent != code / "recipes":
        # another tree: rerun this script there, its packages first on the path
        argv = [sys.executable, __file__, "--code", str(code), "--frames", str(args.frames)]
        argv += ["--cases", args.cases] if args.cases else []
        argv += ["--exclude", args.exclude] if args.exclude else []
        argv += ["--resolved"] if args.resolved else []
        argv += ["--keep", str(args.keep.resolve())] if args.keep else []
        env = {**os.environ, "PYTHONPATH": str(code)}
        raise SystemExit(subprocess.run(argv, env=env, cwd=code).returncode)
    for case in args.cases.split(",") if args.cases else cases():
        variant, algo, overrides = parse_case(case)
        exclude = [part for part in args.exclude.split(",") if part]
        keep = args.keep / case.replace("/", "+") if args.keep else None
        digest, final = fingerprint(
            variant, algo, args.frames, overrides, exclude, args.resolved, keep
        )
        print(f"{case if '@' in case else variant + '@sac'} {digest} {final}", flush=True)


if __name__ == "__main__":
    main()
