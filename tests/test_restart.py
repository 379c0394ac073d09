"""Restarts with one command: train.py --resume=auto, alone and under torchrun --max-restarts.

The resume=auto decisions (fresh / continue / refuse) are checked in-process through conftest.py's `call_main`
on runs of one or two steps; the killed worker through the real torchrun, on the smallest run the smoke
preset allows (two 80x48 frames, a 16x16 BEV, a checkpoint every two steps), killed from outside."""
import os
import re
import signal
import time

import pytest
import torch

import train
from conftest import running_children, start_torchrun, wait_torchrun

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the smoke preset shrunk further: 1 train scene of 2 frames (one global batch of 2), 1 val scene, 80x48 images,
# a 16x16 BEV grid, no figures
TINY = ['--smoke', '--threads=1', '--image_scale=0.05', '--train_scenes=1', '--frames_per_scene=2', '--val_scenes=1',
        '--bev_h=16', '--bev_w=16', '--no-viz']


def load(path):
    return torch.load(path, map_location='cpu', weights_only=True)


@pytest.fixture
def in_process():
    """train.main changes process-wide torch state (threads, flush-denormal, the RNG): put it back afterwards."""
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)  # torch's default
    torch.set_rng_state(rng)


def test_resume_auto_starts_fresh_continues_and_refuses_another_run(tmp_path, call_main, in_process):
    out = str(tmp_path / 'run')
    ckpt = os.path.join(out, 'checkpoint.pt')
    # no checkpoint yet: a fresh run, and the log says so
    rc, stdout, err = call_main(train.main, *TINY, '--threads=2', '--resume=auto', '--steps=1', '--out', out)
    assert rc == 0, err
    assert '--resume=auto: no checkpoint' in stdout and 'resumed from' not in stdout
    first = load(ckpt)
    assert first['step'] == 1
    # the same command, one step further: continues from step 1 (a temp file of a save cut off by a kill goes)
    cut = os.path.join(out, '.tmp-12345')  # utils.write_atomic's temp file
    with open(cut, 'wb') as f:
        f.write(b'half a checkpoint')
    rc, stdout, err = call_main(train.main, *TINY, '--threads=2', '--resume=auto', '--steps=2', '--out', out)
    assert rc == 0, err
    assert f'resumed from {ckpt} at step 1' in stdout and 'no checkpoint' not in stdout
    assert 'trained 1 steps' in stdout and f'removed {cut}' in stdout
    assert load(ckpt)['step'] == 2 and not os.path.exists(cut)
    assert any(not torch.equal(first['model'][k], v) for k, v in load(ckpt)['model'].items())  # it trained
    log = open(os.path.join(out, 'log.txt')).read()  # the log keeps both starts
    assert log.count('--resume=auto: no checkpoint') == 1 and log.count('resumed from') == 1
    # a checkpoint of another run (variant, seed, recipe, preset) in OUT: one line, exit 2, nothing touched
    before, files = open(ckpt, 'rb').read(), sorted(os.listdir(out))
    for args, message in (([*TINY, '--baseline'], 'gt_bev_weight'), ([*TINY, '--seed', '3'], 'seed'),
                          ([*TINY, '--lr=0.1'], 'lr'), (['--tiny'], 'preset')):
        rc, _, err = call_main(train.main, *args, '--resume=auto', '--out', out)
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert open(ckpt, 'rb').read() == before and sorted(os.listdir(out)) == files


def test_resume_auto_refuses_a_bad_checkpoint_and_touches_nothing(tmp_path, call_main):
    cases = {'corrupt': (b'not a checkpoint', 'cannot be read'),
             'foreign': (None, 'not a train.py checkpoint')}
    for name, (data, message) in cases.items():
        d = tmp_path / name
        d.mkdir()
        if data is None:
            torch.save({'state_dict': {'w': torch.zeros(2)}}, d / 'checkpoint.pt')  # someone else's file
        else:
            (d / 'checkpoint.pt').write_bytes(data)
        data = (d / 'checkpoint.pt').read_bytes()
        rc, _, err = call_main(train.main, '--smoke', '--resume=auto', '--out', str(d))
        assert rc == 2 and message in err and 'Traceback' not in err, err
        assert len(err.strip().splitlines()) == 1
        assert (d / 'checkpoint.pt').read_bytes() == data and sorted(os.listdir(d)) == ['checkpoint.pt']


@pytest.mark.parametrize('args, message', [
    (['--resume=yes'], '--resume'),
    (['--resume=auto', '--overwrite'], '--overwrite'),
])
def test_resume_flag_errors(args, message, tmp_path, call_main):
    rc, _, err = call_main(train.main, '--smoke', *args, '--out', str(tmp_path / 'x'))
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(tmp_path / 'x')


def test_torchrun_restarts_a_killed_worker_bit_identically(tmp_path):
    """torchrun --max-restarts: once the first checkpoint exists, the test SIGKILLs worker RANK 1 from outside (as a
    crashed or preempted worker dies: no handler runs); the group restarts with the same command, resumes from the
    last checkpoint and ends with the weights of an uninterrupted 2-process run. Both jobs run at once
    (--standalone: each on a free port)."""
    argv = ['--nproc_per_node=2', '--max-restarts=3', os.path.join(ROOT, 'train.py'), *TINY, '--steps=8',
            '--resume=auto']
    jobs = {name: start_torchrun(argv + ['--out', str(tmp_path / name)], tmp_path / f'{name}.out')
            for name in ('whole', 'killed')}
    ckpt, deadline = tmp_path / 'killed' / 'checkpoint.pt', time.time() + 180
    while not ckpt.exists() and jobs['killed'].poll() is None and time.time() < deadline:
        time.sleep(0.01)
    victims = [pid for pid, rank in running_children(jobs['killed'].pid) if rank == '1']
    assert ckpt.exists() and victims, 'the killed job ended or hung before its first checkpoint'
    os.kill(victims[0], signal.SIGKILL)
    for name, job in jobs.items():
        rc, out = wait_torchrun(job)
        assert rc == 0, out[-3000:]
    out = (tmp_path / 'killed.out').read_text()
    assert 'exitcode: -9' in out, out[-3000:]  # torchrun saw the SIGKILL
    log = (tmp_path / 'killed' / 'log.txt').read_text()  # a failure below shows both, to tell why
    assert log.count('--resume=auto: no checkpoint') == 1, log + out[-3000:]
    resumed = re.search(rf'resumed from {re.escape(str(ckpt))} at step (\d+) \(torchrun restart 1\)', log)
    assert resumed and 2 <= int(resumed.group(1)) < 8, log + out[-3000:]  # the kill came before the end
    assert 'resumed from' not in (tmp_path / 'whole' / 'log.txt').read_text()
    a, b = load(tmp_path / 'whole' / 'checkpoint.pt'), load(ckpt)
    assert a['step'] == b['step'] == 8 and a['model'].keys() == b['model'].keys()
    for k in a['model']:
        assert torch.equal(a['model'][k], b['model'][k]), k
