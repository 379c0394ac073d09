"""Loading the official BEVFormer-tiny checkpoint (official.py) and the behaviours it was trained with
(official.OfficialBEVFormer).

No real checkpoint here: a fake one is built from tests/data/bevformer_tiny_keys.tsv, a copy of a public
listing of the official bevformer_tiny_epoch_24.pth state_dict (643 keys: name, shape, dtype), with
distinct random values and a meta of mmcv's kind. The expected name mapping, the official box decoding and
the official temporal formulas are written out here independently of bevformer.py.
"""
import argparse
import json
import math
import os

import numpy as np
import pytest
import torch

import bevformer as bf
import config
import evaluate
import official
import scenes
import train
from nuscenes_metrics import CLASS_NAMES

KEYS_TSV = os.path.join(os.path.dirname(__file__), 'data', 'bevformer_tiny_keys.tsv')
PC = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
CODE_WEIGHTS = [1.0] * 8 + [0.2, 0.2]


def listing():
    """[(official key, shape, dtype)] from the listing."""
    rows = []
    with open(KEYS_TSV) as f:
        assert f.readline().split() == ['key', 'shape', 'dtype']
        for line in f:
            key, shape, dtype = line.rstrip('\n').split('\t')
            rows.append((key, tuple(int(s) for s in shape.split(',')) if shape else (), getattr(torch, dtype)))
    return rows


def fake_official(seed=0):
    """mmcv's checkpoint layout: every listed key with its shape and dtype, distinct random values (small, so
    that the fake network stays finite), code_weights the head's default, and a meta of plain types as BF's
    tools/train.py + mmcv's save_checkpoint write it."""
    rows = listing()
    g = torch.Generator().manual_seed(seed)
    pool = torch.rand(sum(math.prod(s) for _, s, _ in rows), generator=g)   # one draw: no two tensors alike
    state, at = {}, 0
    for i, (key, shape, dtype) in enumerate(rows):
        n = math.prod(shape)
        u, at = pool[at:at + n].view(shape), at + n
        if dtype == torch.int64:
            state[key] = torch.tensor(1000 + i)                             # num_batches_tracked
        elif key == 'pts_bbox_head.code_weights':
            state[key] = torch.tensor(CODE_WEIGHTS)
        elif key.endswith('running_var'):
            state[key] = u + 0.5
        else:
            state[key] = 0.1 * u - 0.05
    w = torch.zeros(3)
    optimizer = {'state': {0: {'step': 84384, 'exp_avg': w.clone(), 'exp_avg_sq': w.clone()}},
                 'param_groups': [{'lr': 2e-7, 'betas': (0.9, 0.999), 'eps': 1e-8, 'weight_decay': 0.01,
                                   'amsgrad': False, 'initial_lr': 2e-4, 'params': [0]}]}
    meta = {'env_info': 'sys.platform: linux\nPyTorch: 1.9.1+cu111', 'config': "point_cloud_range = [-51.2, ...]",
            'seed': 0, 'exp_name': 'bevformer_tiny.py', 'mmdet_version': '2.14.0', 'mmseg_version': '0.14.1',
            'mmdet3d_version': '0.17.1', 'CLASSES': tuple(CLASS_NAMES), 'PALETTE': None, 'epoch': 24,
            'iter': 84384, 'mmcv_version': '1.4.0', 'time': 'Mon Jun 20 10:00:00 2022',
            'hook_msgs': {'last_ckpt': 'work_dirs/bevformer_tiny/epoch_24.pth'}}
    return {'meta': meta, 'state_dict': state, 'optimizer': optimizer}


def project_name(official):
    """The official name -> bevformer.py's, by plain substitutions (the expectation, written independently)."""
    n = official.replace('pts_bbox_head.transformer.', '').replace('pts_bbox_head.', '')
    if n.startswith('img_neck.'):
        return n.replace('.conv.', '.')
    if n.startswith(('encoder.', 'decoder.')):
        n = n.replace('.ffns.0.layers.0.0.', '.ffn.layers.0.').replace('.ffns.0.layers.1.', '.ffn.layers.3.')
        if n.startswith('encoder.'):
            return n.replace('.attentions.0.', '.tsa.').replace('.attentions.1.', '.sca.')
        return n.replace('.attentions.0.attn.', '.self_attn.').replace('.attentions.1.', '.cross_attn.')
    return n


