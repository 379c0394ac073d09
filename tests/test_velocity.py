"""Tests of velocity.py (the CPU preset's motion head) against explicit reads, hand-computed losses and the
model without it; and of its diagnostics against hand-computed cases."""
import math

import numpy as np
import pytest
import torch

import bevformer as bf
import nuscenes_metrics as nm
import velocity as vel
from gt_bev import box_pool
from matcher import perception_loss
from test_bevformer import bilinear_ref


def small_cfg(**kw):
    base = dict(embed_dims=16, num_heads=4, ffn_dims=32, num_encoder_layers=1, num_decoder_layers=2, num_query=12,
                bev_h=20, bev_w=20, img_size=(64, 96), tiny_cnn_channels=(8, 16, 16, 32))
    return bf.get_config('tiny', **{**base, **kw})


def pair(seed=0):
    """(with, without): the same BEVFormer with and without the head, float64, the head's weights random."""
    torch.manual_seed(seed)
    on = bf.BEVFormer(small_cfg(), extension=vel.VelocityHead).double()
    off = bf.BEVFormer(small_cfg()).double()
    off.load_state_dict({k: v for k, v in on.state_dict().items() if not k.startswith('extension.')})
    return on, off


def randomize(head, std=0.2):
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0, std)


def inputs(B=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    bev, prev = torch.randn(B, 400, 16, generator=g, dtype=torch.float64), torch.randn(B, 400, 16, generator=g,
                                                                                       dtype=torch.float64)
    cb = torch.zeros(B, 18, dtype=torch.float64)
    cb[:, 0:2] = torch.tensor([[0.8, 2.0], [-1.0, 0.5]])[:B]                  # the ego moved: a shift
    cb[:, 16], cb[:, 17] = 0.3, torch.tensor([4.0, -7.0])[:B]                  # and turned: a rotation
    return bev, prev, cb


def test_head_is_built_through_the_seam_zero_initialized_and_bevformer_has_no_trace_of_it():
    on, off = pair()
    extra = set(on.state_dict()) - set(off.state_dict())
    L = on.cfg.num_decoder_layers
    assert extra == {f'extension.{b}.{i}.{w}' for b in ('vel_branches', 'motion_branches') for i in range(L)
                     for w in ('weight', 'bias')}
    assert all((p == 0).all() for p in on.extension.parameters())
    assert off.extension is None and off.frame_context(*inputs()[:1], inputs()[2]) is None
    # zero reads: training-mode velocity = SCALE x BEVFormer's raw velocity code, the rest equal, logits 0
    bev, prev, cb = inputs()
    on.train(), off.train()
    with torch.no_grad():
        a = on.decode(bev, on.frame_context(bev, cb, prev))
        b = off.decode(bev)
    assert torch.equal(a['cls_logits'], b['cls_logits']) and torch.equal(a['box_code'][..., :8], b['box_code'][..., :8])
    assert torch.equal(a['box_code'][..., 8:], vel.SCALE * b['box_code'][..., 8:])
    assert torch.equal(a['velocity_code'], b['box_code'][..., 8:]) and (a['moving_logits'] == 0).all()
    assert 'velocity_code' not in b


def test_context_aligns_the_previous_bev_as_tsa_and_a_sample_without_history_reads_its_own():
    on, _ = pair()
    bev, prev, cb = inputs()
    prev_map, shift = on.frame_context(bev, cb, prev, torch.tensor([True, False]))
    rot = bf.rotate_bev(prev, cb[:, 17], 20, 20, on.cfg.pc_range, mode=on.cfg.prev_bev_interp)
    assert torch.equal(prev_map[0], on.bev_map(rot)[0])
    assert torch.equal(shift[0], bf.bev_shift(cb, 20, 20, on.cfg.pc_range)[0])
    assert torch.equal(prev_map[1], on.bev_map(bev)[1]) and (shift[1] == 0).all()   # no history: its own BEV
    none = on.frame_context(bev, cb)
    assert torch.equal(none[0], on.bev_map(bev)) and (none[1] == 0).all()


def test_reads_against_explicit_bilinear_reads_of_both_maps():
    """Per layer: velocity code = head's + Linear(mean of the K×K reads in the predicted box) + (a, b) of
    Linear([current ‖ previous] reads over the box grown by MARGIN, previous at + shift) along / across the
    heading, in the lidar frame; box code velocity = SCALE × that; everything else BEVFormer's."""
    on, off = pair()
    randomize(on.extension)
    bev, prev, cb = inputs()
    ctx = on.frame_context(bev, cb, prev, torch.tensor([True, True]))
    on.train(), off.train()
    with torch.no_grad():
        got, base = on.decode(bev, ctx), off.decode(bev)
    assert torch.equal(got['box_code'][..., :8], base['box_code'][..., :8])
    cur_map, (prev_map, shift) = on.bev_map(bev), ctx
    K, M, C = vel.GRID, vel.MARGIN, 16
    u = [(k + 0.5) / K - 0.5 for k in range(K)]
    for lid in range(2):
        lin_v, lin_m = on.extension.vel_branches[lid], on.extension.motion_branches[lid]
        boxes = bf.decode_boxes(base['box_code'][lid])
        for s in range(2):
            pooled = box_pool(cur_map[s:s + 1], boxes[s], torch.zeros(len(boxes[s]), dtype=torch.int64),
                              on.cfg.pc_range, grid=K)                                         # tested in gt_bev
            for q in (0, 11):
                cx, cy, _, w, l, _, yaw, _, _ = boxes[s, q].tolist()
                feats = []
                for which, sh in ((cur_map[s], (0.0, 0.0)), (prev_map[s], shift[s].tolist())):
                    for c in range(C):
                        for a in u:
                            for b in u:  # length index outer, width inner
                                x = cx + a * (l + 2 * M) * math.cos(yaw) - b * (w + 2 * M) * math.sin(yaw)
                                y = cy + a * (l + 2 * M) * math.sin(yaw) + b * (w + 2 * M) * math.cos(yaw)
                                feats.append(bilinear_ref(which[c], (x + 51.2) / 102.4 + sh[0],
                                                          (y + 51.2) / 102.4 + sh[1]))
                along, across, logit = lin_m(torch.tensor(feats, dtype=torch.float64)).tolist()
                want = base['box_code'][lid, s, q, 8:] + lin_v(pooled[q]) + torch.tensor(
                    [along * math.cos(yaw) - across * math.sin(yaw), along * math.sin(yaw) + across * math.cos(yaw)],
                    dtype=torch.float64)
                torch.testing.assert_close(got['velocity_code'][lid, s, q], want, rtol=1e-9, atol=1e-10)
                torch.testing.assert_close(got['box_code'][lid, s, q, 8:], vel.SCALE * want, rtol=1e-9, atol=1e-9)
                assert got['moving_logits'][lid, s, q].item() == pytest.approx(logit, rel=1e-9, abs=1e-10)


def test_gate_in_eval_mode_and_its_gradient():
    """Eval: the velocity is 0 where the moving logit g <= 0, else the read's; train: ungated. The gate reads the
    motion features detached: its loss reaches its own row, never the BEV; the history is never a gradient path."""
    on, _ = pair()
    randomize(on.extension, 0.5)
    bev, prev, cb = inputs()
    ctx = on.frame_context(bev, cb, prev, torch.tensor([True, True]))
    with torch.no_grad():
        train_out = on.train().decode(bev, ctx)
        eval_out = on.eval().decode(bev, ctx)
    g = eval_out['moving_logits']
    assert 0 < (g > 0).double().mean() < 1
    assert torch.equal(eval_out['box_code'][..., 8:],
                       torch.where(g[..., None] > 0, train_out['box_code'][..., 8:], 0.0))
    assert torch.equal(eval_out['box_code'][..., :8], train_out['box_code'][..., :8])
    b, p = bev.clone().requires_grad_(), prev.clone().requires_grad_()
    out = on.train().decode(b, on.frame_context(b, cb, p, torch.tensor([True, True])))
    out['moving_logits'].sum().backward()
    assert b.grad is None or (b.grad == 0).all()
    assert p.grad is None
    rows = on.extension.motion_branches[-1].weight.grad
    assert rows[2].abs().sum() > 0 and (rows[:2] == 0).all()
    on.zero_grad()
    out = on.decode(b, on.frame_context(b, cb, p, torch.tensor([True, True])))
    out['velocity_code'].sum().backward()
    assert b.grad.abs().sum() > 0 and p.grad is None


def test_decoded_boxes_and_results_carry_metres_per_second():
    """get_bboxes decodes the head's box code as BEVFormer's: a velocity code (0.4, -1.2) leaves as (2, -6) m/s."""
    on, _ = pair()
    with torch.no_grad():
        on.extension.motion_branches[-1].bias[2] = 10.0          # the gate says: moving
    cls = torch.full((2, 1, 12, 10), -9.0, dtype=torch.float64)   # (Ld, B, Nq, K): the last layer is decoded
    cls[-1, 0, 0, 0] = 9.0
    bev, prev, cb = inputs(1)
    ctx = on.frame_context(bev, cb, prev)
    with torch.no_grad():
        out = on.eval().decode(bev, ctx)
        code = out['box_code'].clone()
        code[..., 8:] = vel.SCALE * torch.tensor([0.4, -1.2], dtype=torch.float64)
    det = on.get_bboxes(cls, code)[0]
    assert det['boxes'][0, 7:9].tolist() == pytest.approx([2.0, -6.0], abs=1e-9)
    res = nm.result_boxes('tok', det['boxes'][:1].numpy(), [0.9], [0], np.eye(4), np.eye(4))
    assert res[0]['velocity'] == pytest.approx([2.0, -6.0], abs=1e-9)


def test_velocity_loss_replaces_the_l1_velocity_by_huber_on_moving_gt_and_adds_the_gate_bce():
    """Through matcher.perception_loss's seam, against the formulas written out: loss_bbox = weight_bbox ·
    (Σ_d<8 w_d |e_d| + Σ_d≥8 w_d Huber_δ(c_d − v_d / SCALE)·[|v| ≥ GATE]) / n, loss_moving = Σ BCE(g, [|v| ≥ GATE]) / n."""
    g = torch.Generator().manual_seed(5)
    B, Nq = 2, 6
    cls = torch.randn(B, Nq, 10, generator=g, dtype=torch.float64)
    box = torch.randn(B, Nq, 10, generator=g, dtype=torch.float64)
    out = {'velocity_code': torch.randn(1, B, Nq, 2, generator=g, dtype=torch.float64) * 2,
           'moving_logits': torch.randn(1, B, Nq, generator=g, dtype=torch.float64)}
    tv = torch.tensor([[3.0, 4.0], [0.5, 0.0], [0.0, -1.0]], dtype=torch.float64)   # |v| 5, 0.5, 1: moving, no, yes
    gt = [torch.cat([torch.randn(3, 8, generator=g, dtype=torch.float64), tv], 1), torch.zeros(0, 10).double()]
    labels = [torch.tensor([0, 3, 8]), torch.zeros(0, dtype=torch.int64)]
    idx = [(torch.tensor([1, 2, 5]), torch.tensor([2, 0, 1])), (torch.zeros(0, dtype=torch.int64),) * 2]
    w = (1.0,) * 8 + (0.7, 0.7)
    loss = perception_loss(cls, box, labels, gt, idx, weight_bbox=0.25, code_weights=w,
                           extension=lambda *a: vel.VelocityLoss(out)(0, *a))
    want_l1, want_v, want_bce = 0.0, 0.0, 0.0
    for q, k in zip([1, 2, 5], [2, 0, 1]):
        want_l1 += float((box[0, q, :8] - gt[0][k, :8]).abs().sum())
        t = gt[0][k, 8:] / vel.SCALE
        moving = float(gt[0][k, 8:].norm() >= vel.GATE)
        for d in range(2):
            e = abs(float(out['velocity_code'][0, 0, q, d] - t[d]))
            want_v += 0.7 * moving * (0.5 * e * e if e < vel.HUBER else vel.HUBER * (e - 0.5 * vel.HUBER))
        p = 1 / (1 + math.exp(-float(out['moving_logits'][0, 0, q])))
        want_bce += -(moving * math.log(p) + (1 - moving) * math.log(1 - p))
    assert loss['loss_bbox'].item() == pytest.approx(0.25 * (want_l1 + want_v) / 3, rel=1e-12)
    assert loss['loss_moving'].item() == pytest.approx(want_bce / 3, rel=1e-12)
    assert list(loss) == ['loss_cls', 'loss_bbox', 'loss_moving']


def test_read_loss_at_the_gt_boxes_against_the_reads():
    """read_loss: the last layer's reads applied at every GT box (each sample in its own map) against v / SCALE:
    Huber on moving GT and the gate's BCE, normalized by n; it reaches the last layer's reads only."""
    on, _ = pair()
    randomize(on.extension)
    bev, prev, cb = inputs()
    ctx = on.frame_context(bev, cb, prev, torch.tensor([True, True]))
    gt = [torch.tensor([[3.0, -7.0, 0.0, 2.0, 4.5, 1.5, 0.6, 4.0, 1.0], [-20.0, 12.0, 0.0, 3.0, 9.0, 3.0, -2.2, 0.1, 0.0]],
                       dtype=torch.float64),
          torch.tensor([[10.0, 10.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, -2.0]], dtype=torch.float64)]
    got = on.extension.read_loss(on.bev_map(bev), gt, ctx, num_norm=torch.tensor(4.0, dtype=torch.float64))
    want_v, want_bce = 0.0, 0.0
    for s, boxes in enumerate(gt):
        with torch.no_grad():
            v, logit = on.extension.read(1, boxes[None], on.bev_map(bev)[s:s + 1], (ctx[0][s:s + 1], ctx[1][s:s + 1]))
        for i, b in enumerate(boxes):
            moving = float(b[7:9].norm() >= vel.GATE)
            e = (v[0, i] - b[7:9] / vel.SCALE).abs()
            want_v += moving * float(torch.where(e < 1, 0.5 * e * e, e - 0.5).sum())
            want_bce += float(torch.nn.functional.binary_cross_entropy_with_logits(logit[0, i], torch.tensor(moving,
                                                                                              dtype=torch.float64)))
    assert got['loss_vel_read'].item() == pytest.approx(want_v / 4, rel=1e-12)
    assert got['loss_moving_read'].item() == pytest.approx(want_bce / 4, rel=1e-12)
    (got['loss_vel_read'] + got['loss_moving_read']).backward()
    assert on.extension.vel_branches[1].weight.grad.abs().sum() > 0
    assert on.extension.vel_branches[0].weight.grad is None


#### Diagnostics ####


def gbox(x, y, v=(0.0, 0.0), name='car', score=None):
    b = {'translation': [float(x), float(y), 0.0], 'size': [2, 4, 1.5], 'rotation': [1, 0, 0, 0], 'velocity': list(v),
         'detection_name': name, 'attribute_name': (nm.CLASS_ATTRIBUTES[name] + ('',))[0]}
    return b if score is None else {**b, 'sample_token': 's0', 'detection_score': score}


def test_moving_speed_hand_computed():
    """train.py's 'moving car' line: greedy by score within 2 m, class-wise, moving GT only (hand-computed)."""
    gt = {'s0': {'boxes': [gbox(0, 0, (10, 0)), gbox(10, 0, (0, 5)), gbox(20, 0, (0.2, 0)),
                           gbox(30, 0, (3, 0), 'pedestrian'), gbox(40, 0, (float('nan'), float('nan'))),
                           gbox(50, 0, (0, 0))]},
          's1': {'boxes': []}}
    res = {'results': {'s0': [gbox(0.5, 0, (5, 0), score=0.9), gbox(10.3, 0.2, (0, -5), score=0.8),
                              gbox(20, 0, (1, 1), score=0.7),              # a static GT: not counted
                              gbox(0.2, 0, (9, 0), score=0.5),             # its GT is taken, nothing within 2 m
                              gbox(30, 0, (3, 0), 'pedestrian', 0.9),      # another class
                              gbox(41.9, 0, (1, 0), score=0.4),            # NaN velocity GT: not moving
                              gbox(50.5, 0, (0.1, 0), score=0.3)],         # a static GT, predicted static
                       's1': [gbox(0, 0, (1, 0), score=0.9)]}}
    r = vel.moving_speed(gt, res)
    assert r['n'] == 2 and r['gt_speed'] == 7.5 and r['pred_speed'] == 5.0
    assert r['ratio'] == pytest.approx(0.75) and r['aligned'] == 0.5
    # static (<= 0.2 m/s, the attribute's bound; NaN is not static): the GT at x = 20 (pred 1.41 m/s) and x = 50
    assert r['static_n'] == 2 and r['static_speed'] == pytest.approx((2 ** 0.5 + 0.1) / 2)
    assert r['static_moving'] == 0.5
    assert r['stopped'] == 0.0 and r['passed_ratio'] == pytest.approx(0.75)    # both moving ones predicted moving
    halted = vel.moving_speed({'s': {'boxes': [gbox(0, 0, (4, 0)), gbox(9, 0, (0, 8))]}},
                              {'s': [gbox(0, 0, (0.1, 0), score=0.9), gbox(9, 0, (0, 2), score=0.8)]})
    assert halted['stopped'] == 0.5 and halted['passed_ratio'] == pytest.approx(0.25)
    assert vel.moving_speed(gt, res, name='pedestrian')['ratio'] == pytest.approx(1.0)
    assert vel.moving_speed({'s1': {'boxes': []}}, res)['n'] == 0
    assert 'n 2' in vel.format_moving_speed(r)


def test_velocity_by_class_splits_mave():
    """Each class's AVE is the devkit's, their mean is mAVE, and the moving columns are moving_speed of that class."""
    gt = {'s0': {'ego_translation': [0.0, 0.0, 0.0],
                 'boxes': [gbox(0, 0, (6.0, 0.0)), dict(gbox(20, 0, (0.0, 4.0), 'truck'), size=[2.0, 6.0, 3.0]),
                           gbox(40, 0, name='barrier')]}}
    res = {'meta': {'use_camera': True},
           'results': {'s0': [gbox(0, 0, (6.0, 0.0), score=0.9),
                              dict(gbox(20, 0, name='truck', score=0.8), size=[2.0, 6.0, 3.0]),
                              gbox(40, 0, name='barrier', score=0.7)]}}
    m = nm.evaluate(gt, res)
    rows = vel.velocity_by_class(m, gt, res)
    assert list(rows) == [c for c in nm.CLASS_NAMES if c not in ('barrier', 'traffic_cone')]
    assert rows['car']['ave'] == pytest.approx(0.0, abs=1e-12) and rows['truck']['ave'] == pytest.approx(4.0)
    assert np.mean([r['ave'] for r in rows.values()]) == pytest.approx(m['tp_errors']['vel_err'], abs=1e-12)
    assert rows['car']['n'] == 1 and rows['car']['ratio'] == pytest.approx(1.0) and rows['car']['stopped'] == 0.0
    assert rows['truck']['n'] == 1 and rows['truck']['stopped'] == 1.0 and rows['bus']['n'] == 0
    table = vel.format_velocity_by_class(rows).splitlines()
    assert len(table) == 1 + len(rows) and table[2].startswith('truck') and ' 4.00 ' in table[2]


def test_centre_matches_greedy_by_score():
    """The devkit's rule at one threshold: by descending score, the nearest GT not yet taken, strictly within dist."""
    gts = [gbox(0, 0), gbox(3, 0)]
    dets = [gbox(1.2, 0, score=0.5), gbox(0.4, 0, score=0.9), gbox(5.5, 0, score=0.7)]
    assert vel.centre_matches(gts, dets) == [(1, 0), (0, 1)]     # det 2 is 2.5 m from GT 1; det 0 takes it, 1.8 m
    assert vel.centre_matches(gts, dets, dist=3.0) == [(1, 0), (2, 1)]  # det 2 (score 0.7) comes first now
    assert vel.centre_matches(gts, [gbox(2.0, 0, score=0.5)], dist=1.0) == []  # 1 m from GT 1: not strictly within
    assert vel.centre_matches([], dets) == [] and vel.centre_matches(gts, []) == []
