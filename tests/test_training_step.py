"""train.py's own training step, term by term: every term of Eq. (6) and its weight, the gradient paths the paper
claims (GT-BEV trains the BEV encoder, GT-QI the decoder), the leak-free mask of the GT queries, the loss
normalization over processes, gradient clipping, the lr schedule, and the transforms of the training inputs
(can_bus deltas, the history frame, the masked camera at evaluation). Every test calls train.py's code
(CLIPBEVFormer, train_step, make_batch, infer_video) on the smoke preset, never a copy of it.
"""
import os
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench  # noqa: E402
import bevformer  # noqa: E402
import config  # noqa: E402
import ddp_step_worker as worker  # noqa: E402
import evaluate  # noqa: E402
import train  # noqa: E402

SMOKE = config.TRAIN_PRESETS['smoke']
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope='module')
def batch():
    """train.make_batch of two smoke training queues (a history frame each, different GT counts)."""
    return worker.pair_batch(SMOKE, worker.PAIR)


def trainer_of(cfg=SMOKE):
    """train.py's seeded trainer and AdamW for cfg (bench.build_trainer: the construction train.py runs)."""
    trainer, optimizer = bench.build_trainer(cfg)
    return trainer.train(), optimizer


def grads(loss, module):
    """{name: gradient or None} of loss over module's parameters."""
    module.zero_grad(set_to_none=True)
    loss.backward()
    return {n: p.grad for n, p in module.named_parameters()}


def nonzero(g):
    return g is not None and bool(g.abs().sum() > 0)


def num_norm(batch):
    return torch.tensor(float(sum(len(b) for b in batch['gt_labels'])))


#### Eq. (6): its terms and weights ####


def eq1_terms():
    """L_perc's names on every decoder layer of the smoke model (Eq. (1), mmdet DETRHead naming)."""
    Ld = SMOKE.model_overrides['num_decoder_layers']
    return [f'{p}loss_{t}' for p in [f'd{i}.' for i in range(Ld - 1)] + [''] for t in ('cls', 'bbox')]


def test_the_baseline_trains_exactly_bevformer_and_the_clip_arm_adds_only_the_gt_flow(batch):
    """--baseline: the trainable parameters are BEVFormer's own (by name and count) and the loss dict holds Eq. (1)'s
    terms only; the CLIP arm: BEVFormer's parameters plus the GT flow's modules, and exactly GT-BEV's and GT-QI's
    terms more."""
    _, _, explicit = train.parse_args(['--smoke', '--baseline'])
    baseline_cfg = replace(SMOKE, **explicit)
    bevformer_params = {n for n, p in config.build_model(SMOKE).named_parameters() if p.requires_grad}
    arms = {}
    for name, cfg in (('baseline', baseline_cfg), ('clip', SMOKE)):
        trainer, optimizer = trainer_of(cfg)
        trainable = {n for n, p in trainer.named_parameters() if p.requires_grad}
        with torch.no_grad():
            arms[name] = (trainable, trainer(batch, num_norm(batch)), optimizer)
    trainable, losses, optimizer = arms['baseline']
    assert trainable == {'model.' + n for n in bevformer_params}
    assert sum(len(g['params']) for g in optimizer.param_groups) == len(bevformer_params)
    assert set(losses) == set(eq1_terms())
    trainable, losses, _ = arms['clip']
    assert {n for n in trainable if n.startswith('model.')} == {'model.' + n for n in bevformer_params}
    assert {n.split('.')[0] for n in trainable if not n.startswith('model.')} == {'gt_bev', 'gt_qi'}
    assert set(losses) - set(eq1_terms()) == {'loss_gt_bev'} | {'gt_qi.' + k for k in eq1_terms()}


