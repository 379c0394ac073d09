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
import config
import evaluate
import official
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
    # a CLIP-BEVFormer checkpoint loads into plain BEVFormer, strict: inference is the detector alone
    cfg = bevformer.BEVFormerConfig(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in clip['config']['model'].items()})
    model = bevformer.BEVFormer(cfg)
    model.load_state_dict(clip['model'], strict=True)
    assert sum(p.numel() for p in model.parameters()) == json.load(
        open(os.path.join(smoke[0], 'summary.json')))['inference_parameters']


def test_resume_is_bit_identical(tmp_path):
    once, twice = str(tmp_path / 'once'), str(tmp_path / 'twice')
    ok(run('--smoke', '--steps', '4', '--out', once, '--no-viz'))  # --no-viz: no figures to wait for
    ok(run('--smoke', '--steps', '2', '--out', twice, '--no-viz'))
    assert load(os.path.join(twice, 'checkpoint.pt'))['step'] == 2
    ok(run('--smoke', '--resume', '--steps', '4', '--out', twice, '--no-viz'))
    assert not os.path.exists(os.path.join(once, 'viz')) and not os.path.exists(os.path.join(twice, 'viz'))
    a, b = load(os.path.join(once, 'checkpoint.pt')), load(os.path.join(twice, 'checkpoint.pt'))
    assert a['step'] == b['step'] == 4
    for k in a['model']:
        assert torch.equal(a['model'][k], b['model'][k]), k
    for name in a['gt_modules']:
        for k in a['gt_modules'][name]:
            assert torch.equal(a['gt_modules'][name][k], b['gt_modules'][name][k]), (name, k)


def test_torchrun_two_processes(tmp_path, torchrun):
    out = str(tmp_path / 'ddp')
    rc, stdout = torchrun(['--nproc_per_node=2', os.path.join(ROOT, 'train.py'), '--smoke', '--out', out, '--no-viz'],
                          tmp_path / 'torchrun.out')
    assert rc == 0, stdout[-3000:]
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['steps'] == 4 and summary['command'].startswith('torchrun --nproc_per_node=2')
    assert '2 process(es)' in open(os.path.join(out, 'log.txt')).read()
    # rank 0 alone logs: each step line appears once
    assert stdout.count('step 4/4') == 1
    ckpt = load(os.path.join(out, 'checkpoint.pt'))
    assert len(ckpt['rng']) == 2


def test_eval_only_with_a_masked_camera(smoke):
    clip, _ = smoke
    ckpt = os.path.join(clip, 'checkpoint.pt')
    before = open(os.path.join(clip, 'metrics_val.json')).read()
    ok(run('--eval-only', '--ckpt', ckpt, '--mask-camera', 'random'))
    ok(run('--eval-only', '--ckpt', ckpt, '--mask-camera', 'CAM_FRONT'))
    def scores(tag):  # every detection score of the val split, in file order
        res = json.load(open(os.path.join(clip, f'results_val{tag}.json')))['results']
        return [b['detection_score'] for tok in sorted(res) for b in res[tok]]
    full, masked = scores(''), {tag: scores(f'_mask{tag}') for tag in ('random', '0')}
    assert masked['random'] != full and masked['0'] != full and masked['random'] != masked['0']  # other images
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
    (['--smoke', '--history=first'], '--history'),
    (['--smoke', '--history=random'], '--history_gap'),  # the smoke preset's history_gap is 2
    (['--smoke', '--history_gap=0'], 'history_gap'),
    (['--smoke', '--device', 'tpu'], '--device'),
    (['--tiny', '--smoke'], 'preset'),
    (['--eval-only'], '--ckpt'),
    # what the one-model change deleted fails as any unknown flag does
    (['--preset', 'tiny-velocity'], 'tiny-velocity'),
    (['--smoke', '--velocity-oracle'], '--velocity-oracle'),
    (['--smoke', '--gate_refit=0.01'], 'gate_refit'),
    (['--smoke', '--history=stream'], '--history'),
    (['--smoke', '--velocity_read_weight=0.5'], 'velocity_read_weight'),
    (['--smoke', '--bev_motion_cost=3'], 'bev_motion_cost'),
    (['--smoke', '--velocity_scale=5.0'], 'velocity_scale'),
    (['--smoke', '--prefetch=True'], 'prefetch'),
    (['--smoke', '--off_street=0.5'], 'off_street'),
    (['--smoke', '--velocity_head=True'], 'velocity_head'),     # the paper-model change deleted the head
    (['--smoke', '--official_quirks=True'], 'official_quirks'),  # official.OfficialBEVFormer holds them now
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