def devkit_rows(t):
    """Official last reg layer (10, ·) -> devkit: row 6 (sin yaw) = -row 7, row 7 (cos yaw) = -row 6."""
    rows = [t[r] for r in range(10)]
    rows[6], rows[7] = -t[7], -t[6]
    return torch.stack(rows)


@pytest.fixture(scope='module')
def official_file(tmp_path_factory):
    """(path of the fake file, its content, cfg, mapped state_dict, the model loaded with it), built once."""
    ckpt = fake_official()
    path = str(tmp_path_factory.mktemp('official') / 'bevformer_tiny_epoch_24.pth')
    torch.save(ckpt, path)
    cfg = bf.get_config('bevformer-tiny')
    torch.manual_seed(0)
    model = official.OfficialBEVFormer(cfg).eval()
    sd = official.load_official(path, cfg, model)
    model.load_state_dict(sd)                                                 # strict
    return path, ckpt, cfg, sd, model


def test_listing_matches_the_tiny_preset():
    """The copied listing: 643 distinct keys; its learned parameters (all but the BN statistics and
    code_weights) add up to the preset's 33,521,147."""
    rows = listing()
    assert len(rows) == 643 and len({k for k, _, _ in rows}) == 643
    buffers = ('running_mean', 'running_var', 'num_batches_tracked', 'code_weights')
    assert sum(math.prod(s) for k, s, _ in rows if not k.endswith(buffers)) == 33_521_147


def test_fake_checkpoint_lands_every_tensor_once(official_file):
    path, ckpt, cfg, sd, model = official_file
    state = ckpt['state_dict']
    targets = [project_name(k) for k in state if k != 'pts_bbox_head.code_weights']
    assert len(targets) == len(set(targets)) == len(sd) == 642                # one to one
    assert set(targets) == set(sd) == set(model.state_dict())
    loaded = model.state_dict()
    for key, src in state.items():
        if key == 'pts_bbox_head.code_weights':
            continue
        name = project_name(key)
        want = devkit_rows(src) if name.startswith('reg_branches.') and name.split('.')[2] == '4' else src
        assert sd[name].dtype == src.dtype and torch.equal(sd[name], want), key
        assert torch.equal(loaded[name], want), key
    # the fake's tensors are pairwise different, so each equality above pins a tensor to its one source
    first = {}
    for key, src in state.items():
        first.setdefault(src.flatten()[:4].tolist().__repr__(), []).append(key)
    assert all(len(v) == 1 for v in first.values())


def test_meta_reads_with_weights_only(official_file):
    """mmcv's meta holds plain types only: the whole file (meta, optimizer) loads with weights_only=True."""
    path = official_file[0]
    obj = torch.load(path, map_location='cpu', weights_only=True)
    assert obj['meta']['CLASSES'] == tuple(CLASS_NAMES) and obj['meta']['epoch'] == 24
    assert official.is_official_checkpoint(obj) and not official.is_official_checkpoint({'model': obj['state_dict']})