def test_the_step_computes_every_term_of_eq6_and_total_loss_weighs_them(batch):
    """L = L_base + w_bev·L_GT-BEV + w_qi·L_GT-QI: every term present, and total_loss moves with each weight by
    exactly that term (hand sums over the named terms)."""
    trainer, _ = trainer_of()
    with torch.no_grad():
        losses = trainer(batch, num_norm(batch))
    base = eq1_terms()
    qi = ['gt_qi.' + k for k in base]
    assert set(losses) == set(base) | {'loss_gt_bev'} | set(qi)
    assert all(torch.isfinite(v) and v > 0 for v in losses.values())
    hand = sum(losses[k] for k in base) + SMOKE.gt_bev_weight * losses['loss_gt_bev'] \
        + SMOKE.gt_qi_weight * sum(losses[k] for k in qi)
    assert torch.allclose(train.total_loss(losses, SMOKE), hand, rtol=1e-6)
    heavier = replace(SMOKE, gt_bev_weight=3.0, gt_qi_weight=0.5)
    delta = train.total_loss(losses, heavier) - train.total_loss(losses, SMOKE)
    assert torch.allclose(delta, 2.0 * losses['loss_gt_bev'] - 0.5 * sum(losses[k] for k in qi), rtol=1e-5)


@pytest.mark.parametrize('weights, absent', [(dict(gt_bev_weight=0.0), 'loss_gt_bev'),
                                             (dict(gt_qi_weight=0.0), 'gt_qi.'),
                                             (dict(gt_bev_weight=0.0, gt_qi_weight=0.0), 'gt')])
def test_a_zero_weight_switches_its_module_off(batch, weights, absent):
    """A module whose weight is 0 is not built and adds no term; without GT-QI the decoder sees the Nq learned
    queries only (hooked decoder outputs)."""
    trainer, _ = trainer_of(replace(SMOKE, **weights))
    seen = []
    trainer.model.decoder.register_forward_hook(lambda m, args, out: seen.append(out['cls_logits'].shape[2]))
    with torch.no_grad():
        losses = trainer(batch, num_norm(batch))
    assert not any(k.startswith(absent) for k in losses) and 'loss_cls' in losses
    assert (trainer.gt_qi is None) == (weights.get('gt_qi_weight', 1.0) == 0)
    assert (trainer.gt_bev is None) == all(v == 0 for v in (weights.get('gt_bev_weight', 1.0),
                                                             weights.get('gt_qi_weight', 1.0)))
    Nq, G = SMOKE.model_overrides['num_query'], max(len(b) for b in batch['gt_labels'])
    assert seen == [Nq if trainer.gt_qi is None else Nq + G]


def test_cls_and_bbox_weights_scale_the_perception_losses(batch):
    """cls_weight and bbox_weight reach L_base and L_GT-QI (and the matching costs, scaled alike, so the same
    assignment): doubling both doubles every loss_cls and loss_bbox and leaves the other terms."""
    trainer, _ = trainer_of()
    heavy = replace(SMOKE, cls_weight=2 * SMOKE.cls_weight, bbox_weight=2 * SMOKE.bbox_weight)
    trainer2, _ = trainer_of(heavy)
    with torch.no_grad():
        a, b = trainer(batch, num_norm(batch)), trainer2(batch, num_norm(batch))
    for k in a:
        factor = 2.0 if k.endswith(('loss_cls', 'loss_bbox')) else 1.0
        assert torch.allclose(b[k], factor * a[k], rtol=1e-6), k


#### The gradient paths ####


def test_gt_bev_loss_trains_the_bev_encoder_and_the_gt_encoder_not_the_decoder(batch):
    """Eq. (3)-(4): L_GT-BEV pools the current BEV, so its gradient reaches the BEV encoder, the BEV queries and
    the image backbone (the paper's claim), the GT encoder and the logit scale; not the decoder."""
    trainer, _ = trainer_of()
    g = grads(trainer(batch, num_norm(batch))['loss_gt_bev'], trainer)
    enc = [n for n in g if n.startswith('model.encoder.') and n.endswith('weight')]
    assert enc and all(nonzero(g[n]) for n in enc), [n for n in enc if not nonzero(g[n])]
    assert nonzero(g['model.bev_embedding.weight'])
    assert all(nonzero(v) for n, v in g.items() if n.startswith('model.img_backbone.') and n.endswith('weight'))
    assert nonzero(g['gt_bev.logit_scale']) and nonzero(g['gt_bev.encoder.mlp.0.weight'])
    assert not any(nonzero(v) for n, v in g.items() if n.startswith(('model.decoder.', 'gt_qi.')))


