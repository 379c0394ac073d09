"""gt_bev.py and gt_qi.py: the GT flow of CLIP-BEVFormer (GT-BEV Eq. 2–4, GT-QI Eq. 5).

Pure parts against loop references and hand computations first; then, against the real bevformer.BEVFormer,
leak-freedom of the masked decode. The training step that uses them (gradient paths, the mask in training, the
strict load of the trained model) is tests/test_training_step.py's.
"""
import math

import pytest
import torch
import torch.nn as nn

import bevformer
import gt_bev
from bevformer import BEVFormer, encode_boxes
from gt_bev import GTBEV, GTEncoder, box_pool, contrastive_loss, footprint_points
from gt_qi import GTQueries, build_gt_self_attn_mask, build_self_attn_mask, gt_qi_loss, split_outputs

PC = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def sig(x):
    return 1.0 / (1.0 + math.exp(-x))


#### GT encoder ####


def test_digit_features_by_hand():
    box = torch.tensor([[25.6, -51.2, 3.0, 2.0, 4.0, 1.5, math.pi / 6, 7.0, -3.0]], dtype=torch.float64)
    f = gt_bev.digit_features(torch.tensor([3]), box, 10, PC)
    ref = [0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0.75, 0.0, 1.0, math.log(2.0), math.log(4.0), math.log(1.5), 0.5,
           math.sqrt(3) / 2]
    assert f.shape == (1, 18)
    assert torch.allclose(f[0], torch.tensor(ref, dtype=torch.float64), atol=1e-12)


def test_gt_encoder_shape_velocity_free_and_checked():
    torch.manual_seed(0)
    enc = GTEncoder(10, 32, PC)
    assert [tuple(p.shape) for p in enc.parameters()] == [(32, 18), (32,), (32, 32), (32,)]
    boxes = torch.tensor([[1.0, 2.0, 0.0, 1.8, 4.5, 1.6, 0.3, 5.0, 1.0]] * 2)
    beta = enc(torch.tensor([0, 4]), boxes)
    assert beta.shape == (2, 32)
    moved = boxes.clone()
    moved[:, 7:] = -9.0  # velocity is not an input
    assert torch.equal(enc(torch.tensor([0, 4]), moved), beta)
    with pytest.raises(ValueError, match='labels'):
        enc(torch.tensor([0, 10]), boxes)
    with pytest.raises(ValueError, match='boxes'):
        enc(torch.tensor([0, 1]), boxes[:, :5])


def test_gtbev_encode_order_logit_scale_and_encoder_seam():
    m = GTBEV(10, 16, PC)
    assert m.logit_scale.item() == pytest.approx(math.log(1 / 0.07))
    labels = [torch.tensor([1, 2]), torch.zeros(0, dtype=torch.int64), torch.tensor([9])]
    boxes = [torch.rand(2, 9) + 1, torch.zeros(0, 9), torch.rand(1, 9) + 1]
    beta, bidx, bcat, lcat = m.encode(labels, boxes)
    assert beta.shape == (3, 16) and bidx.tolist() == [0, 0, 2] and lcat.tolist() == [1, 2, 9]
    assert torch.equal(bcat, torch.cat(boxes)) and torch.allclose(beta, m.encoder(lcat, bcat))

    class Other(nn.Module):  # any (labels, boxes) -> (N, C) module plugs in, e.g. a text encoder
        def forward(self, labels, boxes):
            return boxes[:, :4] * (labels[:, None] + 1)

    other = GTBEV(10, 4, PC, encoder=Other())
    assert torch.equal(other.encode(labels, boxes)[0], Other()(lcat, bcat))


#### Crop and pool ####


def loop_bilinear(bev_b, x, y, pc):
    """Bilinear read of one (C, H, W) map at lidar (x, y), zero outside, from the cell-centre layout."""
    C, H, W = bev_b.shape
    dx, dy = (pc[3] - pc[0]) / W, (pc[4] - pc[1]) / H
    fj, fi = (x - pc[0]) / dx - 0.5, (y - pc[1]) / dy - 0.5  # continuous column / row index of cell centres
    j0, i0 = math.floor(fj), math.floor(fi)
    out = torch.zeros(C, dtype=bev_b.dtype)
    for i, wi in ((i0, 1 - (fi - i0)), (i0 + 1, fi - i0)):
        for j, wj in ((j0, 1 - (fj - j0)), (j0 + 1, fj - j0)):
            if 0 <= i < H and 0 <= j < W:
                out += wi * wj * bev_b[:, i, j]
    return out


