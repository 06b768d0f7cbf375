"""Fast DDS shared-memory hygiene.

Fast DDS keeps its shared-memory transport in files under /dev/shm. A process killed
with SIGKILL cannot remove its own, and they pile up. :func:`clean_shm` removes those that
no live process still has open or mapped, so it is safe while other ROS processes run.
It also removes what launchers that died left behind, which a killed launcher cannot remove
itself: their estimate checkpoints (``arc_servo_ckpt_<pid>_*`` folders in /dev/shm) and their
work folders (``arc_servo_run_<pid>_*`` in the temporary directory: the params file; the
logs are in the bag folder, ``arc_servo_ros.supervisor.RunLogs``).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

_PATTERN = re.compile(r'^(fastrtps_|fastdds_|fast_datasharing|sem\.fastrtps_|sem\.fastdds_)')
CKPT_PREFIX = 'arc_servo_ckpt_'
"""Prefix of a launcher's checkpoint folder; the launcher's pid and ``_`` follow."""
WORK_PREFIX = 'arc_servo_run_'
"""Prefix of a launcher's work folder (temporary directory); the launcher's pid and ``_`` follow."""


@dataclass(frozen=True)
class ShmReport:
    """Outcome of a clean-up.

    Attributes:
        found: Fast DDS files present before.
        removed: Files removed (no live user).
        in_use: Files left because a live process uses them.
        checkpoints_removed: Checkpoint folders of dead launchers removed.
        work_removed: Work folders of dead launchers removed.
    """

    found: int
    removed: int
    in_use: int
    checkpoints_removed: int = 0
    work_removed: int = 0


def fastdds_files(root: Path = Path('/dev/shm')) -> list[Path]:
    """Fast DDS shared-memory files under ``root``."""
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if _PATTERN.match(p.name))


def _files_in_use() -> set[str]:
    used: set[str] = set()
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            for fd in os.listdir(f'/proc/{pid}/fd'):
                try:
                    used.add(os.readlink(f'/proc/{pid}/fd/{fd}'))
                except OSError:
                    pass
            with open(f'/proc/{pid}/maps') as fh:
                for line in fh:
                    parts = line.split(None, 5)
                    if len(parts) == 6:
                        used.add(parts[5].strip().removesuffix(' (deleted)'))
        except OSError:
            pass
    return used


def clean_shm(root: Path = Path('/dev/shm'), work_root: Path | None = None) -> ShmReport:
    """Remove Fast DDS shared-memory files that no live process uses, and dead launchers' folders.

    Args:
        root: Folder to clean (``/dev/shm``).
        work_root: Where launchers keep their work folders (default: the temporary directory).

    Returns:
        What was found and removed.
    """
    ckpts = _remove_dead(root, CKPT_PREFIX)
    work = _remove_dead(Path(tempfile.gettempdir()) if work_root is None else work_root, WORK_PREFIX)
    files = fastdds_files(root)
    if not files:
        return ShmReport(0, 0, 0, ckpts, work)
    used = _files_in_use()
    removed = 0
    for f in files:
        if str(f) in used:
            continue
        try:
            f.unlink()
            removed += 1
        except OSError:
            pass
    return ShmReport(len(files), removed, len(files) - removed, ckpts, work)


def _remove_dead(root: Path, prefix: str) -> int:
    """Remove the ``<prefix><pid>_*`` folders in root whose process is gone; how many."""
    if not root.is_dir():
        return 0
    pattern = re.compile(rf'^{re.escape(prefix)}(\d+)_')
    n = 0
    for p in root.iterdir():
        m = pattern.match(p.name)
        if m and p.is_dir() and not Path(f'/proc/{m.group(1)}').exists():
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def main() -> int:
    """``python -m arc_servo.shm``: clean and print a one-line report."""
    r = clean_shm()
    print(f'fast-dds shm files: found {r.found}, removed {r.removed}, remaining (in use) {r.in_use}; '
          f'folders of dead launchers removed: {r.checkpoints_removed} checkpoints, {r.work_removed} work')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
