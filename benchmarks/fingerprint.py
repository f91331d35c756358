"""Same-seed fingerprints of every variant: a digest of each short run's logged scalars, to
compare two versions of the code (a refactor must leave them identical).

    python benchmarks/fingerprint.py > after.txt                       # this checkout
    python benchmarks/fingerprint.py --code ../old-worktree > before.txt
    diff before.txt after.txt

Each case is ``preset=pendulum`` (Pendulum-P, noise 0.1) for ``--frames`` frames with two
evaluations, one torch thread, seed 0: every variant on SAC, and ``sac`` / ``cadiff`` on TD3
and CrossQ. A line per case: the digest of every ``scalars/**.csv`` (train and eval) and
the final clean return.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

#: Cases beyond the variants' defaults: the window encoder (``network.encoder=window``).
WINDOW = "network.encoder=window"


def cases() -> list[str]:
    """Every variant on SAC, then ``sac`` and ``cadiff`` on TD3 and CrossQ, then the
    encoder variants with the window encoder."""
    from typing import get_args

    from recipes.config import Variant

    variants = get_args(Variant)
    return (
        [f"{v}@sac" for v in variants]
        + [f"{v}@{a}" for a in ("td3", "crossq") for v in ("sac", "cadiff")]
        + [f"{v}@sac/{WINDOW}" for v in ("cadiff", "sac_encoder")]
    )


def parse_case(case: str) -> tuple[str, str, list[str]]:
    """``variant[@algo][/override,...]`` -> ``(variant, algo, overrides)``."""
    head, *overrides = case.split("/")
    variant, _, algo = head.partition("@")
    return variant, algo or "sac", overrides


def fingerprint(
    variant: str, algo: str, frames: int, overrides: list[str], exclude: list[str] = ()
) -> tuple[str, str]:
    from recipes.config import CollectorConfig
    from recipes.sac_cadiff import main, make_config

    # segments of half the run, as before the reseed period was its own setting (the
    # checkpoint period then set them), so that every version fingerprints the same run
    if "reseed_every_frames" in CollectorConfig.__dataclass_fields__:
        overrides = [f"collector.reseed_every_frames={frames // 2}", *overrides]

    with tempfile.TemporaryDirectory() as log_dir:
        cfg = make_config(
            "pendulum",
            [
                f"variant={variant}",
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
        )
        summary = main(cfg)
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
    args = parser.parse_args()
    code = args.code.resolve()
    import recipes

    if Path(recipes.__file__).resolve().parent != code / "recipes":
        # another tree: rerun this script there, its packages first on the path
        argv = [sys.executable, __file__, "--code", str(code), "--frames", str(args.frames)]
        argv += ["--cases", args.cases] if args.cases else []
        argv += ["--exclude", args.exclude] if args.exclude else []
        env = {**os.environ, "PYTHONPATH": str(code)}
        raise SystemExit(subprocess.run(argv, env=env, cwd=code).returncode)
    for case in args.cases.split(",") if args.cases else cases():
        variant, algo, overrides = parse_case(case)
        exclude = [part for part in args.exclude.split(",") if part]
        digest, final = fingerprint(variant, algo, args.frames, overrides, exclude)
        print(f"{case if '@' in case else variant + '@sac'} {digest} {final}", flush=True)


if __name__ == "__main__":
    main()