def loop_box_pool(bev, boxes, batch_index, pc, grid):
    out = []
    for n in range(boxes.shape[0]):
        cx, cy, _, w, l, _, yaw = [float(v) for v in boxes[n, :7]]
        acc = 0
        for a in range(grid):
            for b in range(grid):
                u, v = (a + 0.5) / grid - 0.5, (b + 0.5) / grid - 0.5
                # rotate the box-frame offset (u·l along the heading, v·w across it) by yaw
                px = cx + math.cos(yaw) * u * l - math.sin(yaw) * v * w
                py = cy + math.sin(yaw) * u * l + math.cos(yaw) * v * w
                acc = acc + loop_bilinear(bev[int(batch_index[n])], px, py, pc)
        out.append(acc / grid ** 2)
    return torch.stack(out)


def test_box_pool_equals_loop_reference():
    gen = torch.Generator().manual_seed(1)
    pc = (-8.0, -6.0, -5.0, 8.0, 6.0, 3.0)  # 8 columns × 6 rows of 2 m cells
    bev = torch.randn(2, 3, 6, 8, generator=gen, dtype=torch.float64)
    N = 7
    boxes = torch.cat([torch.rand(N, 2, generator=gen, dtype=torch.float64) * 18 - 9,   # some off the edge
                       torch.rand(N, 1, generator=gen, dtype=torch.float64),
                       torch.rand(N, 3, generator=gen, dtype=torch.float64) * 5 + 0.2,
                       torch.rand(N, 1, generator=gen, dtype=torch.float64) * 7 - 3.5,
                       torch.zeros(N, 2, dtype=torch.float64)], 1)
    bidx = torch.tensor([0, 1, 1, 0, 1, 0, 0])
    for grid in (1, 3, 4):
        got = box_pool(bev, boxes, bidx, pc, grid)
        ref = loop_box_pool(bev, boxes, bidx, pc, grid)
        assert torch.allclose(got, ref, atol=1e-12), (got - ref).abs().max()


def coordinate_bev(pc=PC, H=50, W=50):
    """(1, 3, H, W) map whose channels hold each cell centre's x, y and a constant 1."""
    cell_x, cell_y = (pc[3] - pc[0]) / W, (pc[4] - pc[1]) / H
    x = pc[0] + (torch.arange(W, dtype=torch.float64) + 0.5) * cell_x
    y = pc[1] + (torch.arange(H, dtype=torch.float64) + 0.5) * cell_y
    return torch.stack([x[None, :].expand(H, W), y[:, None].expand(H, W), torch.ones(H, W, dtype=torch.float64)])[None]


def test_box_pool_reads_centres_for_any_yaw_and_zeros_off_map():
    bev = coordinate_bev()
    yaws = torch.linspace(-math.pi, math.pi, 13, dtype=torch.float64)
    boxes = []
    for k, yaw in enumerate(yaws):
        w, l = (0.3, 0.5) if k % 3 == 0 else (1.9, 4.6 + k)  # sub-cell boxes too (cell = 2.048 m)
        boxes.append([-40.0 + 6.1 * k, 33.3 - 5.7 * k, 0.0, w, l, 1.5, float(yaw), 0.0, 0.0])
    boxes.append([80.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.4, 0.0, 0.0])    # entirely off the map
    boxes.append([-10.0, -70.0, 0.0, 4.0, 8.0, 1.5, 2.0, 0.0, 0.0])
    boxes = torch.tensor(boxes, dtype=torch.float64)
    alpha = box_pool(bev, boxes, torch.zeros(len(boxes), dtype=torch.int64), PC, grid=4)
    inside = alpha[:-2]
    assert torch.allclose(inside[:, :2], boxes[:-2, :2], atol=1e-9), (inside[:, :2] - boxes[:-2, :2]).abs().max()
    assert torch.allclose(inside[:, 2], torch.ones(len(inside), dtype=torch.float64))
    assert torch.equal(alpha[-2:], torch.zeros(2, 3, dtype=torch.float64))


