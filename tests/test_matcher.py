"""matcher.py: Hungarian matching against brute force and a loop-built cost; L_perc against hand computations."""
import itertools
import math

import pytest
import torch

import matcher
from matcher import CODE_WEIGHTS, HungarianMatcher, detection_losses, perception_loss


def sig(x):
    return 1.0 / (1.0 + math.exp(-x))


def loop_cost(cls_logits, box_preds, gt_labels, gt_boxes, wc=2.0, wb=0.25, a=0.25, g=2.0, eps=1e-12):
    """(Q, G) matching cost with plain Python floats (mmdet FocalLossCost + BBox3DL1Cost written out)."""
    Q, G = cls_logits.shape[0], gt_labels.shape[0]
    cost = [[0.0] * G for _ in range(Q)]
    for q in range(Q):
        for j in range(G):
            p = sig(float(cls_logits[q, gt_labels[j]]))
            pos = -math.log(p + eps) * a * (1 - p) ** g
            neg = -math.log(1 - p + eps) * (1 - a) * p ** g
            l1 = sum(abs(float(box_preds[q, d]) - float(gt_boxes[j, d])) for d in range(8))
            cost[q][j] = wc * (pos - neg) + wb * l1
    return cost


def brute_force_min(cost):
    """Minimum total cost over every one-to-one assignment of min(Q, G) pairs."""
    Q, G = len(cost), len(cost[0])
    if Q >= G:
        return min(sum(cost[perm[j]][j] for j in range(G)) for perm in itertools.permutations(range(Q), G))
    return min(sum(cost[q][perm[q]] for q in range(Q)) for perm in itertools.permutations(range(G), Q))


def problem(Q, G, K=4, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    cls = torch.randn(Q, K, generator=gen, dtype=dtype) * 2
    box = torch.randn(Q, 10, generator=gen, dtype=dtype)
    labels = torch.randint(0, K, (G,), generator=gen)
    gt = torch.randn(G, 10, generator=gen, dtype=dtype)
    return cls, box, labels, gt


#### Matching ####


def test_cost_equals_loop_reference_and_ignores_velocity():
    cls, box, labels, gt = problem(5, 4, seed=1)
    ref = torch.tensor(loop_cost(cls, box, labels, gt), dtype=torch.float64)
    cost = HungarianMatcher().cost(cls, box, labels, gt)
    assert torch.allclose(cost, ref, atol=1e-10), (cost - ref).abs().max()
    box2, gt2 = box.clone(), gt.clone()
    box2[:, 8:] += 5.0
    gt2[:, 8:] -= 3.0
    assert torch.equal(HungarianMatcher().cost(cls, box2, labels, gt2), cost)


@pytest.mark.parametrize('Q,G', [(4, 3), (5, 5), (3, 5), (2, 4), (6, 2), (1, 3)])
def test_assignment_is_optimal_against_brute_force(Q, G):
    m = HungarianMatcher()
    for seed in range(4):
        cls, box, labels, gt = problem(Q, G, seed=seed)
        pred_idx, gt_idx = m(cls, box, labels, gt)
        assert pred_idx.dtype == torch.int64 and gt_idx.dtype == torch.int64
        assert len(pred_idx) == len(gt_idx) == min(Q, G)
        assert len(set(pred_idx.tolist())) == min(Q, G) and len(set(gt_idx.tolist())) == min(Q, G)
        cost = loop_cost(cls, box, labels, gt)
        total = sum(cost[p][j] for p, j in zip(pred_idx.tolist(), gt_idx.tolist()))
        assert total == pytest.approx(brute_force_min(cost), abs=1e-9)


def test_empty_gt_gives_empty_indices():
    m = HungarianMatcher()
    cls, box, _, _ = problem(6, 0)
    p, g = m(cls, box, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 10, dtype=torch.float64))
    assert p.shape == g.shape == (0,) and p.dtype == g.dtype == torch.int64
    out = m.match_batch(torch.randn(2, 6, 4), torch.randn(2, 6, 10),
                        [torch.zeros(0, dtype=torch.int64)] * 2, [torch.zeros(0, 10)] * 2)
    assert all(p.numel() == 0 and g.numel() == 0 for p, g in out)