def test_yaw_conversion_through_decoded_boxes(official_file):
    """Last-layer features through the loaded branches and the project's NMS-free decoding, against the
    official decoding of the unconverted file rows (denormalize_bbox, then mmdet3d 0.17's nuScenes export):
    yaw = -yaw_o - π/2; sizes, velocity and scores equal."""
    path, ckpt, cfg, sd, model = official_file
    state = ckpt['state_dict']
    g = torch.Generator().manual_seed(1)
    h = torch.randn(1, cfg.num_query, cfg.embed_dims, generator=g)            # last decoder layer output
    with torch.no_grad():
        code = model.reg_branches[-1](h)                                      # (1, Nq, 10)
        code[..., [0, 1, 4]] = torch.rand(1, cfg.num_query, 3, generator=g) * 6 - 4     # centres (m), in range
        logits = model.cls_branches[-1](h)
        det = model.get_bboxes(logits[None], code[None])[0]
        feats = model.reg_branches[-1][:4](h)[0]                              # input of the last Linear
    last = f'pts_bbox_head.reg_branches.{cfg.num_decoder_layers - 1}.4.'
    t_off = feats @ state[last + 'weight'].T + state[last + 'bias']           # (Nq, 10) in the file's rows
    scores, idx = logits[0].sigmoid().flatten().topk(cfg.max_num)
    q = idx // cfg.num_classes
    boxes = det['boxes']
    assert torch.equal(det['scores'], scores) and len(boxes) == cfg.max_num
    yaw_o = torch.atan2(t_off[q, 6], t_off[q, 7])                           # official denormalize_bbox
    yaw_nus = -yaw_o - math.pi / 2                                           # mmdet3d 0.17 output_to_nusc_box
    d = torch.remainder(boxes[:, 6] - yaw_nus + math.pi, 2 * math.pi) - math.pi
    assert d.abs().max() < 1e-5
    assert (torch.remainder(boxes[:, 6] - yaw_o + math.pi, 2 * math.pi) - math.pi).abs().max() > 0.5
    # the length axis: mmdet3d 0.x's (-sin yaw_o, -cos yaw_o) = the devkit's (cos yaw, sin yaw)
    assert torch.allclose(torch.stack([-yaw_o.sin(), -yaw_o.cos()], 1),
                          torch.stack([boxes[:, 6].cos(), boxes[:, 6].sin()], 1), atol=1e-5)
    for j, col in ((2, 3), (3, 4), (5, 5)):                                  # w, l, h = exp(code 2, 3, 5): no swap
        assert torch.allclose(boxes[:, col], t_off[q, j].exp(), rtol=1e-5)
    assert torch.allclose(boxes[:, 7:9], t_off[q, 8:10], atol=1e-6)           # velocity, lidar frame
    assert torch.equal(boxes[:, [0, 1, 2]], code[0, q][:, [0, 1, 4]])         # cz: the code's centre


def official_patch_angle(yaw):
    """BF get_data_info: quaternion_yaw in degrees, +360 if negative."""
    deg = math.degrees(math.atan2(math.sin(yaw), math.cos(yaw)))
    return deg + 360 if deg < 0 else deg