def test_footprint_follows_devkit_yaw_convention():
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 10.0, 1.0, 0.0, 0, 0]], dtype=torch.float64)
    p = footprint_points(box, grid=4)[0]
    assert p[:, 0].max() == pytest.approx(3.75) and p[:, 1].max() == pytest.approx(0.75)  # l along +x at yaw 0
    box[0, 6] = math.pi / 2
    p = footprint_points(box, grid=4)[0]
    assert p[:, 1].max() == pytest.approx(3.75) and p[:, 0].abs().max() == pytest.approx(0.75)


def test_box_pool_samples_read_only_their_own_map_and_reject_bad_input():
    bev = torch.stack([torch.full((4, 10, 10), 1.0), torch.full((4, 10, 10), 2.0)])
    boxes = torch.tensor([[0.0, 0.0, 0.0, 4.0, 4.0, 1.0, 0.0]] * 3)
    alpha = box_pool(bev, boxes, torch.tensor([1, 0, 1]), PC)
    assert torch.equal(alpha[:, 0], torch.tensor([2.0, 1.0, 2.0]))
    loss = GTBEV(10, 4, PC).loss  # the entry point that checks box_pool's inputs
    beta = torch.randn(3, 4)
    with pytest.raises(ValueError, match='batch_index'):
        loss(bev, boxes, torch.tensor([0, 2, 1]), beta)
    with pytest.raises(ValueError, match='boxes'):
        loss(bev, boxes[:, :6], torch.tensor([0, 0, 1]), beta)
    with pytest.raises(ValueError, match='bev'):
        loss(bev[0], boxes, torch.tensor([0, 0, 0]), beta)


#### Contrastive loss ####


def hand_contrastive(alpha, beta, s):
    N = len(alpha)
    na = [[v / math.sqrt(sum(x * x for x in r)) for v in r] for r in alpha]
    nb = [[v / math.sqrt(sum(x * x for x in r)) for v in r] for r in beta]
    lam = min(math.exp(s), 100.0)
    M = [[lam * sum(a * b for a, b in zip(na[i], nb[j])) for j in range(N)] for i in range(N)]
    row = sum(-M[i][i] + math.log(sum(math.exp(M[i][j]) for j in range(N))) for i in range(N)) / N
    col = sum(-M[j][j] + math.log(sum(math.exp(M[i][j]) for i in range(N))) for j in range(N)) / N
    return (row + col) / 2


def test_contrastive_loss_by_hand_and_symmetric():
    alpha = [[1.0, 0.5, -0.2], [0.1, -1.0, 0.3], [0.7, 0.7, 0.7]]
    beta = [[0.9, 0.4, 0.1], [-0.3, -0.8, 0.5], [0.2, 1.1, 0.4]]
    a, b = torch.tensor(alpha, dtype=torch.float64), torch.tensor(beta, dtype=torch.float64)
    for s in (math.log(1 / 0.07), 0.3, 6.0):  # 6.0: exp(s) > 100, clamped
        ls = torch.tensor(s, dtype=torch.float64)
        got = contrastive_loss(a, b, ls)
        assert float(got) == pytest.approx(hand_contrastive(alpha, beta, s), rel=1e-12)
        assert float(contrastive_loss(b, a, ls)) == pytest.approx(float(got), rel=1e-12)


def test_contrastive_loss_falls_as_alpha_approaches_beta():
    gen = torch.Generator().manual_seed(2)
    beta = torch.randn(6, 16, generator=gen, dtype=torch.float64)
    alpha0 = torch.randn(6, 16, generator=gen, dtype=torch.float64)
    s = torch.tensor(math.log(1 / 0.07), dtype=torch.float64)
    losses = [float(contrastive_loss((1 - t) * alpha0 + t * beta, beta, s)) for t in torch.linspace(0, 1, 6)]
    assert all(x > y for x, y in zip(losses, losses[1:])), losses


