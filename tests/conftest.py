import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Tests are small: two threads match the 2-core CI machine and avoid oversubscription.
torch.set_num_threads(2)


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