def test_batched_equals_per_sample():
    m = HungarianMatcher()
    gen = torch.Generator().manual_seed(3)
    B, Q, K = 3, 7, 10
    cls, box = torch.randn(B, Q, K, generator=gen), torch.randn(B, Q, 10, generator=gen)
    sizes = [4, 0, 9]  # includes an empty sample and G > Q
    labels = [torch.randint(0, K, (s,), generator=gen) for s in sizes]
    gts = [torch.randn(s, 10, generator=gen) for s in sizes]
    batched = m.match_batch(cls, box, labels, gts)
    for b in range(B):
        p, g = m(cls[b], box[b], labels[b], gts[b])
        assert torch.equal(batched[b][0], p) and torch.equal(batched[b][1], g)


def test_matcher_rejects_bad_input():
    m = HungarianMatcher()
    cls, box, labels, gt = problem(4, 2, seed=5)
    with pytest.raises(ValueError, match='box_preds'):
        m(cls, box[:, :9], labels, gt)
    with pytest.raises(ValueError, match='gt_labels'):
        m(cls, box, torch.tensor([0, 9]), gt)
    with pytest.raises(ValueError, match='gt_boxes'):
        m(cls, box, labels, gt[:1])
    bad = cls.clone()
    bad[0, 0] = float('nan')
    with pytest.raises(ValueError, match='non-finite'):
        m(bad, box, labels, gt)
    with pytest.raises(ValueError, match='gt_labels'):
        m.match_batch(cls[None], box[None], [labels, labels], [gt, gt])


#### Perception loss ####


def test_loss_equals_hand_computation():
    # B = 1, Q = 3, K = 2; GT 0 (class 1) -> query 2 and GT 1 (class 0) -> query 0; query 1 is background.
    cls = torch.tensor([[[0.5, -1.0], [2.0, 0.0], [-0.3, 1.2]]], dtype=torch.float64)
    box = torch.arange(30, dtype=torch.float64).view(1, 3, 10) / 10
    labels = [torch.tensor([1, 0])]
    gt = [torch.stack([torch.full((10,), 2.0), torch.full((10,), -1.0)]).double()]
    idx = [(torch.tensor([2, 0]), torch.tensor([0, 1]))]
    out = perception_loss(cls, box, labels, gt, idx)

    target = {(2, 1): 1.0, (0, 0): 1.0}
    focal = 0.0
    for q in range(3):
        for c in range(2):
            x, t = float(cls[0, q, c]), target.get((q, c), 0.0)
            p = sig(x)
            bce = -(t * math.log(p) + (1 - t) * math.log(1 - p))
            pt = (1 - p) * t + p * (1 - t)
            focal += bce * (0.25 * t + 0.75 * (1 - t)) * pt ** 2
    l1 = 0.0
    for q, j in ((2, 0), (0, 1)):
        l1 += sum(CODE_WEIGHTS[d] * abs(float(box[0, q, d]) - float(gt[0][j, d])) for d in range(10))
    assert float(out['loss_cls']) == pytest.approx(2.0 * focal / 2, rel=1e-12)
    assert float(out['loss_bbox']) == pytest.approx(0.25 * l1 / 2, rel=1e-12)

    # an explicit normalizer replaces the matched count; it is clamped at 1 like the official avg factors
    out5 = perception_loss(cls, box, labels, gt, idx, num_norm=5.0)
    assert float(out5['loss_cls']) == pytest.approx(2.0 * focal / 5, rel=1e-12)
    out0 = perception_loss(cls, box, labels, gt, idx, num_norm=torch.tensor(0.25))
    assert float(out0['loss_bbox']) == pytest.approx(0.25 * l1, rel=1e-12)