def test_a_checkpoint_rebuilds_its_own_model_after_the_preset_changes(smoke, tmp_path, monkeypatch, call_main):
    """Presets change: a checkpoint keeps the model it was trained with, its saved model config pinned as
    overrides where the preset now differs (resume and --eval-only alike)."""
    clip, _ = smoke
    ckpt = config.load_checkpoint(os.path.join(clip, 'checkpoint.pt'))
    trained = ckpt['config']['model']
    assert trained['history_gap'] == 2 and trained['prev_bev_interp'] == 'bilinear'
    changed = bevformer.replace(bevformer.PRESETS['tiny'], history_gap=1, prev_bev_interp='nearest', num_heads=1)
    monkeypatch.setitem(bevformer.PRESETS, 'tiny', changed)
    cfg = config.config_from_checkpoint(ckpt, 'x')
    keys = ('history_gap', 'prev_bev_interp', 'num_heads')
    assert {k: cfg.model_overrides[k] for k in keys} == \
        {'history_gap': 2, 'prev_bev_interp': 'bilinear', 'num_heads': trained['num_heads']}
    mcfg = config.model_config(cfg)
    assert {k: v for k, v in vars(mcfg).items() if k != 'img_size'} == \
        {k: tuple(v) if isinstance(v, list) else v for k, v in trained.items() if k != 'img_size'}
    out = tmp_path / 'again'
    rc, _, err = call_main(train.main, '--eval-only', '--ckpt', os.path.join(clip, 'checkpoint.pt'), '--out', str(out))
    assert rc == 0, err
    a, b = (json.load(open(p)) for p in (out / 'metrics_val.json', os.path.join(clip, 'metrics_val.json')))
    assert a['nd_score'] == b['nd_score'] and a['mean_ap'] == b['mean_ap']
    ckpt['config']['train']['model'] = 'gone'
    with pytest.raises(config.UsageError, match="model preset 'gone'"):
        config.config_from_checkpoint(ckpt, 'x')


def test_can_bus_deltas_follow_union2one():
    """bevformer.can_bus_deltas: [0:3] minus the history frame's, Δyaw wrapped to (-180, 180] (unwrapped for the
    official weights), both 0 without history; make_batch gives each queue frame its delta against the frame
    before."""
    def cb(xyz, yaw_deg):
        v = torch.zeros(1, 18, dtype=torch.float64)
        v[0, :3], v[0, 17] = torch.tensor(xyz, dtype=torch.float64), yaw_deg
        return v
    yes, no = torch.tensor([True]), torch.tensor([False])
    d = bevformer.can_bus_deltas(cb((12, 4, 0), 1.0), cb((10, 5, 0), 359.0), yes)[0]
    assert d[:3].tolist() == [2, -1, 0] and d[17] == pytest.approx(2.0)       # wrapped: not -358
    assert official.official_can_bus_deltas(cb((12, 4, 0), 1.0), cb((10, 5, 0), 359.0), yes)[0, 17] == -358.0
    assert bevformer.can_bus_deltas(cb((0, 0, 0), 300.0), cb((0, 0, 0), 1.0), yes)[0, 17] == pytest.approx(-61.0)
    assert bevformer.can_bus_deltas(cb((0, 0, 0), 0.0), cb((0, 0, 0), 180.0), yes)[0, 17] == 180.0   # not -180
    d = bevformer.can_bus_deltas(cb((100, 100, 0), 10.0), cb((10, 5, 0), 359.0), no)[0]             # no history
    assert d[:3].abs().sum() == 0 and d[17] == 0
    frames = [{'can_bus': cb(xyz, yaw)[0].numpy(), 'scene_token': tok, 'img': np.zeros((6, 3, 32, 32), np.uint8),
               'valid_shape': (32, 32), 'lidar2img': np.eye(4)[None].repeat(6, 0), 'num_pts': np.zeros(0),
               'gt_boxes': np.zeros((0, 9)), 'gt_labels': np.zeros(0, np.int64)}
              for xyz, yaw, tok in (((10, 5, 0), 359.0, 'a'), ((12, 4, 0), 1.0, 'a'), ((7, 7, 0), 5.0, 'b'))]
    batch = train.make_batch([frames], 'cpu')
    assert batch['exists'][0].tolist() == [False, True, False]
    assert batch['can_bus'][0, 1, :3].tolist() == [2, -1, 0] and batch['can_bus'][0, 1, 17] == pytest.approx(2.0)
    assert (batch['can_bus'][0, [0, 2]][:, [0, 1, 2, 17]] == 0).all()