def test_contrastive_loss_fewer_than_two_rows_is_a_zero_in_the_graph():
    a = torch.randn(1, 8, requires_grad=True)
    b = torch.randn(1, 8, requires_grad=True)
    s = torch.tensor(2.0, requires_grad=True)
    loss = contrastive_loss(a, b, s)
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.equal(a.grad, torch.zeros_like(a)) and s.grad is not None
    e = torch.zeros(0, 8, requires_grad=True)
    assert contrastive_loss(e, e, s).item() == 0.0
    with pytest.raises(ValueError, match='beta'):  # GTBEV.loss checks contrastive_loss's inputs: β (N, C) of α
        GTBEV(10, 8, PC).loss(torch.randn(1, 8, 10, 10), torch.ones(3, 7), torch.zeros(3, dtype=torch.int64),
                              torch.randn(3, 7))


#### GT queries, mask, split, loss ####


def test_gt_queries_slots_padding_and_reference_points():
    torch.manual_seed(3)
    layer = torch.nn.Linear(8, 3)  # a model's reference layer: BEVFormer.query_reference = σ(Linear(query_pos))
    learned = GTQueries(8, PC)
    q = GTQueries(8, PC, reference='centre')
    q.load_state_dict(learned.state_dict())
    beta = torch.randn(4, 8)
    bidx = torch.tensor([0, 0, 2, 0])  # slots 0, 1, 0, 2; sample 1 has none
    boxes = torch.tensor([[0.0, 0.0, -1.0], [51.2, -51.2, 10.0], [-25.6, 12.8, -5.0], [1.0, 2.0, 3.0]])
    out = q(beta, bidx, boxes, batch_size=3)
    paper = learned(beta, bidx, boxes, batch_size=3, query_reference=lambda pos: layer(pos).sigmoid())
    assert out['query'].shape == out['query_pos'].shape == (3, 3, 8) and out['reference_points'].shape == (3, 3, 3)
    assert out['valid'].tolist() == [[True] * 3, [False] * 3, [True, False, False]]
    for n, (b, s) in enumerate([(0, 0), (0, 1), (2, 0), (0, 2)]):
        assert torch.equal(out['query'][b, s], beta[n])
        assert torch.allclose(out['query_pos'][b, s], q.pos_proj(beta[n]))
        # the paper's reading: the learned queries' reference layer on the GT query's positional part
        assert torch.allclose(paper['reference_points'][b, s], layer(q.pos_proj(beta[n])).sigmoid())
    assert all(torch.equal(paper[k], out[k]) for k in ('query', 'query_pos', 'valid'))
    with pytest.raises(ValueError, match='query_reference'):
        learned(beta, bidx, boxes, batch_size=3)
    with pytest.raises(ValueError, match="reference must be 'learned' or 'centre'"):
        GTQueries(8, PC, reference='gt')
    ref = out['reference_points']
    assert torch.allclose(ref[0, 0], torch.tensor([0.5, 0.5, 0.5])) and torch.allclose(ref[2, 0], torch.tensor([0.25, 0.625, 1e-5]))
    assert (ref > 0).all() and (ref < 1).all()  # clamped into (0, 1)
    assert torch.equal(out['query'][~out['valid']], torch.zeros(5, 8))
    empty = q(torch.zeros(0, 8), torch.zeros(0, dtype=torch.int64), torch.zeros(0, 9), batch_size=2)
    assert empty['query'].shape == (2, 0, 8) and empty['valid'].shape == (2, 0)


def test_mask_equals_loop_reference():
    valid = torch.tensor([[True, True, False], [True, False, False], [False, False, False]])
    Nq = 2
    mask = build_self_attn_mask(Nq, valid)
    assert mask.shape == (3, 5, 5) and mask.dtype == torch.bool
    for b in range(3):
        for r in range(5):
            for c in range(5):
                if r < Nq:
                    allowed = c < Nq
                elif not valid[b, r - Nq]:
                    allowed = c == r
                else:
                    allowed = c >= Nq and bool(valid[b, c - Nq])
                assert bool(mask[b, r, c]) == (not allowed), (b, r, c)