def test_quirks_reproduce_the_official_formulas():
    """A known ego motion across north: 3 m forward, heading -1° -> +3°. The official union2one Δyaw
    (unwrapped), shift, rotation about pixel (100, 100) and the aliased TSA references, written out here."""
    H = W = 50
    yaw0, yaw1 = math.radians(-1.0), math.radians(3.0)
    xy0 = np.array([1000.0, 500.0])
    xy1 = xy0 + 3.0 * np.array([math.cos(yaw0), math.sin(yaw0)])
    frames = [{'can_bus': scenes.can_bus_vector(xy, yaw, 6.0, 0.1, 0.0), 'scene_token': 's'}
              for xy, yaw in ((xy0, yaw0), (xy1, yaw1))]
    now, before = (torch.as_tensor(f['can_bus'], dtype=torch.float64)[None] for f in frames[::-1])
    cb = official.official_can_bus_deltas(now, before, torch.tensor([True]))[0]
    cb_fixed = bf.can_bus_deltas(now, before, torch.tensor([True]))[0]
    # union2one / forward_test: can_bus[:3] -= previous pose, can_bus[-1] -= previous angle
    assert np.allclose(cb[:2].numpy(), xy1 - xy0)
    official_dyaw = official_patch_angle(yaw1) - official_patch_angle(yaw0)
    assert abs(official_dyaw - (-356.0)) < 1e-9 and abs(float(cb[17]) - official_dyaw) < 1e-9
    assert abs(float(cb_fixed[17]) - 4.0) < 1e-9                            # decision E: wrapped
    # the shift (PerceptionTransformer.get_bev_features, in degrees as there)
    dx, dy = float(cb[0]), float(cb[1])
    bev_angle = float(cb[16]) / math.pi * 180 - math.atan2(dy, dx) / math.pi * 180
    length, grid = math.hypot(dx, dy), 102.4 / 50
    rad = bev_angle / 180 * math.pi
    want = [length * math.sin(rad) / grid / W, length * math.cos(rad) / grid / H]   # (shift_x, shift_y)
    shift = bf.bev_shift(cb[None], PC)
    assert np.allclose(shift[0].numpy(), want, atol=1e-12)
    # torchvision rotate(prev, Δ, center=[100, 100]), nearest, zero fill: the output pixel q shows the input
    # point p that a counter-clockwise (as drawn, rows down) turn by Δ about c carries to q
    g = torch.Generator().manual_seed(2)
    prev = torch.randn(1, H * W, 3, generator=g, dtype=torch.float64)
    rot = bf.rotate_bev(prev, official.official_theta(cb[17:18], H, W), H, W)
    a = math.radians(float(cb[17]))
    ccw_drawn = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])   # (column, row) axes
    inv = np.linalg.inv(ccw_drawn)
    c = np.array([100.0, 100.0])
    img = prev.view(H, W, 3).numpy()
    want = np.zeros_like(img)
    for i in range(H):
        for j in range(W):
            p = c + inv @ (np.array([j + 0.5, i + 0.5]) - c)
            assert np.abs(p - np.round(p)).min() > 1e-6                     # no nearest-neighbour tie
            u, v = int(np.floor(p[0])), int(np.floor(p[1]))
            if 0 <= u < W and 0 <= v < H:
                want[i, j] = img[v, u]
    assert np.array_equal(rot.view(H, W, 3).numpy(), want)
    moved = (np.abs(want).sum(-1) > 0).sum()
    assert 0 < moved < H * W                                                 # a real shift: content left the map
    fixed_rot = bf.rotate_bev(prev, bf.rotation_theta(cb_fixed[17:18], PC), H, W)
    assert not torch.equal(fixed_rot, rot)
    # TSA references: BF's shift_ref_2d = ref_2d (an alias), += shift, then stack([shift_ref_2d, ref_2d])
    ref = bf.reference_points_2d(H, W, 1, 'cpu', torch.float64)
    alias = ref.clone()
    shift_ref = alias
    shift_ref += shift[:, None, None, :]
    official_hybrid = torch.stack([shift_ref, alias], 1).reshape(2, H * W, 1, 2)
    exists_t = torch.tensor([True])
    assert torch.equal(official.official_hybrid_reference(ref, shift, exists_t), official_hybrid)
    fixed_hybrid = bf.hybrid_reference(ref, shift, exists_t)
    assert torch.equal(fixed_hybrid[0], official_hybrid[0]) and torch.equal(fixed_hybrid[1], ref[0])