@pytest.mark.parametrize('reference', ['learned', 'centre'])
def test_gt_qi_loss_trains_the_decoder_not_the_learned_queries(batch, reference):
    """Eq. (5): L_GT-QI reaches every decoder layer, the branches, the GT-query projection and the GT encoder;
    never the learned query embeddings. The reference-point layer: the GT queries go through it in the paper's
    reading ('learned'), not when they start at the GT centres ('centre')."""
    trainer, _ = trainer_of(replace(SMOKE, gt_qi_reference=reference))
    losses = trainer(batch, num_norm(batch))
    g = grads(sum(v for k, v in losses.items() if k.startswith('gt_qi.')), trainer)
    dec = [n for n in g if n.startswith('model.decoder.layers.') and n.endswith('weight')]
    assert dec and all(nonzero(g[n]) for n in dec), [n for n in dec if not nonzero(g[n])]
    assert nonzero(g['model.cls_branches.0.0.weight']) and nonzero(g['model.reg_branches.1.0.weight'])
    assert nonzero(g['gt_qi.pos_proj.weight']) and nonzero(g['gt_bev.encoder.mlp.2.weight'])
    assert not nonzero(g['model.query_embedding.weight'])
    assert nonzero(g['model.reference_points.weight']) == (reference == 'learned')


def test_gt_queries_are_decoded_under_the_leak_free_mask(batch):
    """In the training forward, the learned queries' decoder outputs do not move when the GT queries do (other GT
    boxes of the same count: the same shapes), while the GT queries' outputs do. Eval mode: a forward in train
    mode updates BatchNorm's running statistics, which the next call's history pass reads."""
    trainer, _ = trainer_of()
    trainer.eval()
    outs = []
    trainer.model.decoder.register_forward_hook(lambda m, args, out: outs.append(out))
    moved = dict(batch, gt_boxes=[b + torch.tensor([3.0, -2.0, 0.5, 0.2, 0.3, 0.1, 0.7, 1.0, -1.0]) for b in
                                  batch['gt_boxes']])
    with torch.no_grad():
        trainer(batch, num_norm(batch))
        trainer(moved, num_norm(batch))
    Nq = SMOKE.model_overrides['num_query']
    for k in ('cls_logits', 'box_code'):
        assert torch.equal(outs[0][k][:, :, :Nq], outs[1][k][:, :, :Nq]), k
        assert not torch.allclose(outs[0][k][:, :, Nq:], outs[1][k][:, :, Nq:]), k


#### The optimization step: normalization over processes, clipping, schedule ####


def test_two_processes_give_the_gradients_of_one_with_both_batches(tmp_path, torchrun):
    """BEVFormer's reduce_mean: the loss is normalized by the GT count averaged over the processes, so two
    processes, one sample each (DDP averages their gradients), give the gradients of one process with both
    samples. The two samples hold different GT counts: a process normalizing by its own count would not."""
    cfg = worker.pair_config()
    both = worker.pair_batch(cfg, worker.PAIR)
    assert len(both['gt_labels'][0]) != len(both['gt_labels'][1])
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        ref = worker.step_gradients(cfg, both)
    finally:
        torch.set_num_threads(threads)
    rc, out = torchrun(['--nproc_per_node=2', os.path.join(ROOT, 'tests', 'ddp_step_worker.py'), str(tmp_path)],
                       tmp_path / 'torchrun.out')
    assert rc == 0 and out.count(' done') == 2, out[-3000:]
    g0, g1 = (torch.load(tmp_path / f'grads{r}.pt') for r in (0, 1))
    assert g0.keys() == g1.keys() == ref.keys()
    for n, want in ref.items():
        assert torch.equal(g0[n], g1[n]), n  # DDP: one averaged gradient on both
        tol = 1e-4 * float(want.abs().max()) + 1e-8
        assert float((g0[n] - want).abs().max()) <= tol, (n, float((g0[n] - want).abs().max()), tol)


