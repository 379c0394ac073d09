"""train.py end to end: --smoke runs (seconds each) through the real command line, as users run it.

Runs that train go through a subprocess (`run`); inputs rejected before any training are checked in-process
(conftest.py's `call_main`: the same train.main, without the seconds of a fresh interpreter importing torch),
and one of them through the real command line too."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import bevformer
import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args, env_extra=None, cmd=None):
    env = {**os.environ, 'PYTHONUNBUFFERED': '1', **(env_extra or {})}
    proc = subprocess.run((cmd or [sys.executable, os.path.join(ROOT, 'train.py')]) + list(args), cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=300)
    return proc


def ok(proc):
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def load(path):
    return torch.load(path, map_location='cpu', weights_only=True)


def test_smoke_writes_every_output(smoke):
    clip, _ = smoke
    for name in ('checkpoint.pt', 'results_val.json', 'gt_val.json', 'metrics_val.json', 'summary.json', 'log.txt',
                 'losses.jsonl'):
        assert os.path.isfile(os.path.join(clip, name)), name
    ckpt = load(os.path.join(clip, 'checkpoint.pt'))
    assert set(ckpt) == {'model', 'gt_modules', 'optimizer', 'scheduler', 'step', 'config', 'rng'}
    assert ckpt['step'] == 4 and set(ckpt['gt_modules']) == {'gt_bev', 'gt_qi'}
    summary = json.load(open(os.path.join(clip, 'summary.json')))
    for key in ('steps', 'wall_seconds', 'median_step_seconds', 'peak_rss_mb', 'inference_parameters', 'nd_score',
                'mean_ap', 'tp_errors', 'label_aps', 'command'):
        assert key in summary, key
    assert summary['steps'] == 4 and summary['median_step_seconds'] > 0
    results = json.load(open(os.path.join(clip, 'results_val.json')))
    gt = json.load(open(os.path.join(clip, 'gt_val.json')))
    assert set(results) == {'meta', 'results'} and set(results['results']) == set(gt)
    for token, boxes in results['results'].items():
        assert len(boxes) <= 500 and all(b['sample_token'] == token for b in boxes)
    metrics = json.load(open(os.path.join(clip, 'metrics_val.json')))
    assert set(metrics['label_aps']['car']) == {'0.5', '1.0', '2.0', '4.0'}
    assert abs(metrics['nd_score'] - summary['nd_score']) < 1e-12
    # every loss term is logged by name
    log = open(os.path.join(clip, 'log.txt')).read()
    for term in ('loss_cls', 'loss_bbox', 'loss_gt_bev', 'gt_qi.loss_cls', 'gt_qi.loss_bbox', 'NDS'):
        assert term in log, term
    terms = json.loads(open(os.path.join(clip, 'losses.jsonl')).readline())
    assert {'loss_cls', 'd0.loss_cls', 'loss_gt_bev', 'gt_qi.loss_cls', 'gt_qi.d0.loss_bbox'} <= set(terms)


def test_baseline_and_clip_checkpoints_share_the_inference_model(smoke):
    clip, baseline = (load(os.path.join(d, 'checkpoint.pt')) for d in smoke)
    assert clip['model'].keys() == baseline['model'].keys()
    assert all(clip['model'][k].shape == baseline['model'][k].shape for k in clip['model'])
    assert baseline['gt_modules'] == {}
    # a CLIP-BEVFormer checkpoint loads into a plain BEVFormer, strict
    cfg = bevformer.BEVFormerConfig(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in clip['config']['model'].items()})
    model = bevformer.BEVFormer(cfg)
    model.load_state_dict(clip['model'], strict=True)
    assert sum(p.numel() for p in model.parameters()) == json.load(
        open(os.path.join(smoke[0], 'summary.json')))['inference_parameters']


@pytest.mark.parametrize('history', [[], ['--history=stream']], ids=['preset', 'stream'])
def test_resume_is_bit_identical(tmp_path, history):
    once, twice = str(tmp_path / 'once'), str(tmp_path / 'twice')
    ok(run('--smoke', *history, '--steps', '4', '--out', once, '--no-viz'))  # --no-viz: no figures to wait for
    ok(run('--smoke', *history, '--steps', '2', '--out', twice, '--no-viz'))
    assert load(os.path.join(twice, 'checkpoint.pt'))['step'] == 2
    if history:  # the BEVs held for the next frames travel in the checkpoint
        assert len(load(os.path.join(twice, 'checkpoint.pt'))['stream'][0]['bev']) == 2
    ok(run('--smoke', *history, '--resume', '--steps', '4', '--out', twice, '--no-viz'))
    assert not os.path.exists(os.path.join(once, 'viz')) and not os.path.exists(os.path.join(twice, 'viz'))
    a, b = load(os.path.join(once, 'checkpoint.pt')), load(os.path.join(twice, 'checkpoint.pt'))
    assert a['step'] == b['step'] == 4
    for k in a['model']:
        assert torch.equal(a['model'][k], b['model'][k]), k
    for name in a['gt_modules']:
        for k in a['gt_modules'][name]:
            assert torch.equal(a['gt_modules'][name][k], b['gt_modules'][name][k]), (name, k)


def test_torchrun_two_processes(tmp_path):
    out = str(tmp_path / 'ddp')
    torchrun = [sys.executable, '-m', 'torch.distributed.run', '--nproc_per_node=2', '--master_port=29531']
    proc = ok(run('--smoke', '--out', out, '--no-viz', cmd=torchrun + [os.path.join(ROOT, 'train.py')]))
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['steps'] == 4 and summary['command'].startswith('torchrun --nproc_per_node=2')
    assert '2 process(es)' in open(os.path.join(out, 'log.txt')).read()
    # rank 0 alone logs: each step line appears once
    assert proc.stdout.count('step 4/4') == 1
    ckpt = load(os.path.join(out, 'checkpoint.pt'))
    assert len(ckpt['rng']) == 2


def test_eval_only_with_a_masked_camera(smoke):
    clip, _ = smoke
    ckpt = os.path.join(clip, 'checkpoint.pt')
    before = open(os.path.join(clip, 'metrics_val.json')).read()
    ok(run('--eval-only', '--ckpt', ckpt, '--mask-camera', 'random'))
    ok(run('--eval-only', '--ckpt', ckpt, '--mask-camera', 'CAM_FRONT'))
    for tag in ('random', '0'):
        metrics = json.load(open(os.path.join(clip, f'metrics_val_mask{tag}.json')))
        assert 0.0 <= metrics['nd_score'] <= 1.0
    assert open(os.path.join(clip, 'metrics_val.json')).read() == before  # unmasked results kept
    # unmasked eval-only reproduces the training run's own evaluation
    ok(run('--eval-only', '--ckpt', ckpt, '--out', os.path.join(clip, 're')))
    a = json.load(open(os.path.join(clip, 'metrics_val.json')))
    b = json.load(open(os.path.join(clip, 're', 'metrics_val.json')))
    assert a['nd_score'] == b['nd_score'] and a['mean_ap'] == b['mean_ap']


def test_non_finite_loss_stops_and_keeps_the_good_checkpoint(smoke, tmp_path):
    out = str(tmp_path / 'nan')
    shutil.copytree(smoke[0], out)  # a finished run's good checkpoint
    good = open(os.path.join(out, 'checkpoint.pt'), 'rb').read()
    for bad in ('--gt_qi_weight=1e400', '--lr=1e30'):  # an infinite loss term; weights blown up by one step
        proc = run('--smoke', '--overwrite', bad, '--out', out)
        assert proc.returncode == 1 and 'non-finite' in proc.stdout and 'Traceback' not in proc.stderr, proc.stderr
        assert open(os.path.join(out, 'checkpoint.pt'), 'rb').read() == good


@pytest.mark.parametrize('args, message', [
    (['--smoke', '--steps', '-3'], '--steps'),
    (['--smoke', '--mask-camera', 'seven'], '--mask-camera'),
    (['--smoke', '--no-such-flag'], '--no-such-flag'),
    (['--smoke', '--no_such_key=3'], 'no_such_key'),
    (['--smoke', '--lr=fast'], '--lr'),
    (['--smoke', '--embed_dims=1.5'], '--embed_dims'),
    (['--smoke', '--off_street=1.5'], '--off_street'),
    (['--smoke', '--history=first'], '--history'),
    (['--smoke', '--history_gap=2'], '--history_gap'),  # the smoke preset's history is 'random'
    (['--smoke', '--history=last', '--history_gap=0'], 'history_gap'),
    (['--smoke', '--device', 'tpu'], '--device'),
    (['--tiny', '--smoke'], 'preset'),
    (['--eval-only'], '--ckpt'),
    (['--smoke', '--velocity_read_weight=0.5', '--bev_velocity=0'], 'bev_velocity'),
    (['--smoke', '--velocity-oracle'], '--velocity-oracle'),
    (['--smoke', '--gate_refit=0.01', '--velocity_gate=0'], '--gate_refit'),
    (['--smoke', '--gate_refit=0.01', '--velocity_gate_detach=False'], '--gate_refit'),
    (['--smoke', '--gate_refit=-1'], '--gate_refit'),
])
def test_bad_flags_exit_2_with_one_line(args, message, tmp_path, call_main):
    rc, _, err = call_main(train.main, *args, '--out', str(tmp_path / 'x'))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and 'Traceback' not in err, err
    assert not os.path.exists(tmp_path / 'x')


def test_bad_flag_on_the_real_command_line(tmp_path):
    proc = run('--smoke', '--steps', '-3', '--out', str(tmp_path / 'x'))
    assert proc.returncode == 2 and proc.stdout == ''
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('train.py: error:') and '--steps' in lines[0], proc.stderr
    assert not os.path.exists(tmp_path / 'x')


def test_bad_checkpoints_exit_2_and_touch_nothing(smoke, tmp_path, call_main):
    clip, _ = smoke
    # missing
    rc, _, err = call_main(train.main, '--eval-only', '--ckpt', str(tmp_path / 'none.pt'))
    assert rc == 2 and 'does not exist' in err
    rc, _, err = call_main(train.main, '--smoke', '--resume', '--out', str(tmp_path / 'empty'))
    assert rc == 2 and 'does not exist' in err
    # corrupt
    bad = tmp_path / 'bad'
    bad.mkdir()
    (bad / 'checkpoint.pt').write_bytes(b'not a checkpoint')
    for args in (['--eval-only', '--ckpt', str(bad / 'checkpoint.pt')], ['--smoke', '--resume', '--out', str(bad)]):
        rc, _, err = call_main(train.main, *args)
        assert rc == 2 and 'cannot be read' in err and 'Traceback' not in err
        assert len(err.strip().splitlines()) == 1
    assert (bad / 'checkpoint.pt').read_bytes() == b'not a checkpoint' and sorted(os.listdir(bad)) == ['checkpoint.pt']
    # a checkpoint of another preset, and of another variant
    other = tmp_path / 'other'
    shutil.copytree(clip, other)
    before = (other / 'checkpoint.pt').read_bytes()
    for args, message in ((['--tiny', '--resume'], 'preset'), (['--smoke', '--baseline', '--resume'], 'gt_bev_weight'),
                          (['--smoke', '--resume', '--lr=0.1'], 'lr')):
        rc, _, err = call_main(train.main, *args, '--out', str(other))
        assert rc == 2 and message in err, err
        assert len(err.strip().splitlines()) == 1
    assert (other / 'checkpoint.pt').read_bytes() == before
    # a fresh run never overwrites an existing checkpoint
    rc, _, err = call_main(train.main, '--smoke', '--out', str(other))
    assert rc == 2 and '--resume' in err
    assert (other / 'checkpoint.pt').read_bytes() == before


def test_a_checkpoint_of_a_retired_option_at_its_neutral_value_loads(smoke):
    """A TrainConfig field this tree dropped (train.RETIRED_FIELDS: --amp) loads at the value that trained as this
    tree trains ('none': fp32) and is refused at any other; a key no tree had is refused."""
    clip, _ = smoke
    ckpt = train.load_checkpoint(os.path.join(clip, 'checkpoint.pt'))
    want = train.config_from_checkpoint(ckpt, 'x')
    ckpt['config']['train']['amp'] = 'none'
    assert train.config_from_checkpoint(ckpt, 'x') == want
    for key, value in (('amp', 'bf16'), ('no_such_field', 1)):
        bad = dict(ckpt, config=dict(ckpt['config'], train={**train.asdict(want), key: value}))
        with pytest.raises(train.UsageError, match=f"unknown config keys \\['{key}'\\]"):
            train.config_from_checkpoint(bad, 'x')


def test_velocity_oracle_of_a_checkpoint(smoke, tmp_path, call_main):
    """--eval-only --velocity-oracle: the run's own evaluation, then mAVE with the gate's answers replaced by the
    truth (nuscenes_metrics.velocity_oracles on a second, ungated pass) in OUT/velocity_oracle.json; a model
    without a velocity gate is refused with one line."""
    clip, _ = smoke
    out = tmp_path / 'oracle'
    rc, text, err = call_main(train.main, '--eval-only', '--ckpt', os.path.join(clip, 'checkpoint.pt'),
                              '--velocity-oracle', '--out', str(out))
    assert rc == 0, err
    report = json.load(open(out / 'velocity_oracle.json'))
    assert list(report) == ['as run', 'true moving or static', 'true speed where it passes', 'no gate']
    metrics = json.load(open(out / 'metrics_val.json'))
    assert metrics['nd_score'] == json.load(open(os.path.join(clip, 'metrics_val.json')))['nd_score']
    want = metrics['tp_errors']['vel_err']
    assert report['as run']['mAVE'] == want or (math.isnan(want) and math.isnan(report['as run']['mAVE']))
    assert 'velocity oracle' in text and 'no gate' in text
    ckpt = train.load_checkpoint(os.path.join(clip, 'checkpoint.pt'))
    ckpt['config']['model']['velocity_gate'] = 0.0
    ungated = tmp_path / 'nogate.pt'
    torch.save(ckpt, ungated)
    rc, _, err = call_main(train.main, '--eval-only', '--ckpt', str(ungated), '--velocity-oracle',
                           '--out', str(tmp_path / 'x'))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and '--velocity-oracle' in err, err


def test_a_checkpoint_rebuilds_its_own_model_after_the_preset_changes(smoke, tmp_path, monkeypatch, call_main):
    """Presets change (the tiny one took the velocity reads, then the gate): a checkpoint keeps the model it was
    trained with, its saved model config pinned as overrides where the preset now differs (resume and --eval-only
    alike)."""
    clip, _ = smoke
    ckpt = train.load_checkpoint(os.path.join(clip, 'checkpoint.pt'))
    trained = ckpt['config']['model']
    assert trained['bev_velocity'] == 4 and trained['bev_motion'] == 3.0 and trained['velocity_gate'] == 1.0
    changed = bevformer.replace(bevformer.PRESETS['tiny'], bev_velocity=0, bev_motion=0.0, velocity_gate=0.0,
                                velocity_gate_detach=False, num_heads=1)
    monkeypatch.setitem(bevformer.PRESETS, 'tiny', changed)
    cfg = train.config_from_checkpoint(ckpt, 'x')
    keys = ('bev_velocity', 'bev_motion', 'velocity_gate', 'velocity_gate_detach', 'num_heads')
    assert {k: cfg.model_overrides[k] for k in keys} == \
        {'bev_velocity': 4, 'bev_motion': 3.0, 'velocity_gate': 1.0, 'velocity_gate_detach': True,
         'num_heads': trained['num_heads']}
    mcfg = train.model_config(cfg)
    assert {k: v for k, v in vars(mcfg).items() if k != 'img_size'} == \
        {k: tuple(v) if isinstance(v, list) else v for k, v in trained.items() if k != 'img_size'}
    out = tmp_path / 'again'
    rc, _, err = call_main(train.main, '--eval-only', '--ckpt', os.path.join(clip, 'checkpoint.pt'), '--out', str(out))
    assert rc == 0, err
    a, b = (json.load(open(p)) for p in (out / 'metrics_val.json', os.path.join(clip, 'metrics_val.json')))
    assert a['nd_score'] == b['nd_score'] and a['mean_ap'] == b['mean_ap']
    ckpt['config']['train']['model'] = 'gone'
    with pytest.raises(train.UsageError, match="model preset 'gone'"):
        train.config_from_checkpoint(ckpt, 'x')


def test_can_bus_deltas_follow_union2one():
    def frame(scene, xyz, yaw_deg):
        cb = torch.zeros(18, dtype=torch.float64)
        cb[:3] = torch.tensor(xyz, dtype=torch.float64)
        cb[17] = yaw_deg
        return {'can_bus': cb, 'scene_token': scene}
    d = train.CanBusDeltas()
    cb, ex = d(frame('a', (10, 5, 0), 359.0))
    assert not ex and cb[:3].abs().sum() == 0 and cb[17] == 0
    cb, ex = d(frame('a', (12, 4, 0), 1.0))
    assert ex and cb[:3].tolist() == [2, -1, 0] and cb[17] == pytest.approx(2.0)  # wrapped: not -358
    cb, ex = d(frame('a', (12, 4, 0), 300.0))
    assert cb[17] == pytest.approx(-61.0)
    cb, ex = d(frame('b', (100, 100, 0), 10.0))  # a scene change resets
    assert not ex and cb[:3].abs().sum() == 0 and cb[17] == 0


def test_can_bus_deltas_over_a_gap_match_the_training_pairs():
    # inference with history_gap k: each frame's delta against the frame k back of the same scene, which is what
    # training's queue [i - k, i] (make_batch: CanBusDeltas over the queue) gives the current frame
    rng = np.random.default_rng(3)
    stream = [{'can_bus': np.r_[rng.uniform(-50, 50, 3), rng.normal(size=14), rng.uniform(0, 360)],
               'scene_token': 'ab'[i // 6]} for i in range(12)]
    for k in (1, 2, 3):
        d = train.CanBusDeltas(gap=k)
        for i, s in enumerate(stream):
            cb, ex = d(s)
            back = stream[i - k] if i >= k else None
            assert ex == (back is not None and back['scene_token'] == s['scene_token'])
            if ex:
                pair = train.CanBusDeltas()
                pair(back)
                ref, _ = pair(s)
                assert torch.equal(cb, ref)
                dyaw = (s['can_bus'][17] - back['can_bus'][17] + 180) % 360 - 180  # by hand
                assert cb[:3].numpy() == pytest.approx(s['can_bus'][:3] - back['can_bus'][:3], abs=1e-12)
                assert float(cb[17]) == pytest.approx(dyaw, abs=1e-9)
            else:
                assert cb[:3].abs().sum() == 0 and cb[17] == 0
            assert torch.equal(cb[3:17], torch.as_tensor(s['can_bus'][3:17]))
    with pytest.raises(ValueError, match='gap'):
        train.CanBusDeltas(gap=0)


def test_queue_and_lr_schedule():
    rng = np.random.default_rng(0)
    for i in range(6):
        q = train.queue_indices(i, 3, rng)
        # 2 of the 3 previous indices, sorted, negative ones clamped to 0 (BF prepare_train_data)
        assert len(q) == 3 and q[-1] == i and q == sorted(q)
        assert all(max(0, i - 3) <= j <= max(0, i - 1) for j in q[:-1])
        if i >= 3:
            assert len(set(q)) == 3
    # 'last': the frames right before i, whatever the rng (the gap of inference)
    assert [train.queue_indices(i, 3, rng, 'last') for i in (0, 1, 5)] == [[0, 0, 0], [0, 0, 1], [3, 4, 5]]
    assert train.queue_indices(7, 2, rng, 'last') == [6, 7]
    # history_gap k: every k-th frame back, as VideoInference holds them
    assert [train.queue_indices(i, 2, rng, 'last', 2) for i in (0, 1, 5)] == [[0, 0], [0, 1], [3, 5]]
    assert train.queue_indices(9, 3, rng, 'last', 3) == [3, 6, 9]
    for history, gap in (('random', 2), ('stream', 2), ('last', 0), ('last', 1.0)):
        with pytest.raises(ValueError, match='gap'):
            train.queue_indices(7, 2, rng, history, gap)
    with pytest.raises(ValueError, match='history'):
        train.queue_indices(7, 2, rng, 'first')
    cfg = train.TRAIN_PRESETS['tiny']
    f = [train.lr_factor(s, cfg) for s in range(0, cfg.schedule_steps + 10)]
    assert f[0] == pytest.approx(1 / 3, rel=1e-3) and max(f) <= 1.0
    assert f[cfg.schedule_steps] == pytest.approx(cfg.min_lr_ratio) and f[-1] == f[cfg.schedule_steps]
    assert all(a >= b for a, b in zip(f[cfg.warmup_steps:], f[cfg.warmup_steps + 1:]))


def test_config_code_weights_reach_the_loss():
    """BEVFormerConfig.code_weights (a --code_weights=... override) weighs the L1 terms of L_base and GT-QI.

    Same weights, same batch: loss_bbox with velocity weights w equals the weight-0 loss plus w times the
    velocity part measured at weight 1 (the L1 is linear in the code weights)."""
    import experiments
    losses = {}
    for w in (0.0, 0.2, 1.0):
        cfg = experiments.variant_config('smoke', 'clip', 0, [f'--code_weights={(1.0,) * 8 + (w, w)}'])
        trainer, _ = experiments.build_trainer(cfg)
        assert trainer.model.cfg.code_weights[8:] == (w, w)
        batch, num_norm = experiments.step0_batch(cfg)
        with torch.no_grad():
            losses[w] = trainer(batch, num_norm=num_norm)
    for key in ('loss_bbox', 'd0.loss_bbox', 'gt_qi.loss_bbox'):
        vel = losses[1.0][key] - losses[0.0][key]
        assert vel > 0, key
        torch.testing.assert_close(losses[0.2][key], losses[0.0][key] + 0.2 * vel, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(losses[0.2]['loss_cls'], losses[1.0]['loss_cls'])


def test_velocity_read_loss_against_an_explicit_pool_and_huber():
    """DESIGN.md Z: loss_vel_read = Σ over GT of Huber(vel_branches[-1](box_pool(BEV, GT box)) + the last layer's motion
    read of that box − v/scale) / n, weighed by velocity_read_weight in Eq. (6)'s sum; it trains the reads and the
    BEV, and the baseline gets it too; with the cost-volume motion read (bev_motion_cost) as well."""
    import experiments
    from gt_bev import box_pool
    last = lambda branch: branch[-1] if isinstance(branch, torch.nn.Sequential) else branch
    for variant, extra in (('clip', []), ('baseline', []), ('clip', ['--bev_motion_cost=3'])):
        # read loss at 0.25; ungated (the gated read loss has its own test)
        cfg = experiments.variant_config('smoke', variant, 0, train.VELOCITY_LEVERS + extra + ['--velocity_gate=0.0'])
        trainer, _ = experiments.build_trainer(cfg)
        m = trainer.model
        with torch.no_grad():
            for lin in [*m.vel_branches, *m.motion_branches]:
                last(lin).weight.normal_(0, 0.3)
        batch, num_norm = experiments.step0_batch(cfg)
        losses = trainer(batch, num_norm=num_norm)
        assert 'loss_vel_read' in losses and train.loss_weight('loss_vel_read', cfg) == 0.25
        # the reference: the same BEV, gt_bev.box_pool (tested against a loop), the Huber written out
        img, l2i, cb, ex = batch['img'], batch['lidar2img'], batch['can_bus'], batch['exists']
        with torch.no_grad():
            prev = m.history_bev(img[:, :-1], l2i[:, :-1], cb[:, :-1], ex[:, :-1])
            bev = m.encode(img[:, -1], l2i[:, -1], cb[:, -1], prev, ex[:, -1])
            boxes = batch['gt_boxes'][0]
            pooled = box_pool(m.bev_map(bev), boxes, torch.zeros(len(boxes), dtype=torch.int64), m.cfg.pc_range,
                              m.cfg.bev_velocity)
            motion = m.motion_context(bev, cb[:, -1], prev, ex[:, -1])
            zero = torch.nn.Linear(m.cfg.embed_dims, 2).requires_grad_(False)
            torch.nn.init.zeros_(zero.weight), torch.nn.init.zeros_(zero.bias)
            moved = bevformer.velocity_read(boxes[None], m.bev_map(bev), zero, m.cfg.pc_range, m.cfg.bev_velocity,
                                            m.motion_branches[-1], motion, m.cfg.bev_motion,
                                            m.cfg.bev_motion_cost)[0][0]                     # tested on its own
            e = (m.vel_branches[-1](pooled) + moved - boxes[:, 7:9] / m.cfg.velocity_scale).abs()
            d = m.cfg.velocity_huber
            want = torch.where(e < d, 0.5 * e ** 2, d * (e - 0.5 * d)).sum() / num_norm
        torch.testing.assert_close(losses['loss_vel_read'].detach(), want, rtol=1e-5, atol=1e-7)
        losses['loss_vel_read'].backward()
        assert m.vel_branches[-1].weight.grad.abs().sum() > 0
        assert m.encoder.layers[0].ffn.layers[0].weight.grad.abs().sum() > 0   # it reaches the BEV encoder
        assert last(m.motion_branches[-1]).weight.grad.abs().sum() > 0
        assert m.vel_branches[0].weight.grad is None                      # only the last layer's reads
        assert last(m.motion_branches[0]).weight.grad is None


def test_velocity_gate_terms_weights_and_gradients():
    """DESIGN.md Z, velocity_gate τ: the learned queries, the GT queries (GT-QI) and the read at GT boxes each get a
    moving-BCE term (loss_moving per layer, gt_qi.loss_moving, loss_moving_read), weighed 1, the GT-QI weight and
    velocity_read_weight in Eq. (6); the read loss counts moving GT only; gradients reach the gate's output row."""
    import experiments
    from matcher import moving_bce, velocity_rho
    cfg = experiments.variant_config('smoke', 'clip', 0, train.VELOCITY_LEVERS + ['--bev_motion_cost=3',
                                                                                  '--velocity_gate=1.0'])
    trainer, _ = experiments.build_trainer(cfg)
    m = trainer.model
    with torch.no_grad():
        for branch in m.motion_branches:
            branch[-1].weight.normal_(0, 0.3)
            branch[-1].bias.normal_(0, 0.3)
    batch, num_norm = experiments.step0_batch(cfg)
    losses = trainer(batch, num_norm=num_norm)
    L = m.cfg.num_decoder_layers
    want = {'loss_moving', 'loss_moving_read', 'gt_qi.loss_moving'} | {f'd{i}.loss_moving' for i in range(L - 1)} \
        | {f'gt_qi.d{i}.loss_moving' for i in range(L - 1)}
    assert want <= set(losses)
    assert train.loss_weight('loss_moving', cfg) == 1.0 and train.loss_weight('d0.loss_moving', cfg) == 1.0
    assert train.loss_weight('loss_moving_read', cfg) == cfg.velocity_read_weight
    assert train.loss_weight('gt_qi.loss_moving', cfg) == cfg.gt_qi_weight
    # the read at the GT boxes, gated, against the GT: recomputed from velocity_read's two outputs
    img, l2i, cb, ex = batch['img'], batch['lidar2img'], batch['can_bus'], batch['exists']
    with torch.no_grad():
        prev = m.history_bev(img[:, :-1], l2i[:, :-1], cb[:, :-1], ex[:, :-1])
        bev = m.encode(img[:, -1], l2i[:, -1], cb[:, -1], prev, ex[:, -1])
        motion = m.motion_context(bev, cb[:, -1], prev, ex[:, -1])
        boxes = batch['gt_boxes'][0]
        v, g = bevformer.velocity_read(boxes[None], m.bev_map(bev), m.vel_branches[-1], m.cfg.pc_range,
                                       m.cfg.bev_velocity, m.motion_branches[-1], motion, m.cfg.bev_motion,
                                       m.cfg.bev_motion_cost)
        target = boxes[:, 7:9] / m.cfg.velocity_scale
        moving = (boxes[:, 7:9].norm(dim=1) >= 1.0)[:, None]
        read = (velocity_rho(v[0] - target, m.cfg.velocity_huber) * moving).sum() / num_norm
        bce = moving_bce(g[0], target, 1.0 / m.cfg.velocity_scale).sum() / num_norm
    assert 0 < int(moving.sum()) < len(boxes)
    torch.testing.assert_close(losses['loss_vel_read'].detach(), read, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(losses['loss_moving_read'].detach(), bce, rtol=1e-5, atol=1e-7)
    (losses['loss_moving'] + losses['gt_qi.loss_moving']).backward()
    gate_row = m.motion_branches[-1][-1].weight.grad[2]
    assert gate_row.abs().sum() > 0 and (m.motion_branches[-1][-1].weight.grad[:2] == 0).all()


def test_fit_logistic_reaches_the_optimum_of_plain_gradient_descent():
    """fit_logistic: the standardized, L2-penalized logistic regression at its optimum (an independent slow
    reference: full-batch gradient descent on the same objective, many steps), mapped back to raw features."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(300, 4, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 5.0, 0.2, 2.0], dtype=torch.float64) \
        + torch.tensor([0.0, 3.0, -1.0, 0.5], dtype=torch.float64)
    y = (x[:, 0] - 0.4 * x[:, 1] + torch.randn(300, generator=gen, dtype=torch.float64) > -1.0).double()
    w, b = train.fit_logistic(x, y, 0.01)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = (x - mu) / sd
    ws, bs = torch.zeros(4, dtype=torch.float64), torch.zeros((), dtype=torch.float64)
    for _ in range(20000):  # gradient of mean BCE + 0.01 |ws|²
        p = torch.sigmoid(z @ ws + bs)
        ws, bs = ws - 0.5 * (z.T @ (p - y) / len(y) + 0.02 * ws), bs - 0.5 * (p - y).mean()
    torch.testing.assert_close(w, ws / sd, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(b, bs - mu @ (ws / sd), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(x @ w + b, z @ ws + bs, rtol=1e-5, atol=1e-5)


def assert_only_the_gate_row_differs(a, b, key):
    """State dicts a and b hold the same keys and equal tensors, but for row 2 (the moving logit) of the motion
    branch `key` (its weight and bias), which differs."""
    assert set(a) == set(b)
    for k in a:
        if k in (key + '.weight', key + '.bias'):
            assert torch.equal(a[k][:2], b[k][:2]) and not torch.equal(a[k][2], b[k][2]), k
        else:
            assert torch.equal(a[k], b[k]), k


def test_refit_gate_changes_only_the_last_gate_row_and_is_idempotent(monkeypatch):
    """refit_gate (gate_refit λ): the last decoder layer's moving-logit row is fitted to the train GT's motion
    features (fit_logistic on them lowers their BCE), every other weight stays bit-identical, and refitting the
    refitted model gives the same row (the features do not depend on it); REFIT_MAX_SAMPLES caps the samples read
    (the bad flags are in test_bad_flags_exit_2_with_one_line)."""
    import experiments
    cfg = experiments.variant_config('smoke', 'clip', 0, ['--gate_refit=0.01'])
    trainer, _ = experiments.build_trainer(cfg)
    m = trainer.model
    ds = train.synthetic_split(cfg, 'train')
    frames = train.FrameCache(ds, 100)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    m.train()
    r = train.refit_gate(m, ds, frames, cfg, 'cpu')
    assert m.training and r['n'] > 0 and 0 < r['moving'] < 1 and r['bce_after'] < r['bce_before']
    key = f'motion_branches.{m.cfg.num_decoder_layers - 1}'
    after = m.state_dict()
    assert_only_the_gate_row_differs(before, after, key)
    row = after[key + '.weight'][2].clone(), after[key + '.bias'][2].clone()
    again = train.refit_gate(m, ds, frames, cfg, 'cpu')
    assert again['bce_before'] == pytest.approx(r['bce_after'], rel=1e-5)
    torch.testing.assert_close(m.state_dict()[key + '.weight'][2], row[0], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(m.state_dict()[key + '.bias'][2], row[1], rtol=1e-4, atol=1e-6)
    monkeypatch.setattr(train, 'REFIT_MAX_SAMPLES', 2)  # a large split: at most that many samples, evenly spaced
    stride = -(-len(ds) // 2)
    want = sum(len(train.training_gt(ds.meta(i), 'cpu')[1]) for i in range(0, len(ds), stride))
    assert train.refit_gate(m, ds, frames, cfg, 'cpu')['n'] == want < r['n']


def test_gate_refit_run_differs_from_its_run_without_only_in_the_gate_row(smoke, tmp_path):
    """`train.py --gate_refit=λ` trains exactly as without it and refits before the last checkpoint: its weights are
    the smoke run's but the last layer's gate row, and the log says so."""
    clip, _ = smoke
    out = str(tmp_path / 'refit')
    proc = run('--smoke', '--gate_refit=0.01', '--no-viz', '--out', out)
    ok(proc)
    assert 'gate refit: the last layer' in proc.stdout
    a = train.load_checkpoint(os.path.join(clip, 'checkpoint.pt'))['model']
    b = train.load_checkpoint(os.path.join(out, 'checkpoint.pt'))['model']
    key = f'motion_branches.{len([k for k in a if k.startswith("motion_branches.") and k.endswith(".weight")]) - 1}'
    assert_only_the_gate_row_differs(a, b, key)


def test_tiny_velocity_preset_is_tiny_with_the_levers_and_the_gate():
    """--preset tiny-velocity is exactly `--tiny` + train.VELOCITY_LEVERS + `--history_gap=2` (TUNING.md Y18's
    command; Y5's without the gap), and tiny's model is exactly TUNING.md Y8's `--tiny --velocity_gate=1.0
    --velocity_gate_detach=True` on the preset before the gate, so the measured runs and the presets cannot
    drift apart."""
    _, by_preset, _ = train.parse_args(['--preset', 'tiny-velocity'])
    _, by_flags, _ = train.parse_args(['--tiny', *train.VELOCITY_LEVERS, '--history_gap=2'])
    assert by_preset == by_flags
    mcfg = train.model_config(by_preset)
    assert mcfg.velocity_gate == 1.0 and mcfg.velocity_gate_detach and mcfg.velocity_scale == 5.0
    _, tiny, _ = train.parse_args(['--tiny'])
    assert mcfg.history_gap == 2 and train.model_config(tiny).history_gap == 1
    _, y8, _ = train.parse_args(['--tiny', '--velocity_gate=1.0', '--velocity_gate_detach=True'])
    assert train.model_config(tiny) == train.model_config(y8)
    assert train.model_config(tiny) == bevformer.get_config('tiny')
    before = bevformer.get_config('tiny', velocity_gate=0.0, velocity_gate_detach=False)
    assert (before.bev_velocity, before.bev_motion, before.velocity_scale) == (4, 3.0, 1.0)


def test_stream_order_walks_each_scene_on_one_rank():
    runs = [(0, 5), (5, 3), (8, 4), (12, 1), (13, 6)]                   # unequal scenes, as nuScenes has
    scene_of = {i: s for s, (a, n) in enumerate(runs) for i in range(a, a + n)}
    for world in (1, 2):
        orders = []
        for rank in range(world):
            order = train.stream_order(0, 3, rank, world, runs)
            mine = [s for s in range(len(runs)) if s % world == rank]
            # every frame of the rank's scenes once per epoch, nothing of the other ranks'
            assert sorted(order) == [i for s in mine for i in range(runs[s][0], sum(runs[s]))]
            # a scene walks on one frame per visit (wrapping to its frame 0), one visit per round
            for s in mine:
                a, n = runs[s]
                frames = [i - a for i in order if scene_of[i] == s]
                assert frames == [(frames[0] + k) % n for k in range(n)]
            # so each frame's previous one was trained before it in the epoch, but at a scene's first visit
            seen, misses = set(), 0
            for i in order:
                s = scene_of[i]
                if i > runs[s][0] and i - 1 not in seen:
                    misses += 1
                seen.add(i)
            assert misses <= len(mine)
            orders.append(order)
        assert train.stream_order(0, 3, 0, world, runs) == orders[0]               # seeded
    assert train.stream_order(0, 4, 0, 1, runs) != train.stream_order(0, 3, 0, 1, runs)   # a new order per epoch
    # step_items deals the order in batches; every rank has the same number of steps per epoch
    cfg = train.TrainConfig(history='stream', batch_size=2)
    got = [train.step_items(k, 0, 1, cfg, 19, runs) for k in range(10)]
    assert all(e == 0 for e, _ in got[:9]) and got[9][0] == 1
    assert sum((items for _, items in got[:9]), []) == train.stream_order(0, 0, 0, 1, runs)[:18]
    with pytest.raises(ValueError, match='runs'):
        train.step_items(0, 0, 1, cfg, 19)
    np.testing.assert_equal(len(train.stream_order(0, 0, 1, 2, runs)), 3 + 1)       # scenes 1 and 3


def test_stream_history_feeds_the_bev_back():
    import experiments
    cfg = experiments.variant_config('smoke', 'clip', 0, ['--history=stream'])
    trainer, _ = experiments.build_trainer(cfg)
    m = trainer.model
    batch, num_norm = experiments.step0_batch(cfg)
    img, l2i, cb, ex = batch['img'], batch['lidar2img'], batch['can_bus'], batch['exists']
    assert bool(ex[0, -1])                                                 # the first sample has history
    # a batch that brings the previous BEV skips the history pass: the same losses when it is that pass's
    # (taken first: a forward in train mode moves the BN running statistics the eval-mode history pass reads)
    prev = m.history_bev(img[:, :-1], l2i[:, :-1], cb[:, :-1], ex[:, :-1])
    torch.manual_seed(5)
    fresh = trainer(batch, num_norm=num_norm)
    bev = trainer.last_bev
    torch.manual_seed(5)
    given = trainer({**batch, 'prev_bev': prev}, num_norm=num_norm)
    assert fresh.keys() == given.keys() and all(torch.equal(fresh[k], given[k]) for k in fresh)
    torch.testing.assert_close(bev, m.encode(img[:, -1], l2i[:, -1], cb[:, -1], prev, ex[:, -1]).detach())
    # StreamHistory: a BEV held for the epoch it was computed in, read by the scene's next frame
    Q, C = m.cfg.bev_h * m.cfg.bev_w, m.cfg.embed_dims
    h = train.StreamHistory((Q, C), 'cpu')
    yes, no = torch.tensor([True]), torch.tensor([False])
    assert h.lookup(0, [7], yes) is None                   # nothing held: the history pass runs
    h.store([7], bev)
    assert torch.equal(h.lookup(0, [8], yes), bev)
    assert h.lookup(0, [9], yes) is None                   # not the previous frame
    z = h.lookup(0, [3], no)                               # a scene start: zeros, unread
    assert z.shape == (1, Q, C) and not z.any()
    torch.testing.assert_close(
        m.encode(img[:, -1], l2i[:, -1], cb[:, -1], z, no), m.encode(img[:, -1], l2i[:, -1], cb[:, -1]))
    assert h.lookup(0, [8, 3], torch.tensor([True, False])).shape == (2, Q, C)
    h.store([8], 2 * bev)                                                  # 7 consumed, 8 held
    assert list(h.bevs) == [8]
    back = train.StreamHistory((Q, C), 'cpu')
    back.load_state_dict(h.state_dict())
    assert back.epoch == 0 and torch.equal(back.lookup(0, [9], yes), 2 * bev)
    assert back.lookup(1, [9], yes) is None and not back.bevs   # a new epoch starts empty