def test_official_model_is_wired_to_the_three_behaviours(monkeypatch):
    """OfficialBEVFormer: the same parameters as BEVFormer, its encode rotates with BF's pixel centre and reads TSA
    with both halves shifted (and nothing else changes the BEV: with those two swapped back it is BEVFormer's);
    its video inference takes the unwrapped Δyaw. config.build_model picks it for official weights only."""
    cfg = bf.get_config('tiny', embed_dims=32, num_heads=2, ffn_dims=64, num_decoder_layers=1, num_query=10,
                        bev_h=10, bev_w=10, img_size=(64, 96), tiny_cnn_channels=(8, 16, 16, 32))
    torch.manual_seed(0)
    plain = bf.BEVFormer(cfg).eval()
    mine = official.OfficialBEVFormer(cfg).eval()
    mine.load_state_dict(plain.state_dict())                                   # strict: the same modules
    img, l2i, cb = bf.random_inputs(cfg, generator=torch.Generator().manual_seed(0))
    prev = torch.randn(1, 100, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        bevs = [m.encode(img, l2i, cb, prev_bev=prev) for m in (plain, mine)]
        assert not torch.allclose(bevs[0], bevs[1])
        for name in ('rotate_prev', 'tsa_reference'):  # each override on its own changes the BEV
            with monkeypatch.context() as m:
                m.setattr(mine, name, getattr(plain, name))
                assert not torch.allclose(mine.encode(img, l2i, cb, prev_bev=prev), bevs[0]), name
        monkeypatch.setattr(mine, 'rotate_prev', plain.rotate_prev)
        monkeypatch.setattr(mine, 'tsa_reference', plain.tsa_reference)
        assert torch.equal(mine.encode(img, l2i, cb, prev_bev=prev), bevs[0])
    assert evaluate.VideoInference(mine).deltas is official.official_can_bus_deltas
    assert evaluate.VideoInference(plain).deltas is bf.can_bus_deltas
    run = config.TRAIN_PRESETS['bevformer-tiny']
    assert type(config.build_model(run)) is bf.BEVFormer
    assert type(config.build_model(run, official_weights=True)) is official.OfficialBEVFormer


ENC_KEY = 'pts_bbox_head.transformer.encoder.layers.1.attentions.0.value_proj.weight'
UNKNOWN = 'pts_bbox_head.transformer.encoder.layers.3.norms.0.weight'
BAD = {  # case -> (change to the fake file, words the one-line error must contain)
    'missing': (lambda s, m: s.pop(ENC_KEY), ['missing key', ENC_KEY]),
    'shape': (lambda s, m: s.update({ENC_KEY: s[ENC_KEY][:, :128]}), [ENC_KEY, '(256, 128)', '(256, 256)']),
    'unknown': (lambda s, m: s.update({UNKNOWN: torch.ones(256)}), ['unknown key', UNKNOWN]),
    'code_weights': (lambda s, m: s.update({'pts_bbox_head.code_weights': torch.ones(10)}), ['code_weights']),
    'classes': (lambda s, m: m.update({'CLASSES': tuple(reversed(CLASS_NAMES))}), ['classes', 'project order']),
    'base_bev': (lambda s, m: s.update({'pts_bbox_head.bev_embedding.weight': torch.zeros(40000, 256)}),
                 ['pts_bbox_head.bev_embedding.weight', '(40000, 256)', 'another preset']),
}


@pytest.mark.parametrize('case', sorted(BAD))
def test_bad_checkpoint_one_clear_line(official_file, case):
    path, ckpt, cfg, sd, model = official_file
    state, meta = dict(ckpt['state_dict']), dict(ckpt['meta'])
    change, words = BAD[case]
    change(state, meta)
    with pytest.raises(ValueError) as e:
        official.official_state_dict({'meta': meta, 'state_dict': state}, cfg, 'fake.pth', model)
    msg = str(e.value)
    assert msg.startswith('fake.pth: ') and '\n' not in msg and all(w in msg for w in words), msg


def test_another_preset_and_not_official_one_clear_line(official_file):
    path, ckpt, cfg, sd, model = official_file
    # the CPU preset: another backbone, widths
    small = bf.get_config('tiny')
    with pytest.raises(ValueError, match=r"^fake.pth: unknown key '.*another preset") as e:
        official.official_state_dict(ckpt, small, 'fake.pth', bf.BEVFormer(small))
    assert '\n' not in str(e.value)
    with pytest.raises(ValueError, match='^fake.pth: not an official BEVFormer checkpoint'):
        official.official_state_dict({'model': ckpt['state_dict']}, cfg, 'fake.pth', model)   # train.py's layout


def test_unreadable_files_one_clear_line(official_file, tmp_path, call_main):
    """Truncated, holding an object weights_only refuses, absent: ValueError / exit 2 with one line."""
    path, ckpt, cfg, sd, model = official_file
    truncated, unsafe = tmp_path / 'truncated.pth', tmp_path / 'unsafe.pth'
    with open(path, 'rb') as f:
        truncated.write_bytes(f.read(1 << 20))
    torch.save({'meta': argparse.Namespace(epoch=24), 'state_dict': {}}, unsafe)
    for p in (truncated, unsafe, tmp_path / 'absent.pth'):
        with pytest.raises(ValueError) as e:
            official.load_official(str(p), cfg, model)
        assert str(e.value).startswith(f'{p}: ') and '\n' not in str(e.value)
        rc, out, err = call_main(official.main, str(p))
        assert rc == 2 and err.startswith(f'official.py: {p}: ') and err.count('\n') == 1, err
        rc, out, err = call_main(train.main, '--eval-only', '--ckpt', str(p))
        assert rc == 2 and err.startswith('train.py: error: ') and err.count('\n') == 1, err


def test_cli_maps_and_saves(official_file, tmp_path, call_main):
    path, ckpt, cfg, sd, model = official_file
    out_pt = tmp_path / 'bevformer_tiny_official.pt'
    rc, out, err = call_main(official.main, path, '--save', str(out_pt))
    assert rc == 0 and err == '' and '642 tensors mapped one to one' in out and 'every name and shape' in out
    saved = torch.load(out_pt, weights_only=True)
    assert bf.BEVFormerConfig(**saved['config']) == cfg
    assert saved['model'].keys() == sd.keys() and all(torch.equal(saved['model'][k], v) for k, v in sd.items())


def test_train_eval_only_reads_an_official_file(official_file, tmp_path, call_main):
    """train.py --eval-only --ckpt: the mmcv layout is detected and mapped, marked official; it is not a
    run to --resume and not of another preset."""
    path, ckpt, cfg, sd, model = official_file
    mine = config.load_checkpoint(path)
    assert mine['official'] and mine['config']['preset'] == 'bevformer-tiny' and mine['step'] == 84384
    run = config.config_from_checkpoint(mine, path)
    assert config.model_config(run) == cfg and run.gt_bev_weight == run.gt_qi_weight == 0.0
    assert mine['model'].keys() == sd.keys() and all(torch.equal(mine['model'][k], v) for k, v in sd.items())
    rc, out, err = call_main(train.main, '--eval-only', '--ckpt', path, '--tiny')
    assert rc == 2 and "is of preset 'bevformer-tiny', not 'tiny'" in err and err.count('\n') == 1, err
    os.symlink(path, tmp_path / 'checkpoint.pt')
    rc, out, err = call_main(train.main, '--resume', '--out', str(tmp_path))
    assert rc == 2 and 'is an official BEVFormer checkpoint' in err and err.count('\n') == 1, err


def test_eval_only_runs_an_official_file_end_to_end_on_a_dataroot(tmp_path, call_main):
    """train.py --eval-only --ckpt on the mmcv layout, end to end: a small BEVFormer written out in the official
    names (the yaw rows back in the official convention), evaluated by OfficialBEVFormer with the command
    line's model overrides (the file records no config) on the synthetic world exported as a dataroot; the
    results are those of the small model itself run through evaluate.evaluate_split."""
    import nuscenes_data as nd
    small = dict(embed_dims=32, num_heads=2, ffn_dims=64, num_encoder_layers=1, num_decoder_layers=1, num_query=20,
                 max_num=20, bev_h=10, bev_w=10)
    root = str(tmp_path / 'nuscenes')
    nd.export_synthetic(root, 'v1.0-mini', 1, 1, 2, 0, scale=0.1)
    run = train.replace(config.TRAIN_PRESETS['bevformer-tiny'], image_scale=0.1, dataroot=root, gt_bev_weight=0.0,
                        gt_qi_weight=0.0, model_overrides=small)
    cfg = config.model_config(run)
    torch.manual_seed(3)
    model = official.OfficialBEVFormer(cfg).eval()
    state = {official.official_name(k): official.official_yaw_rows(v) if k.startswith('reg_branches.') and '.4.' in k
             else v for k, v in model.state_dict().items()}
    state[official.OFFICIAL_CODE_WEIGHTS] = torch.tensor(cfg.code_weights)
    path = str(tmp_path / 'small_official.pth')
    torch.save({'meta': {'CLASSES': tuple(CLASS_NAMES), 'iter': 7}, 'state_dict': state}, path)
    out = tmp_path / 'eval'
    rc, text, err = call_main(train.main, '--eval-only', '--ckpt', path, '--dataroot', root, '--version', 'v1.0-mini',
                              '--image_scale=0.1', *[f'--{k}={v}' for k, v in small.items()], '--out', str(out),
                              '--threads=2')
    assert rc == 0, err
    summary = json.load(open(out / 'summary_eval.json'))
    assert summary['steps'] == 7
    want, _, _ = evaluate.evaluate_split(model, nd.NuScenesDataset(root, 'v1.0-mini', 'mini_val', scale=0.1,
                                                                official_can_bus=True), 'cpu', log=lambda m: None)
    assert json.load(open(out / 'results_val.json')) == json.loads(json.dumps(want))
