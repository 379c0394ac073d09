import os
import shlex
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Tests are small: two threads match the 2-core CI machine and avoid oversubscription.
torch.set_num_threads(2)


def pytest_addoption(parser):
    parser.addoption('--regen-devkit', action='store_true',
                     help='rerun nuscenes-devkit (DEVKIT_PYTHON) on the metrics fixture cases and rewrite '
                          'tests/devkit_metrics.json')


@pytest.fixture
def call_main(capsys):
    """call_main(main, *argv) -> (exit status, stdout, stderr): a command line's main() run in this process,
    ending as the command line would (argparse errors leave main through sys.exit(2))."""
    def call(main, *argv):
        capsys.readouterr()
        try:
            rc = main(list(argv))
        except SystemExit as e:
            rc = e.code
        out, err = capsys.readouterr()
        return rc, out, err
    return call


@pytest.fixture(scope='session')
def smoke(tmp_path_factory):
    """(clip, baseline): the output directories of one CLIP-BEVFormer and one baseline `train.py --smoke` run
    (subprocesses, as users run it), shared by every test file that needs a trained run (test_train.py,
    test_viz.py) and paid once per session."""
    base = tmp_path_factory.mktemp('smoke')
    dirs = []
    for name, flags in (('clip', []), ('baseline', ['--baseline'])):
        out = str(base / name)
        proc = subprocess.run([sys.executable, os.path.join(ROOT, 'train.py'), '--smoke', *flags, '--out', out],
                              cwd=ROOT, capture_output=True, text=True, timeout=300,
                              env={**os.environ, 'PYTHONUNBUFFERED': '1'})
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        dirs.append(out)
    return tuple(dirs)


def running_children(pid):
    """(pid, RANK) of every live child process of `pid` (Linux /proc; RANK from its environment, '?' without)."""
    found = []
    for entry in os.listdir('/proc') if os.path.isdir('/proc') else ():
        try:
            with open(f'/proc/{entry}/stat') as f:
                ppid = int(f.read().rsplit(')', 1)[1].split()[1])
            if ppid != pid:
                continue
            with open(f'/proc/{entry}/environ', 'rb') as f:
                env = dict(kv.split(b'=', 1) for kv in f.read().split(b'\0') if b'=' in kv)
            found.append((int(entry), env.get(b'RANK', b'?').decode()))
        except (OSError, ValueError, IndexError):
            continue
    return found


def start_torchrun(argv, out_path, env=None):
    """`torchrun --standalone ARGV` started (a free port of its own: suites and jobs can run at once), its output
    and the workers' to out_path -> the job, for wait_torchrun."""
    cmd = [sys.executable, '-m', 'torch.distributed.run', '--standalone', *argv]
    with open(out_path, 'w') as f:
        job = subprocess.Popen(cmd, cwd=ROOT, env=env or os.environ, stdout=f, stderr=subprocess.STDOUT)
    job.argv, job.out_path = argv, out_path
    return job


def wait_torchrun(job, timeout=240):
    """-> (exit status, output) of a start_torchrun job. Past `timeout` seconds the job is stopped and the test
    fails naming the workers still running (pid and RANK) with the output's tail."""
    try:
        job.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        hung = [f'pid {pid} (RANK {rank})' for pid, rank in running_children(job.pid)]
        job.terminate()  # torchrun stops its workers
        try:
            job.wait(timeout=60)
        except subprocess.TimeoutExpired:
            job.kill()
        tail = read_text(job.out_path)[-3000:]
        pytest.fail(f'torchrun {shlex.join(job.argv)} still running after {timeout} s; workers alive: '
                    f'{", ".join(hung) or "none (torchrun itself hung)"}\n{tail}')
    return job.returncode, read_text(job.out_path)


def read_text(path):
    with open(path, errors='replace') as f:
        return f.read()


def run_torchrun(argv, out_path, timeout=240, env=None):
    """start_torchrun, then wait_torchrun -> (exit status, output)."""
    return wait_torchrun(start_torchrun(argv, out_path, env), timeout)


@pytest.fixture
def torchrun():
    """run_torchrun, for the tests that run torchrun."""
    return run_torchrun