def test_mask_makes_mha_equal_separate_attention_without_nan():
    torch.manual_seed(4)
    C, nH, Nq = 16, 4, 5
    mha = nn.MultiheadAttention(C, nH, batch_first=True).double().eval()
    valid = torch.tensor([[True, True, True], [True, False, False]])
    x = torch.randn(2, Nq + 3, C, dtype=torch.float64)
    mask = build_self_attn_mask(Nq, valid).repeat_interleave(nH, 0)
    out = mha(x, x, x, attn_mask=mask, need_weights=False)[0]
    assert torch.isfinite(out).all()
    alone = mha(x[:, :Nq], x[:, :Nq], x[:, :Nq], need_weights=False)[0]
    assert torch.allclose(out[:, :Nq], alone, atol=1e-12)
    for b, n in ((0, 3), (1, 1)):
        g = x[b:b + 1, Nq:Nq + n]
        assert torch.allclose(out[b:b + 1, Nq:Nq + n], mha(g, g, g, need_weights=False)[0], atol=1e-12)


def test_split_outputs():
    out = dict(cls_logits=torch.randn(2, 3, 7, 10), box_code=torch.randn(2, 3, 7, 10))
    learned, gt = split_outputs(out, 4)
    assert learned['cls_logits'].shape == (2, 3, 4, 10) and gt['box_code'].shape == (2, 3, 3, 10)
    assert torch.equal(torch.cat([learned['box_code'], gt['box_code']], 2), out['box_code'])
    with pytest.raises(ValueError, match='num_query'):
        split_outputs(out, 8)


def test_gt_qi_loss_equals_loop_over_valid_queries():
    gen = torch.Generator().manual_seed(5)
    L, B, G, K = 2, 2, 3, 10
    cls = torch.randn(L, B, G, K, generator=gen, dtype=torch.float64)
    box = torch.randn(L, B, G, 10, generator=gen, dtype=torch.float64)
    cls[:, 1, 1:] = 1e4   # padded slots: anything there must not count
    labels = [torch.tensor([4, 0, 9]), torch.tensor([2])]
    codes = [torch.randn(3, 10, generator=gen, dtype=torch.float64), torch.randn(1, 10, generator=gen, dtype=torch.float64)]
    valid = torch.tensor([[True, True, True], [True, False, False]])
    out = gt_qi_loss(dict(cls_logits=cls, box_code=box), labels, codes, valid)
    assert set(out) == {'gt_qi.loss_cls', 'gt_qi.loss_bbox', 'gt_qi.d0.loss_cls', 'gt_qi.d0.loss_bbox'}
    w = [1.0] * 8 + [0.2, 0.2]
    for layer, tag in ((0, 'gt_qi.d0.'), (1, 'gt_qi.')):
        focal = l1 = 0.0
        for b in range(B):
            for i in range(len(labels[b])):  # GT query i <-> GT i, no matching
                for c in range(K):
                    x, t = float(cls[layer, b, i, c]), float(c == int(labels[b][i]))
                    p = sig(x)
                    bce = -(t * math.log(p) + (1 - t) * math.log(1 - p))
                    focal += bce * (0.25 * t + 0.75 * (1 - t)) * ((1 - p) * t + p * (1 - t)) ** 2
                l1 += sum(w[d] * abs(float(box[layer, b, i, d] - codes[b][i, d])) for d in range(10))
        assert float(out[tag + 'loss_cls']) == pytest.approx(2.0 * focal / 4, rel=1e-10)
        assert float(out[tag + 'loss_bbox']) == pytest.approx(0.25 * l1 / 4, rel=1e-10)
    heavier = gt_qi_loss(dict(cls_logits=cls, box_code=box), labels, codes, valid, weight_cls=3.0, weight_bbox=0.5)
    assert torch.allclose(heavier['gt_qi.loss_cls'], 1.5 * out['gt_qi.loss_cls'])
    assert torch.allclose(heavier['gt_qi.loss_bbox'], 2.0 * out['gt_qi.loss_bbox'])
    with pytest.raises(ValueError, match='valid'):
        gt_qi_loss(dict(cls_logits=cls, box_code=box), labels, codes, torch.ones(2, 3, dtype=torch.bool))


