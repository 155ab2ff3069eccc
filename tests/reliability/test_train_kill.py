"""SIGKILL a training run anywhere - mid-epoch, mid-checkpoint-write, between the files of an epoch
end - and `--resume` ends exactly where an uninterrupted run with the same seed ends."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from poselectr.cli import main


def _args(rel, data, out, resume: bool) -> list[str]:
    return [*rel.TRAIN, "--data", str(data), "--out", str(out), *(["--resume"] if resume else [])]


def test_kills_at_exact_points_of_the_file_writes_then_resume_matches(
        rel, small_bop, reference_run, tmp_path):
    ref, _ = reference_run
    out = tmp_path / "run"
    # (where the process is frozen and killed, (epoch, step) that last.pt must then hold)
    chain = [
        # inside the write of the 3rd step checkpoint, 64 KiB in: the 2nd must survive whole
        ({"name": "last.pt", "nth": 3, "after_bytes": 1 << 16}, (0, 2)),
        # inside the write of epoch 1's best.pt: written before last.pt, so last.pt is still
        # the step-4 checkpoint and the resumed run redoes the epoch end
        ({"name": "best.pt", "nth": 1, "after_bytes": 1 << 16}, (0, 4)),
        # epoch 1's checkpoints are on disk, its metrics line not yet (the 1st metrics.jsonl
        # write is the resumed run's rewrite of the log from last.pt's history)
        ({"name": "metrics.jsonl", "nth": 2, "after_bytes": 0}, (1, 0)),
        # 1 MiB into the 2nd step checkpoint of epoch 2
        ({"name": "last.pt", "nth": 2, "after_bytes": 1 << 20}, (1, 1)),
    ]
    for i, (point, expected) in enumerate(chain):
        marker, log = tmp_path / f"marker{i}", tmp_path / f"log{i}.txt"
        proc = rel.launch(_args(rel, small_bop, out, resume=i > 0), log, point, marker)
        where = rel.wait_marker(proc, marker, log)
        rel.kill(proc)
        assert proc.returncode == -9
        last = rel.check_left_on_disk(out)
        assert last is not None, f"kill {i} at {where}: no last.pt"
        assert (last["epoch"], last["step_in_epoch"]) == expected, f"kill {i} at {where}"
    assert main(_args(rel, small_bop, out, resume=True)) == 0
    rel.assert_same_training(out, ref)


def test_sigkill_at_random_times_then_resume_matches(rel, small_bop, reference_run, tmp_path):
    ref, _ = reference_run
    seed = int(os.environ.get("POSELECTR_KILL_SEED", "8"))
    rng = np.random.default_rng(seed)
    out = tmp_path / "run"
    states = []
    for i in range(3):
        log = tmp_path / f"log{i}.txt"
        proc = rel.launch(_args(rel, small_bop, out, resume=(out / "last.pt").exists()), log)
        t0 = time.monotonic()
        # kill once training has started (imports take seconds), at a random moment of it
        while b"training edge/full" not in log.read_bytes() and proc.poll() is None:
            assert time.monotonic() - t0 < 120, log.read_text()
            time.sleep(0.02)
        time.sleep(rng.uniform(1.5, 5.0))  # 2-core dev box: 1st checkpoint ~2.4 s in, end ~5.7 s
        rel.kill(proc)
        last = rel.check_left_on_disk(out)
        states.append(None if last is None else (last["epoch"], last["step_in_epoch"]))
    assert main(_args(rel, small_bop, out, resume=(out / "last.pt").exists())) == 0
    rel.assert_same_training(out, ref)
    print(f"seed {seed}: last.pt after each kill {states}")


def test_resume_refuses_a_damaged_last_checkpoint(rel, small_bop, reference_run, tmp_path, capsys):
    """A last.pt damaged by something other than our writer (disk full, a copy cut short) is a
    one-line error naming the file, not a traceback."""
    ref, _ = reference_run
    out = tmp_path / "run"
    out.mkdir()
    data = (ref / "last.pt").read_bytes()
    (out / "last.pt").write_bytes(data[: len(data) // 2])
    assert main(_args(rel, small_bop, out, resume=True)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "last.pt" in err[0]
    assert "truncated" in err[0]


@pytest.mark.parametrize("point", [{"name": "last.pt", "nth": 1, "after_bytes": 0}])
def test_kill_before_the_first_checkpoint_leaves_nothing_to_resume(rel, small_bop, tmp_path,
                                                                  point, capsys):
    out = tmp_path / "run"
    proc = rel.launch(_args(rel, small_bop, out, resume=False), tmp_path / "log.txt", point,
                      tmp_path / "marker")
    rel.wait_marker(proc, tmp_path / "marker", tmp_path / "log.txt")
    rel.kill(proc)
    assert rel.check_left_on_disk(out) is None
    assert main(_args(rel, small_bop, out, resume=True)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --resume: no checkpoint at {out / 'last.pt'}; start without --resume"]
