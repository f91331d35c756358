"""``resume=auto``: a run continues from its folder's checkpoint, a finished run is skipped,
a SIGKILL at any moment costs at most the segment since the last checkpoint."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_helpers import TINY, tiny

from recipes import checkpoint, rundir
from recipes.checkpoint import CheckpointMismatch
from recipes.sac_cadiff import Trainer, main

ROOT = Path(__file__).resolve().parents[1]


def scalars(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): p.read_text() for p in sorted(folder.rglob("scalars/**/*.csv"))
    }


def test_auto_continues_a_stopped_run_and_skips_a_finished_one(tmp_path):
    straight = main(tiny(tmp_path / "a", "sac"))
    first = main(tiny(tmp_path / "b", "sac", "resume=auto", "stop_after_frames=200"))
    assert first["frames"] == 200
    (folder,) = (tmp_path / "b").iterdir()
    # rows a killed segment logged past the checkpoint, the last one cut short by the kill
    with (folder / "scalars" / "eval" / "return_clean.csv").open("a") as f:
        f.write("300,-1.5\n4")  # (the last row: cut after its first digit)
    resumed = main(tiny(tmp_path / "b", "sac", "resume=auto"))
    assert resumed["frames"] == 400
    assert {k: v for k, v in resumed.items() if k != "fps"} == {
        k: v for k, v in straight.items() if k != "fps"
    }
    (reference,) = (tmp_path / "a").iterdir()
    assert scalars(folder) == scalars(reference)
    # finished: skipped without building anything, the summary returned
    mtime = (folder / rundir.CHECKPOINT).stat().st_mtime_ns
    assert main(tiny(tmp_path / "b", "sac", "resume=auto")) == resumed
    assert (folder / rundir.CHECKPOINT).stat().st_mtime_ns == mtime
    # a longer budget continues the finished run
    longer = main(tiny(tmp_path / "b", "sac", "resume=auto", "collector.total_frames=600"))
    assert longer["frames"] == 600
    # ... into the run a 600-frame budget gives from the start: nothing before a run's end
    # depends on its budget (a 150k campaign run's first 50k frames are the 50k run's)
    main(tiny(tmp_path / "c", "sac", "collector.total_frames=600"))
    (from_start,) = (tmp_path / "c").iterdir()
    assert scalars(folder) == scalars(from_start)


def test_auto_starts_afresh_without_a_checkpoint_and_drops_stale_rows(tmp_path):
    cfg = tiny(tmp_path, "sac", "resume=auto")
    stale = rundir.path(cfg) / "scalars" / "eval" / "return_clean.csv"
    stale.parent.mkdir(parents=True)
    stale.write_text("200,-5.0\n")  # a run killed before its first checkpoint
    trainer = Trainer(cfg)
    assert trainer.frames == 0
    assert stale.read_text() == ""


def test_auto_refuses_a_folder_of_another_config_naming_the_field(tmp_path):
    main(tiny(tmp_path, "sac", "resume=auto", "stop_after_frames=200"))
    with pytest.raises(CheckpointMismatch, match=r"optim\.tau: 0\.005 vs 0\.01"):
        main(tiny(tmp_path, "sac", "resume=auto", "optim.tau=0.01"))
    with pytest.raises(CheckpointMismatch, match="code_commit"):
        main(tiny(tmp_path, "sac", "resume=auto", "code_commit=abc"))


def test_a_save_killed_before_its_commit_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    trainer = Trainer(tiny(tmp_path, "sac", "stop_after_frames=200"))
    trainer.run()
    before = checkpoint.read(trainer.ckpt_path)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the process dies after the new buffer folder is written

    trainer.buffer.extend(trainer.buffer[:50].clone())  # the next segment's transitions
    trainer.frames += 50
    monkeypatch.setattr(checkpoint.torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        trainer.save_checkpoint()
    monkeypatch.undo()
    state = checkpoint.read(trainer.ckpt_path)
    assert state["counters"] == before["counters"]
    again = Trainer(tiny(tmp_path, "sac", "resume=auto"))
    assert again.frames == 200 and len(again.buffer) == before["buffer_len"]
    for key, value in state["agent"].items():
        assert torch.equal(value, again.agent.state_dict()[key]), key


#: a tiny Pendulum-P run of 1,000 frames in five segments, as command-line overrides
KILLED_RUN = ["preset=pendulum", *TINY, "collector.total_frames=1000", "resume=auto"]


def _launch(log_dir: Path, variant: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "recipes" / "sac_cadiff.py"),
            f"variant={variant}",
            *KILLED_RUN,
            f"logger.log_dir={log_dir}",
        ],
        cwd=log_dir.parent,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _training_starts(log_dir: Path, proc: subprocess.Popen, after: float) -> float:
    """Wait until ``proc`` has written its run's ``config.yaml`` (its Trainer is built)."""
    while True:
        configs = list(log_dir.glob("*/config.yaml"))
        if configs and configs[0].stat().st_mtime > after:
            return time.perf_counter()
        assert proc.poll() is None, "the run ended before it started training"
        time.sleep(0.02)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["sac", "cadiff"])
def test_a_run_killed_twice_at_random_moments_ends_as_an_uninterrupted_one(tmp_path, variant):
    reference = _launch(tmp_path / "a", variant)
    began = _training_starts(tmp_path / "a", reference, 0.0)
    assert reference.wait(timeout=600) == 0
    training = time.perf_counter() - began  # seconds from a built Trainer to the end
    log_dir, rng = tmp_path / "b", random.Random()
    for _ in range(2):
        ckpts = list(log_dir.glob(f"*/{rundir.CHECKPOINT}"))
        done = checkpoint.read(ckpts[0])["counters"]["frames"] if ckpts else 0
        after = time.time()
        proc = _launch(log_dir, variant)
        _training_starts(log_dir, proc, after)
        time.sleep(rng.uniform(0.0, 0.8 * training * (1 - done / 1000)))
        assert proc.poll() is None, "the kill came after the run ended"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert _launch(log_dir, variant).wait(timeout=600) == 0
    (a,) = (tmp_path / "a").iterdir()
    (b,) = log_dir.iterdir()
    assert (b / rundir.SUMMARY).is_file()
    assert scalars(b) == scalars(a)