#### Against the real BEVFormer: leak-freedom of the masked decode ####


def small_config(**kw):
    """The 'tiny' preset's layout (32×32 BEV over ±51.2 m, 3 decoder layers) with narrow widths for speed."""
    base = dict(embed_dims=32, num_heads=4, ffn_dims=64, num_encoder_layers=1, num_query=20, img_size=(32, 64))
    base.update(kw)
    return bevformer.get_config('tiny', **base)


def random_gt(counts, seed=0, dtype=torch.float32):
    """Per-sample GT lists: labels (G_b,), boxes (G_b, 9) inside the BEV range."""
    gen = torch.Generator().manual_seed(seed)
    labels, boxes = [], []
    for n in counts:
        labels.append(torch.randint(0, 10, (n,), generator=gen))
        boxes.append(torch.cat([torch.rand(n, 2, generator=gen) * 90 - 45, torch.rand(n, 1, generator=gen) * 4 - 3,
                                torch.rand(n, 3, generator=gen) * 4 + 0.5, torch.rand(n, 1, generator=gen) * 6 - 3,
                                torch.randn(n, 2, generator=gen)], 1).to(dtype))
    return labels, boxes


def centres_as_fractions(code, pc):
    """Box code with cx, cy, cz (metres) mapped to [0, 1] of the BEV range, the decoder's reference space."""
    out = code.clone()
    for d, (lo, hi) in ((0, (pc[0], pc[3])), (1, (pc[1], pc[4])), (4, (pc[2], pc[5]))):
        out[..., d] = (code[..., d] - lo) / (hi - lo)
    return out


def decode_with_gt(model, gtb, gtq, bev, labels, boxes, joint=False):
    """-> (outputs over [learned ‖ GT], (L, B, Nq + G, ·), valid (B, G)). joint=True: the training flow's one pass
    over [learned ‖ GT] under the block mask build_self_attn_mask (train.CLIPBEVFormer.forward); joint=False: the
    reference, decode(bev) beside the GT queries' own pass under build_gt_self_attn_mask."""
    beta, bidx, bcat, _ = gtb.encode(labels, boxes)
    extra = gtq(beta, bidx, bcat, batch_size=bev.shape[0], query_reference=model.query_reference)
    queries = [extra[k] for k in ('query', 'query_pos', 'reference_points')]
    if joint:
        both = [torch.cat(pair, 1) for pair in zip(model.learned_queries(bev.shape[0]), queries)]
        out = model.decode_queries(bev, *both, build_self_attn_mask(model.cfg.num_query, extra['valid']))
    else:
        learned = model.decode(bev)
        gt = model.decode_queries(bev, *queries, build_gt_self_attn_mask(extra['valid']))
        out = {k: torch.cat([learned[k], gt[k]], 2) for k in learned}
    return out, extra['valid']


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
def test_learned_queries_do_not_see_gt_queries(dtype):
    torch.manual_seed(0)
    cfg = small_config()
    model = BEVFormer(cfg).to(dtype).eval()  # eval: dropout off
    gtb, gtq = GTBEV(10, cfg.embed_dims, cfg.pc_range).to(dtype), GTQueries(cfg.embed_dims, cfg.pc_range).to(dtype)
    bev = torch.randn(2, cfg.bev_h * cfg.bev_w, cfg.embed_dims, dtype=dtype)
    labels, boxes = random_gt([5, 2], seed=1, dtype=dtype)  # sample 1 has 3 padded slots
    with torch.no_grad():
        plain = model.decode(bev)
        both, valid = decode_with_gt(model, gtb, gtq, bev, labels, boxes, joint=True)  # the training flow
        two, _ = decode_with_gt(model, gtb, gtq, bev, labels, boxes)                    # the reference passes
    learned, gt = split_outputs(both, cfg.num_query)
    learned2, gt2 = split_outputs(two, cfg.num_query)
    for k in ('cls_logits', 'box_code'):
        assert all(torch.isfinite(v[k]).all() for v in (learned, gt, gt2)), k  # padded slots included
        assert torch.equal(learned2[k], plain[k])
        # the joint pass: its learned rows equal a decode without GT queries, its GT rows the GT queries' own
        # pass, up to rounding: GEMMs over Nt = Nq + G rows round differently from Nq rows (last bits). Centres
        # are compared in the decoder's reference units (fractions of the BEV range): 1e-6 m is below float32's
        # resolution at tens of metres (1 ulp at 40 m = 3.8e-6 m). float32 allows ~40 ulps of 1 (seen: 10 ulps at
        # one thread, where the GEMMs block otherwise); a leak of the GT queries would move them by far more, and
        # float64 checks the same to 1e-12.
        for a, b in ((learned[k], plain[k]), (gt[k], gt2[k])):
            if k == 'box_code':
                a, b = centres_as_fractions(a, cfg.pc_range), centres_as_fractions(b, cfg.pc_range)
            diff = (a - b).abs().max().item()  # ulps of the largest value (logits reach ≈ 6)
            assert diff <= (1e-12 if dtype == torch.float64 else 5e-6) * max(1.0, b.abs().max().item()), diff
    assert gt['cls_logits'].shape == (cfg.num_decoder_layers, 2, 5, 10) and valid.sum() == 7


