"""Shared-memory hygiene (arc_servo.shm): Fast DDS files and dead launchers' checkpoints."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from arc_servo.shm import CKPT_PREFIX, WORK_PREFIX, clean_shm


def test_removes_unused_fastdds_files_and_dead_checkpoints(tmp_path: Path) -> None:
    stale = tmp_path / 'fastdds_port7400'
    stale.write_bytes(b'x')
    other = tmp_path / 'not_ours'
    other.write_bytes(b'x')
    held = tmp_path / 'fastdds_held'
    held.write_bytes(b'x')
    dead = subprocess.run([sys.executable, '-c', 'import os; print(os.getpid())'], capture_output=True,
                          text=True, check=True)
    dead_ckpt = tmp_path / f'{CKPT_PREFIX}{dead.stdout.strip()}_abc'
    live_ckpt = tmp_path / f'{CKPT_PREFIX}{os.getpid()}_abc'
    for d in (dead_ckpt, live_ckpt):
        d.mkdir()
        (d / 'arc_controller_estimates.json').write_text('{}')
    work = tmp_path / 'tmp'
    dead_work, live_work = work / f'{WORK_PREFIX}{dead.stdout.strip()}_x', work / f'{WORK_PREFIX}{os.getpid()}_x'
    for d in (dead_work, live_work):
        d.mkdir(parents=True)
        (d / 'params.yaml').write_text('{}')
    with open(held, 'rb'):                      # a live process (this one) has it open
        report = clean_shm(tmp_path, work_root=work)
    assert report.removed == 1 and report.in_use == 1 and report.checkpoints_removed == 1
    assert report.work_removed == 1
    assert not stale.exists() and held.exists() and other.exists()
    assert not dead_ckpt.exists() and live_ckpt.exists()
    assert not dead_work.exists() and live_work.exists()