def test_a_matched_gt_with_a_non_finite_code_leaves_the_l1_only():
    """A zero-size GT (log 0 = -inf in its code) is out of loss_bbox, as the official isfinite filter leaves it, and
    still a positive of loss_cls and of the normalizer: loss_bbox = 0.25 · Σ over the finite matched rows / n."""
    cls = torch.zeros(2, 4, 2, dtype=torch.float64)
    box = torch.arange(80, dtype=torch.float64).view(2, 4, 10) / 10
    labels = [torch.tensor([0, 1, 0]), torch.tensor([1])]
    gt = [torch.zeros(3, 10, dtype=torch.float64), torch.ones(1, 10, dtype=torch.float64)]
    gt[0][2, 2] = float('-inf')
    idx = [(torch.tensor([3, 1, 0]), torch.tensor([0, 1, 2])), (torch.tensor([2]), torch.tensor([0]))]
    out = perception_loss(cls, box, labels, gt, idx, code_weights=(1.0,) * 10)
    rows = [(0, 3, gt[0][0]), (0, 1, gt[0][1]), (1, 2, gt[1][0])]          # query 0 of sample 0 holds the -inf GT
    l1 = sum(float((box[b, q] - g).abs().sum()) for b, q, g in rows)
    assert float(out['loss_bbox']) == pytest.approx(0.25 * l1 / 4, rel=1e-12)   # n = 4 matched queries
    assert list(out) == ['loss_cls', 'loss_bbox'] and torch.isfinite(out['loss_cls'])


def test_no_gt_is_all_background_and_finite():
    cls = torch.randn(2, 5, 10, requires_grad=True)
    box = torch.randn(2, 5, 10, requires_grad=True)
    empty = [torch.zeros(0, dtype=torch.int64)] * 2
    idx = [(torch.zeros(0, dtype=torch.int64),) * 2] * 2
    out = perception_loss(cls, box, empty, [torch.zeros(0, 10)] * 2, idx)
    ref = 2.0 * matcher.sigmoid_focal_loss(cls, torch.zeros_like(cls)).sum()  # normalizer max(0, 1) = 1
    assert torch.allclose(out['loss_cls'], ref) and out['loss_bbox'].item() == 0.0
    (out['loss_cls'] + out['loss_bbox']).backward()
    assert torch.isfinite(cls.grad).all() and cls.grad.abs().sum() > 0


def test_unmatched_rows_do_not_enter_l1_and_gradients_reach_inputs():
    gen = torch.Generator().manual_seed(7)
    cls = torch.randn(2, 6, 10, generator=gen, requires_grad=True)
    box = torch.randn(2, 6, 10, generator=gen, requires_grad=True)
    labels = [torch.tensor([3, 1]), torch.tensor([0])]
    gt = [torch.randn(2, 10, generator=gen), torch.randn(1, 10, generator=gen)]
    idx = [(torch.tensor([1, 4]), torch.tensor([1, 0])), (torch.tensor([5]), torch.tensor([0]))]
    out = perception_loss(cls, box, labels, gt, idx)
    (out['loss_cls'] + out['loss_bbox']).backward()
    matched = torch.zeros(2, 6, dtype=torch.bool)
    matched[0, [1, 4]] = True
    matched[1, 5] = True
    assert (box.grad[~matched] == 0).all() and (box.grad[matched].abs().sum(-1) > 0).all()
    assert (cls.grad.abs().sum(-1) > 0).all()  # every query is supervised by the focal term
    box2 = box.detach().clone()
    box2[~matched] += 100.0
    assert torch.equal(perception_loss(cls, box2, labels, gt, idx)['loss_bbox'], out['loss_bbox'])


def test_non_finite_target_rows_are_left_out_like_the_official_filter():
    cls, box = torch.randn(1, 3, 10), torch.randn(1, 3, 10)
    gt = torch.randn(2, 10)
    gt[1, 2] = -float('inf')  # log 0 width
    idx = [(torch.tensor([0, 2]), torch.tensor([0, 1]))]
    out = perception_loss(cls, box, [torch.tensor([1, 2])], [gt], idx)
    ref = 0.25 * ((box[0, 0] - gt[0]).abs() * torch.tensor(CODE_WEIGHTS)).sum() / 2
    assert torch.allclose(out['loss_bbox'], ref)