def test_gradients_are_clipped_at_grad_clip(batch):
    """train_step clips the global gradient norm at cfg.grad_clip (BF grad_clip max_norm 35): with a clip below the
    gradient's norm the stepped gradients have exactly that norm; with a large one, their own."""
    def norm_after(cfg):
        trainer, optimizer = trainer_of(cfg)
        train.train_step(trainer, optimizer, None, batch, cfg)
        return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in trainer.parameters()
                                                           if p.grad is not None])))
    free = norm_after(replace(SMOKE, grad_clip=1e9))
    assert free > 1e-2
    assert norm_after(replace(SMOKE, grad_clip=1e-2)) == pytest.approx(1e-2, rel=1e-4)


def test_the_step_follows_the_schedule_in_both_parameter_groups(batch):
    """train_step steps the scheduler: after k steps the lr of the rest is lr·lr_factor(k) and the backbone's
    lr·backbone_lr_mult·lr_factor(k) (BF paramwise_cfg img_backbone lr_mult)."""
    cfg = replace(SMOKE, backbone_lr_mult=0.1)
    trainer, optimizer = trainer_of(cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: train.lr_factor(k, cfg))
    names = {id(p): n for n, p in trainer.named_parameters()}
    for k in range(1, 4):
        train.train_step(trainer, optimizer, scheduler, batch, cfg)
        for group in optimizer.param_groups:
            backbone = all(names[id(p)].startswith('model.img_backbone.') for p in group['params'])
            want = cfg.lr * (cfg.backbone_lr_mult if backbone else 1.0) * train.lr_factor(k, cfg)
            assert group['lr'] == pytest.approx(want, rel=1e-12), (k, backbone)
    assert {len(g['params']) > 0 for g in optimizer.param_groups} == {True} and len(optimizer.param_groups) == 2


#### The training inputs ####


def test_the_current_bev_reads_its_history_frame(batch):
    """encode_queue: the current frame's BEV depends on the history frame's images (BF obtain_history_bev) where
    the history exists, and equals the encoding without history where it does not."""
    trainer, _ = trainer_of()
    model = trainer.model.eval()
    other = dict(batch, img=batch['img'].clone())
    other['img'][:, 0] = torch.flip(other['img'][:, 0], [-1])  # another history image, the same current one
    with torch.no_grad():
        bev = train.encode_queue(model, batch)
        bev_other = train.encode_queue(model, other)
        alone = model.encode(batch['img'][:, -1], batch['lidar2img'][:, -1], batch['can_bus'][:, -1])
        cut = dict(batch, exists=torch.zeros_like(batch['exists']))
        bev_cut = train.encode_queue(model, cut)
    assert batch['exists'][:, -1].all()
    assert not torch.allclose(bev, bev_other, atol=1e-4) and not torch.allclose(bev, alone, atol=1e-4)
    assert torch.allclose(bev_cut, alone, atol=1e-5, rtol=1e-5)


def test_make_batch_gives_each_queue_frame_its_can_bus_delta(batch):
    """make_batch: each frame's can_bus in BEVFormer's delta form against the frame before it in its queue
    (bevformer.can_bus_deltas), the first frame of a queue with no history; the GT of the last frame only."""
    ds, mcfg = train.synthetic_split(SMOKE, 'train'), config.model_config(SMOKE)
    for b, i in enumerate(worker.PAIR):
        q = train.training_queue(i, 0, SMOKE, mcfg)
        raw = torch.stack([torch.as_tensor(ds.meta(j)['can_bus']) for j in q])            # (T, 18) absolute
        assert q == [i - 2, i] and batch['exists'][b].tolist() == [False, True]
        d = batch['can_bus'][b].double()
        assert torch.allclose(d[1, :3], (raw[1, :3] - raw[0, :3]), atol=1e-4)
        turn = (raw[1, 17] - raw[0, 17] + 180) % 360 - 180
        assert float(d[1, 17]) == pytest.approx(float(turn), abs=1e-4) and (d[0, [0, 1, 2, 17]] == 0).all()
        assert torch.equal(d[:, 3:17], raw[:, 3:17].float().double())                    # the rest: absolute
        boxes, labels = train.training_gt(ds.meta(i), 'cpu')
        assert torch.equal(batch['gt_boxes'][b], boxes) and torch.equal(batch['gt_labels'][b], labels)


