"""Monte Carlo in shards: identical files for any split, a cluster, a dead worker, Ctrl-C and --resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arc_servo.analysis import montecarlo as mc
from arc_servo.cli import main
from arc_servo.errors import ModelError
from arc_servo.scenario import load_scenario
from arc_servo.sim.simulate import draw_plants, simulate_batch

ARGS = ['montecarlo', '--n', '6', '--seed', '5', '--duration', '1.5', '--worst', '2', '--set', 'run.transient=0.5',
        '--no-figures', '--quiet']
FILES = ('summary.json', 'per_plant.csv')


def _files(out: Path) -> dict[str, bytes]:
    names = [*FILES, *(f'worst/{p.name}' for p in sorted((out / 'worst').glob('*.yaml')))]
    return {name: (out / name).read_bytes() for name in names}


@pytest.fixture(scope='module')
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp('ref') / 'mc'
    assert main([*ARGS, '--workers', '1', '--out', str(out)]) == 0
    return _files(out)


def _cli(*extra: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    src = str(Path(__file__).resolve().parents[3] / 'src')
    e = {**os.environ, 'PYTHONPATH': src + os.pathsep + os.environ.get('PYTHONPATH', ''), **(env or {})}
    return subprocess.Popen([sys.executable, '-m', 'arc_servo.cli', *extra], env=e, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f'/proc/{pid}/task').glob('*'):
        try:
            kids += [int(c) for c in (task / 'children').read_text().split()]
        except OSError:
            pass
    return kids


def test_streamed_metrics_equal_the_recorded_batch_exactly() -> None:
    sc = load_scenario('paper').with_overrides(run={'transient': 0.5})
    shard = mc.run_shard(mc.ShardTask(sc.to_dict(), 5, 2, 6, 1.5))
    rec = mc.plant_metrics(simulate_batch(sc, draw_plants(sc, 5, 2, 6), duration=1.5), 0.5)
    for name in (*mc.METRIC_NAMES, 'diverged', 'diverged_at'):
        assert np.array_equal(getattr(shard.metrics, name), getattr(rec, name), equal_nan=True), name


@pytest.mark.parametrize('split', [['--workers', '2', '--shard-size', '2'], ['--workers', '2', '--shard-size', '5'],
                                   ['--workers', '1', '--shard-size', '1']])
def test_files_identical_for_any_split(split: list[str], reference: dict[str, bytes], tmp_path: Path) -> None:
    out = tmp_path / 'mc'
    assert main([*ARGS, *split, '--out', str(out)]) == 0
    assert _files(out) == reference


def test_files_identical_on_a_local_dask_cluster(reference: dict[str, bytes], tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    distributed = pytest.importorskip('distributed')
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host='127.0.0.1',
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith('tcp://127.0.0.1:')
        monkeypatch.setenv('DASK_SCHEDULER_ADDRESS', cluster.scheduler_address)    # the Dask convention
        out = tmp_path / 'mc'
        assert main([*ARGS, '--shard-size', '2', '--out', str(out)]) == 0
    assert _files(out) == reference
    timing = json.loads((out / 'timing.json').read_text())
    assert timing['backend'] == 'dask' and timing['scheduler'] == cluster.scheduler_address


def test_single_process_and_pool_work_without_dask(reference: dict[str, bytes], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, 'distributed', None)     # `import distributed` now fails
    monkeypatch.delenv('DASK_SCHEDULER_ADDRESS', raising=False)
    for workers in ('1', '2'):
        out = tmp_path / f'w{workers}'
        assert main([*ARGS, '--workers', workers, '--shard-size', '3', '--out', str(out)]) == 0
        assert _files(out) == reference
    assert main([*ARGS, '--scheduler', 'local', '--out', str(tmp_path / 'x')]) == 2
    err = capsys.readouterr().err
    assert "pip install 'arc-servo[cluster]'" in err and 'Traceback' not in err
    assert not (tmp_path / 'x').exists()


def test_a_killed_worker_costs_its_shard_only(reference: dict[str, bytes], tmp_path: Path) -> None:
    out = tmp_path / 'mc'
    # longer shards (one plant, 1.5 s each) so that the kill lands while workers are busy
    proc = _cli(*ARGS, '--workers', '2', '--shard-size', '1', '--out', str(out))
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        kids = _children(proc.pid)
        if kids:
            time.sleep(0.3)
            killed = kids[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    _, err = proc.communicate(timeout=120)
    assert killed is not None, 'the run ended before a worker could be killed'
    assert proc.returncode == 0, err
    assert _files(out) == reference
    timing = json.loads((out / 'timing.json').read_text())
    assert timing['restarts'] >= 1 and timing['rerun'] >= 1


def test_ctrl_c_keeps_finished_shards_and_resume_completes(reference: dict[str, bytes], tmp_path: Path) -> None:
    out = tmp_path / 'mc'
    proc = _cli(*ARGS, '--workers', '2', '--shard-size', '1', '--out', str(out))
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        if list((out / 'shards').glob('*.npz')):
            proc.send_signal(signal.SIGINT)
            break
        time.sleep(0.02)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert 'Traceback' not in err and '--resume' in err
    kept = sorted((out / 'shards').glob('*.npz'))
    assert 1 <= len(kept) < 6 and not (out / 'summary.json').exists()
    # the same command again refuses to overwrite the unfinished study
    assert main([*ARGS, '--workers', '2', '--out', str(out)]) == 2
    assert main([*ARGS, '--workers', '2', '--shard-size', '1', '--resume', '--out', str(out)]) == 0
    assert _files(out) == reference
    timing = json.loads((out / 'timing.json').read_text())
    assert timing['shards_resumed'] == len(kept) and timing['shards'] == 6


def test_library_interrupt_and_resume_with_another_n(tmp_path: Path) -> None:
    sc = load_scenario('paper').with_overrides(run={'transient': 0.5})
    seen: list[int] = []

    def stop_after_two(done: int, total: int) -> None:
        seen.append(done)
        if done >= 2:
            raise KeyboardInterrupt

    with pytest.raises(mc.StudyInterrupted) as info:
        mc.run_montecarlo(sc, 4, 5, 1.0, 1, shard_size=1, store=tmp_path, progress=stop_after_two)
    assert (info.value.done, info.value.total) == (2, 4)
    assert len(list((tmp_path / 'shards').glob('*.npz'))) == 2
    # resuming a larger study reuses the two shards; plant i is the same for any n
    full = mc.run_montecarlo(sc, 6, 5, 1.0, 1, store=tmp_path, resume=True)
    assert full.timing()['shards_resumed'] == 2 and full.timing()['shard_size'] == 1
    fresh = mc.run_montecarlo(sc, 6, 5, 1.0, 1, workers=1)
    assert [repr(r) for r in full.rows()] == [repr(r) for r in fresh.rows()]     # repr: nan == nan
    assert full.summary() == fresh.summary()
    with pytest.raises(ModelError, match='seed differs'):
        mc.run_montecarlo(sc, 6, 6, 1.0, 1, store=tmp_path, resume=True)