def test_query_valid_rows_contribute_nothing():
    gen = torch.Generator().manual_seed(11)
    cls, box = torch.randn(1, 5, 10, generator=gen), torch.randn(1, 5, 10, generator=gen)
    labels, gt = [torch.tensor([2, 7])], [torch.randn(2, 10, generator=gen)]
    idx = [(torch.tensor([0, 1]), torch.tensor([0, 1]))]
    valid = torch.tensor([[True, True, True, False, False]])
    out = perception_loss(cls, box, labels, gt, idx, query_valid=valid)
    ref = perception_loss(cls[:, :3], box[:, :3], labels, gt, idx)
    assert torch.allclose(out['loss_cls'], ref['loss_cls']) and torch.allclose(out['loss_bbox'], ref['loss_bbox'])
    cls2 = cls.clone()
    cls2[0, 3:] = 50.0
    assert torch.equal(perception_loss(cls2, box, labels, gt, idx, query_valid=valid)['loss_cls'], out['loss_cls'])
    with pytest.raises(ValueError, match='query_valid'):
        perception_loss(cls, box, labels, gt, [(torch.tensor([0, 4]), torch.tensor([0, 1]))], query_valid=valid)


def test_loss_rejects_bad_input():
    cls, box = torch.randn(1, 3, 10), torch.randn(1, 3, 10)
    labels, gt = [torch.tensor([1])], [torch.randn(1, 10)]
    with pytest.raises(ValueError, match='indices'):
        perception_loss(cls, box, labels, gt, [(torch.tensor([3]), torch.tensor([0]))])
    with pytest.raises(ValueError, match='indices'):
        perception_loss(cls, box, labels, gt, [])
    with pytest.raises(ValueError, match='gt_boxes'):
        perception_loss(cls, box, labels, [], [(torch.tensor([0]), torch.tensor([0]))])
    with pytest.raises(ValueError, match='cls_logits'):
        perception_loss(cls[0], box, labels, gt, [(torch.tensor([0]), torch.tensor([0]))])


#### Every decoder layer ####


def test_detection_losses_match_every_layer_and_name_the_terms():
    gen = torch.Generator().manual_seed(13)
    L, B, Q, K = 3, 2, 6, 10
    all_cls = torch.randn(L, B, Q, K, generator=gen)
    all_box = torch.randn(L, B, Q, 10, generator=gen)
    labels = [torch.randint(0, K, (3,), generator=gen), torch.randint(0, K, (8,), generator=gen)]
    gts = [torch.randn(3, 10, generator=gen), torch.randn(8, 10, generator=gen)]
    m = HungarianMatcher()
    out = detection_losses(all_cls, all_box, labels, gts, matcher=m)
    assert set(out) == {'loss_cls', 'loss_bbox', 'd0.loss_cls', 'd0.loss_bbox', 'd1.loss_cls', 'd1.loss_bbox'}
    for i, tag in enumerate(['d0.', 'd1.', '']):
        idx = [m(all_cls[i, b], all_box[i, b], labels[b], gts[b]) for b in range(B)]  # matched per layer
        ref = perception_loss(all_cls[i], all_box[i], labels, gts, idx)
        assert torch.equal(out[tag + 'loss_cls'], ref['loss_cls'])
        assert torch.equal(out[tag + 'loss_bbox'], ref['loss_bbox'])

    fixed = [(torch.arange(3), torch.arange(3)), (torch.arange(6), torch.arange(6))]
    out = detection_losses(all_cls, all_box, labels, gts, indices=fixed, prefix='gt_qi.', num_norm=4.0)
    assert set(out) == {'gt_qi.loss_cls', 'gt_qi.loss_bbox', 'gt_qi.d0.loss_cls', 'gt_qi.d0.loss_bbox',
                        'gt_qi.d1.loss_cls', 'gt_qi.d1.loss_bbox'}
    ref = perception_loss(all_cls[0], all_box[0], labels, gts, fixed, num_norm=4.0)
    assert torch.equal(out['gt_qi.d0.loss_bbox'], ref['loss_bbox'])
    with pytest.raises(ValueError, match='matcher or indices'):
        detection_losses(all_cls, all_box, labels, gts, matcher=m, indices=fixed)
    with pytest.raises(ValueError, match='all_box'):
        detection_losses(all_cls, all_box[..., :9], labels, gts)