def images_seen(model, ds, mask, seed):
    """The image (N, 3, H, W) the model receives for each of val samples 0-2 under evaluate.infer_video."""
    seen = []
    hook = model.register_forward_pre_hook(lambda m, args: seen.append(args[0][0].clone()))
    try:
        list(evaluate.infer_video(model, ds, range(3), 'cpu', mask, seed))
    finally:
        hook.remove()
    return seen


@pytest.mark.parametrize('mask', ['2', 'random'])
def test_a_masked_camera_reaches_the_model_as_zeros(mask):
    """evaluate.infer_video's Table 3 protocol: the masked camera's normalized image is 0 (the mean colour) when the
    model sees it, the other cameras untouched; 'random' blanks one camera per sample, drawn from (seed, index)."""
    torch.manual_seed(0)
    model = config.build_model(SMOKE).eval()
    ds = train.synthetic_split(SMOKE, 'val')
    cams = {}
    for seed in (0, 1):
        cams[seed] = []
        for i, x in enumerate(images_seen(model, ds, mask, seed)):
            blank = x.flatten(1).abs().sum(1) == 0                                         # (N,) all-zero cameras
            assert int(blank.sum()) == 1 and torch.equal(x[~blank], ds[i]['img'][~blank])
            cams[seed].append(int(blank.nonzero()[0]))
    if mask == '2':
        assert cams[0] == cams[1] == [2, 2, 2]
    else:
        assert len(set(cams[0] + cams[1])) > 1  # the draw depends on the sample and the seed


def test_table_3_masks_each_camera_about_equally_often_and_reproducibly():
    """'random' over the val split (10 scenes x 20 frames): each of the six cameras is blanked about a sixth of
    the time (a binomial 200 x 1/6 lies in [18, 50] with probability 0.998 per camera), the same seed gives
    the same cameras in any order, another seed other cameras."""
    tiny = config.TRAIN_PRESETS['tiny']
    n = tiny.val_scenes * tiny.frames_per_scene
    draw = {seed: [evaluate.masked_camera('random', seed, i) for i in range(n)] for seed in (0, 1)}
    for seed, cams in draw.items():
        counts = np.bincount(cams, minlength=6)
        assert len(counts) == 6 and all(18 <= c <= 50 for c in counts), (seed, counts)
    assert [evaluate.masked_camera('random', 0, i) for i in reversed(range(n))] == draw[0][::-1]
    assert sum(a != b for a, b in zip(draw[0], draw[1])) > n / 2  # independent draws differ 5/6 of the time
    assert evaluate.masked_camera('none', 0, 7) is None and evaluate.masked_camera('4', 0, 7) == 4


def test_training_gt_keeps_the_seen_boxes_with_a_finite_velocity():
    """training_gt: the GT boxes some camera sees (num_pts > 0), a NaN velocity (an object annotated once) as 0."""
    sample = {'num_pts': np.array([3, 0, 1]), 'gt_labels': np.array([4, 5, 6]),
              'gt_boxes': np.array([[1, 2, 0, 1, 1, 1, 0, np.nan, np.nan], [9] * 9, [3, 4, 0, 2, 2, 2, 1, 0.5, -1.0]])}
    boxes, labels = train.training_gt(sample, 'cpu')
    assert labels.tolist() == [4, 6] and boxes[:, 7:].tolist() == [[0.0, 0.0], [0.5, -1.0]]
    assert boxes[:, :7].tolist() == [[1, 2, 0, 1, 1, 1, 0], [3, 4, 0, 2, 2, 2, 1]]


def test_checkpoint_model_loads_strictly_into_a_plain_bevformer(batch):
    """After a training step the trainer's `model` is BEVFormer and nothing else: its state dict (what
    save_checkpoint writes as 'model') loads strictly into a fresh BEVFormer of the config, GT modules aside."""
    trainer, optimizer = trainer_of()
    train.train_step(trainer, optimizer, None, batch, SMOKE)
    plain = config.build_model(SMOKE)
    result = plain.load_state_dict(trainer.model.state_dict(), strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert not any(k.startswith(('gt_', 'pos_proj', 'logit_scale')) for k in trainer.model.state_dict())
    assert set(trainer.gt_modules()) == {'gt_bev', 'gt_qi'}
    assert isinstance(trainer.model, bevformer.BEVFormer)