def test_one_samples_gt_queries_do_not_reach_another_sample():
    torch.manual_seed(1)
    cfg = small_config()
    model = BEVFormer(cfg).double().eval()
    gtb, gtq = GTBEV(10, cfg.embed_dims, cfg.pc_range).double(), GTQueries(cfg.embed_dims, cfg.pc_range).double()
    bev = torch.randn(2, cfg.bev_h * cfg.bev_w, cfg.embed_dims, dtype=torch.float64)
    labels, boxes = random_gt([4, 3], seed=2, dtype=torch.float64)
    labels2, boxes2 = random_gt([2, 0], seed=3, dtype=torch.float64)  # a different sample 0 (fewer GT)
    with torch.no_grad():
        a, _ = decode_with_gt(model, gtb, gtq, bev, labels, boxes)
        b, _ = decode_with_gt(model, gtb, gtq, bev, [labels2[0], labels[1]], [boxes2[0], boxes[1]])
        alone, _ = decode_with_gt(model, gtb, gtq, bev[1:], labels[1:], boxes[1:])  # sample 1 at B = 1
    for k in ('cls_logits', 'box_code'):
        la, ga = split_outputs(a, cfg.num_query)
        lb, gb = split_outputs(b, cfg.num_query)
        l1, g1 = split_outputs(alone, cfg.num_query)
        assert torch.equal(la[k][:, 1], lb[k][:, 1])
        assert torch.allclose(ga[k][:, 1, :3], gb[k][:, 1, :3], atol=1e-12, rtol=0)
        assert torch.allclose(ga[k][:, 1, :3], g1[k][:, 0], atol=1e-12, rtol=0)
        assert not torch.allclose(ga[k][:, 0, :2], gb[k][:, 0, :2])  # sample 0 itself did change


def test_batch_without_any_gt_decodes_and_gives_zero_losses():
    torch.manual_seed(2)
    cfg = small_config()
    model = BEVFormer(cfg).eval()
    gtb, gtq = GTBEV(10, cfg.embed_dims, cfg.pc_range), GTQueries(cfg.embed_dims, cfg.pc_range)
    bev = torch.randn(2, cfg.bev_h * cfg.bev_w, cfg.embed_dims)
    labels, boxes = random_gt([0, 0])
    with torch.no_grad():
        out, valid = decode_with_gt(model, gtb, gtq, bev, labels, boxes)
        plain = model.decode(bev)
    assert valid.shape == (2, 0) and torch.equal(out['cls_logits'], plain['cls_logits'])
    beta, bidx, bcat, _ = gtb.encode(labels, boxes)
    assert gtb.loss(model.bev_map(bev), bcat, bidx, beta).item() == 0.0
    _, gt = split_outputs(out, cfg.num_query)
    losses = gt_qi_loss(gt, labels, [encode_boxes(b) for b in boxes], valid)
    assert all(v.item() == 0.0 for v in losses.values())