def test_video_inference_takes_the_history_gap_back_as_training_does():
    """At inference with history_gap k, a frame's history is the frame k back of the same scene: its BEV and its
    can_bus deltas against it, which is what training's queue [i - k, i] (make_batch) gives the current frame."""
    rng = np.random.default_rng(3)
    stream = [{'can_bus': np.r_[rng.uniform(-50, 50, 3), rng.normal(size=14), rng.uniform(0, 360)],
               'scene_token': 'ab'[i // 6]} for i in range(12)]
    for k in (1, 2, 3):
        seen = []

        class Probe(evaluate.VideoInference):
            def frame(self, img, lidar2img, can_bus, prev_bev, exists):
                seen.append((can_bus[0].double(), bool(exists[0])))
                return [None], torch.zeros(1, 4, 2)
        video = Probe(None, bevformer.replace(bevformer.PRESETS['tiny'], history_gap=k))
        for s in stream:
            video(torch.zeros(1, 6, 3, 32, 32), None, torch.as_tensor(s['can_bus'])[None], [s['scene_token']])
        for i, (s, (got, ex)) in enumerate(zip(stream, seen)):
            back = stream[i - k] if i >= k else None
            assert ex == (back is not None and back['scene_token'] == s['scene_token'])
            pair = [train.queue_indices(i, 2, None, 'last', k)] if i >= k else None
            if ex:
                want = train.make_batch([[dict(stream[j], **FRAME) for j in pair[0]]], 'cpu')['can_bus'][0, -1]
                assert torch.equal(got.float(), want)
                dyaw = (s['can_bus'][17] - back['can_bus'][17] + 180) % 360 - 180  # by hand
                assert got[:3].numpy() == pytest.approx(s['can_bus'][:3] - back['can_bus'][:3], abs=1e-5)
                assert float(got[17]) == pytest.approx(dyaw, abs=1e-4)
            else:
                assert got[:3].abs().sum() == 0 and got[17] == 0
            assert torch.equal(got[3:17].float(), torch.as_tensor(s['can_bus'][3:17]).float())


FRAME = {'img': np.zeros((6, 3, 32, 32), np.uint8), 'valid_shape': (32, 32), 'lidar2img': np.eye(4)[None].repeat(6, 0),
         'num_pts': np.zeros(0), 'gt_boxes': np.zeros((0, 9)), 'gt_labels': np.zeros(0, np.int64)}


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
    for history, gap in (('random', 2), ('last', 0), ('last', 1.0)):
        with pytest.raises(ValueError, match='gap'):
            train.queue_indices(7, 2, rng, history, gap)
    with pytest.raises(ValueError, match='history'):
        train.queue_indices(7, 2, rng, 'first')
    cfg = config.TRAIN_PRESETS['tiny']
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


def test_tiny_preset_is_the_measured_one():
    """`--tiny`: BEVFormer at the CPU size with one history frame two keyframes back, bilinear rotation, velocity
    weighed 1 in the box loss, BEVFormer's own head, 480x192 images (the sky cut) into a patchify-stem CNN of
    stride 16 (TUNING.md L3); BEVFormer's optimization with the CPU recipe."""
    _, cfg, _ = train.parse_args(['--tiny'])
    assert cfg.history == 'last' and cfg.model == 'tiny' and not cfg.model_overrides
    assert (cfg.lr, cfg.backbone_lr_mult, cfg.warmup_steps, cfg.steps) == (1e-3, 1.0, 150, 2400)
    m = config.model_config(cfg)
    assert (m.embed_dims, m.num_heads, m.ffn_dims, m.num_encoder_layers, m.num_decoder_layers, m.num_query) == \
        (64, 4, 128, 1, 3, 100)
    assert (m.queue_length, m.history_gap, m.prev_bev_interp, m.code_weights) == (2, 2, 'bilinear', (1.0,) * 10)
    assert (m.img_size, m.backbone, m.dropout, m.frozen_stages, m.frozen_bn) == ((192, 480), 'tiny_cnn', 0.0, 0, False)
    assert (cfg.image_scale, cfg.image_crop_top, m.tiny_cnn_channels, m.tiny_cnn_stem) == (0.3, 78, (32, 64, 128), 4)
    assert bevformer.BEVFormer(m).stride == 16
    assert type(config.build_model(cfg)) is bevformer.BEVFormer
    _, paper, _ = train.parse_args(['--preset', 'bevformer-tiny'])
    assert paper.history == 'random' and type(config.build_model(paper)) is bevformer.BEVFormer

