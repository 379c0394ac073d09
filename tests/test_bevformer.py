"""Tests of bevformer.py against slow explicit references, hand-derived geometry and invariants.

The nuScenes rig of scene-0061 is rebuilt here from its calibration table, independently of scenes.py.
"""
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

import bevformer as bf
import evaluate
from nuscenes_metrics import transform_matrix, yaw_to_quat

PC = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

# ---------------------------------------------------------------------------------------------------
# nuScenes rig of scene-0061 (log n015 calibration, sensor->ego): (translation, rotation (w, x, y, z), f, cx, cy)

RIG = [
    ((1.70079118954, 0.0159456324149, 1.51095763913),
     (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
     1266.417203046554, 816.2670197447984, 491.50706579294757),
    ((1.5508477543, -0.493404796419, 1.49574800619),
     (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
     1260.8474446004698, 807.968244525554, 495.3344268742088),
    ((1.52387798135, 0.494631336551, 1.50932822144),
     (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
     1272.5979470598488, 826.6154927353808, 479.75165386361925),
    ((0.0283260309358, 0.00345136761476, 1.57910346144),
     (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
     809.2209905677063, 829.2196003259838, 481.77842384512485),
    ((1.03569100218, 0.484795032713, 1.59097014818),
     (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
     1256.7414812095406, 792.1125740759628, 492.7757465151356),
    ((1.0148780988, -0.480568219723, 1.56239545128),
     (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
     1259.5137405846733, 807.2529053838625, 501.19579884916527),
]
LIDAR2EGO = transform_matrix((0.943713, 0.0, 1.84023),
                             (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817))


def rig_lidar2img(scale=1.0):
    """(6, 4, 4) float64 numpy: K4 · inv(T_cam2ego) · T_lidar2ego, then diag(s, s, 1, 1)."""
    mats = []
    for t, q, f, cx, cy in RIG:
        K = np.eye(4)
        K[0, 0], K[1, 1], K[0, 2], K[1, 2] = f, f, cx, cy
        mats.append(np.diag([scale, scale, 1, 1]) @ K @ np.linalg.inv(transform_matrix(t, q)) @ LIDAR2EGO)
    return np.stack(mats)


def small_cfg(**kw):
    """The 'tiny' preset, narrow, with BEVFormer's one keyframe of history and nearest rotation."""
    base = dict(embed_dims=32, num_heads=4, ffn_dims=64, num_encoder_layers=2, num_decoder_layers=2, num_query=30,
                bev_h=20, bev_w=20, img_size=(64, 96), tiny_cnn_channels=(8, 16, 16, 32), history_gap=1,
                prev_bev_interp='nearest')
    base.update(kw)
    return bf.get_config('tiny', **base)


def bilinear_ref(img, x, y):
    """Explicit bilinear read of img (h, w) at normalized (x, y), align_corners=False, zero outside."""
    h, w = img.shape
    px, py = x * w - 0.5, y * h - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - abs(px - xi)) * (1 - abs(py - yi))
            if 0 <= xi < w and 0 <= yi < h:
                out += wgt * float(img[yi, xi])
    return out


# ---------------------------------------------------------------------------------------------------
# Multi-scale deformable attention (DESIGN.md O20)


def msda_loop(value, shapes, loc, aw):
    """Slow explicit reference of mmcv multi_scale_deformable_attn_pytorch."""
    bs, S, nH, Ch = value.shape
    Q, P = loc.shape[1], loc.shape[4]
    starts = np.cumsum([0] + [h * w for h, w in shapes])
    out = torch.zeros(bs, Q, nH * Ch, dtype=value.dtype)
    for b in range(bs):
        for q in range(Q):
            for m in range(nH):
                for c in range(Ch):
                    acc = 0.0
                    for lvl, (h, w) in enumerate(shapes):
                        vmap = value[b, starts[lvl]:starts[lvl + 1], m, c].reshape(h, w)
                        for p in range(P):
                            x, y = loc[b, q, m, lvl, p].tolist()
                            acc += float(aw[b, q, m, lvl, p]) * bilinear_ref(vmap, x, y)
                    out[b, q, m * Ch + c] = acc
    return out


def test_ms_deform_attn_matches_explicit_loop():
    g = torch.Generator().manual_seed(0)
    shapes = [(6, 4), (3, 2)]
    bs, nH, Ch, Q, P = 2, 2, 3, 4, 3
    value = torch.randn(bs, 30, nH, Ch, generator=g, dtype=torch.float64)
    loc = torch.rand(bs, Q, nH, 2, P, 2, generator=g, dtype=torch.float64) * 1.3 - 0.15   # some outside
    aw = torch.rand(bs, Q, nH, 2, P, generator=g, dtype=torch.float64)
    aw = aw / aw.sum((-1, -2), keepdim=True)
    out = bf.ms_deform_attn(value, torch.tensor(shapes), loc, aw)
    ref = msda_loop(value, shapes, loc, aw)
    assert out.shape == (bs, Q, nH * Ch)
    assert torch.allclose(out, ref, atol=1e-12), (out - ref).abs().max()
    assert torch.allclose(bf.ms_deform_attn(value, shapes, loc, aw), out, atol=0)   # list shapes too


def test_ms_deform_attn_gradcheck():
    g = torch.Generator().manual_seed(1)
    shapes = [(6, 4), (3, 2)]
    value = (torch.rand(1, 30, 2, 2, generator=g, dtype=torch.float64) * 0.01).requires_grad_()
    # locations whose pixel coordinates have fractional parts in [0.2, 0.8]: away from the bilinear kinks
    pix = torch.randint(0, 2, (1, 2, 2, 2, 2, 2), generator=g).double() + 0.2 + 0.6 * torch.rand(
        1, 2, 2, 2, 2, 2, generator=g, dtype=torch.float64)
    wh = torch.tensor([[4.0, 6.0], [2.0, 3.0]], dtype=torch.float64)[None, None, None, :, None, :]
    loc = ((pix + 0.5) / wh).requires_grad_()
    aw = torch.rand(1, 2, 2, 2, 2, generator=g, dtype=torch.float64)
    aw = (aw / aw.sum((-1, -2), keepdim=True)).requires_grad_()
    assert torch.autograd.gradcheck(lambda v, l, a: bf.ms_deform_attn(v, shapes, l, a), (value, loc, aw))


# ---------------------------------------------------------------------------------------------------
# Reference points, projection and camera hits (DESIGN.md O9, O10)


def test_reference_points_z_anchors_and_layout():
    H, W = 50, 50
    ref3 = bf.reference_points_3d(H, W, 4, 2, 'cpu', torch.float64)
    ref2 = bf.reference_points_2d(H, W, 2, 'cpu', torch.float64)
    assert ref3.shape == (2, 4, H * W, 3) and ref2.shape == (2, H * W, 1, 2)
    z = ref3[0, :, 0, 2] * 8 - 5
    assert torch.allclose(z, torch.tensor([-4.5, -2.5 + 1 / 3, 0.5 - 1 / 3, 2.5], dtype=torch.float64), atol=1e-12)
    z6 = bf.reference_points_3d(2, 2, 4, 1, 'cpu', torch.float64, Z=6.0)[0, :, 0, 2] * 6 - 4   # z in [-4, 2]
    assert torch.allclose(z6, torch.tensor([-3.5, -11 / 6, -1 / 6, 1.5], dtype=torch.float64), atol=1e-12)
    cell = 102.4 / 50
    for i, j in [(0, 0), (3, 41), (49, 7), (25, 24)]:
        q = i * W + j
        x, y = (ref3[1, 2, q, :2] * 102.4 - 51.2).tolist()
        assert x == pytest.approx(-51.2 + (j + 0.5) * cell) and y == pytest.approx(-51.2 + (i + 0.5) * cell)
        assert torch.equal(ref2[0, q, 0], ref3[0, 0, q, :2])


def test_rig_matrix_and_projection_fixture():
    full = rig_lidar2img(1.0)
    # static CAM_FRONT / CAM_BACK lidar2img rows at 1600×900, derived by hand from the calibration table
    assert np.allclose(full[0, 0], [1263.4307, 820.5382, 23.7570, -604.4696], atol=2e-3)
    assert np.allclose(full[3, 2], [-0.004620, -0.999961, -0.007514, -0.910892], atol=2e-6)
    # the point (0, 20, -0.94) at tiny (×0.5, padded 800×480): CAM_FRONT at (0.51327, 0.57971); not in FR / FL
    l2i = torch.tensor(rig_lidar2img(0.5))[None]
    p = torch.tensor([0.0, 20.0, -0.94], dtype=torch.float64)
    ref = ((p - torch.tensor(PC[:3])) / torch.tensor([102.4, 102.4, 8.0]))[None, None, None].double()  # (1, 1, 1, 3)
    uv, mask = bf.point_sampling(ref, PC, l2i, (480, 800))
    assert uv.shape == (6, 1, 1, 1, 2) and mask.shape == (6, 1, 1, 1)
    assert uv[0, 0, 0, 0].tolist() == pytest.approx([0.51327, 0.57971], abs=2e-5)
    assert mask[:, 0, 0, 0].tolist() == [True, False, False, False, False, False]
    # behind CAM_FRONT and outside the image: masked
    ref_b = ((torch.tensor([0.0, -20.0, -0.94], dtype=torch.float64) - torch.tensor(PC[:3])) /
             torch.tensor([102.4, 102.4, 8.0]))[None, None, None]
    _, mask_b = bf.point_sampling(ref_b, PC, l2i, (480, 800))
    assert not bool(mask_b[0].any()) and bool(mask_b[3].all())


def pillar_hits(azimuth_deg, dist, scale=0.2, img_shape=(192, 320)):
    """Set of cameras a pillar (4 Z anchors) at ego azimuth/distance hits, with the tiny preset's images."""
    a = math.radians(azimuth_deg)
    p_lidar = np.linalg.inv(LIDAR2EGO) @ np.array([dist * math.cos(a), dist * math.sin(a), 0.0, 1.0])
    x, y = p_lidar[:2]
    zs = torch.linspace(0.5, 7.5, 4, dtype=torch.float64) / 8
    ref = torch.stack([torch.full((4,), (x + 51.2) / 102.4, dtype=torch.float64),
                       torch.full((4,), (y + 51.2) / 102.4, dtype=torch.float64), zs], -1)
    ref = ref[None, :, None]                                                                   # (1, 4, 1, 3)
    _, mask = bf.point_sampling(ref, PC, torch.tensor(rig_lidar2img(scale))[None], img_shape)
    return {n for n in range(6) if bool(mask[n, 0, 0].any())}


def test_camera_hits_of_pillars():
    FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT = range(6)
    assert pillar_hits(0.0, 20.0) == {FRONT}                       # straight ahead
    assert pillar_hits(0.0, 45.0) == {FRONT}
    assert pillar_hits(28.5, 30.0) == {FRONT, FRONT_LEFT}           # inside the 23.9°..33.1° overlap
    assert pillar_hits(-27.6, 30.0) == {FRONT, FRONT_RIGHT}         # inside the -31.4°..-23.8° overlap
    assert pillar_hits(55.0, 30.0) == {FRONT_LEFT}
    assert pillar_hits(180.0, 20.0) == {BACK}                       # straight behind
    assert pillar_hits(-110.0, 30.0) == {BACK_RIGHT}


# ---------------------------------------------------------------------------------------------------
# Temporal alignment: shift, rotation, TSA halves, ego motion (DESIGN.md O7, O8, O12, A, B)


def can_bus_from_poses(t0, yaw0, t1, yaw1):
    cb = torch.zeros(1, 18, dtype=torch.float64)
    cb[0, 0:3] = torch.tensor(np.subtract(t1, t0))
    cb[0, 16] = yaw1 % (2 * math.pi)
    cb[0, 17] = math.degrees(yaw1 - yaw0)
    return cb


@pytest.mark.parametrize('yaw', [0.0, 0.7, -2.5])
def test_shift_sign(yaw):
    ell = 3.0
    fwd = (ell * math.cos(yaw), ell * math.sin(yaw), 0.0)
    left = (-ell * math.sin(yaw), ell * math.cos(yaw), 0.0)
    s_fwd = bf.bev_shift(can_bus_from_poses((0, 0, 0), yaw, fwd, yaw), PC)
    s_left = bf.bev_shift(can_bus_from_poses((0, 0, 0), yaw, left, yaw), PC)
    assert s_fwd[0].tolist() == pytest.approx([0.0, ell / (2.048 * 50)], abs=1e-12)
    assert s_left[0].tolist() == pytest.approx([-ell / 102.4, 0.0], abs=1e-12)


@pytest.mark.parametrize('angle, expect', [(90.0, (22, 25)), (-90.0, (27, 24)), (180.0, (24, 22)), (0.0, (25, 27))])
def test_rotation_pin(angle, expect):
    # one-hot cell just right of the centre: (i, j) = (25, 27) is metric (x, y) = (+2.5, +0.5) cells
    m = torch.zeros(1, 50 * 50, 1, dtype=torch.float64)
    m[0, 25 * 50 + 27] = 1.0
    out = bf.rotate_bev(m, bf.rotation_theta(torch.tensor([angle], dtype=torch.float64), PC), 50, 50).view(50, 50)
    assert out.sum().item() == 1.0 and out[expect].item() == 1.0


def identity_tsa(C=4, nH=2, P=2):
    tsa = bf.TemporalSelfAttention(C, nH, 1, P, dropout=0.0).double().eval()
    with torch.no_grad():
        for lin in (tsa.sampling_offsets, tsa.attention_weights):
            lin.weight.zero_()
            lin.bias.zero_()
        for lin in (tsa.value_proj, tsa.output_proj):
            lin.weight.copy_(torch.eye(C))
            lin.bias.zero_()
    return tsa


def test_tsa_halves_sample_shifted_previous_and_unshifted_current():
    g = torch.Generator().manual_seed(2)
    H = W = 8
    C, B, Q = 4, 2, H * W
    tsa = identity_tsa(C)
    prev_bev = torch.randn(B, Q, C, generator=g, dtype=torch.float64)
    cur_in = torch.randn(B, Q, C, generator=g, dtype=torch.float64)      # encoder input query (fixed half)
    query = torch.randn(B, Q, C, generator=g, dtype=torch.float64)       # running layer query
    shift = torch.tensor([[0.05, -0.11], [-0.2, 0.07]], dtype=torch.float64)
    exists = torch.tensor([True, False])
    ref = bf.reference_points_2d(H, W, B, 'cpu', torch.float64)
    hyb = bf.hybrid_reference(ref, shift, exists)
    out = tsa(query, torch.randn(B, Q, C, dtype=torch.float64), torch.stack([prev_bev, cur_in], 1), exists, hyb,
              [(H, W)])
    for b in range(B):
        for q in (0, 9, 27, 63):
            x, y = ref[b, q, 0].tolist()
            for c in range(C):
                if exists[b]:   # queue 0: previous BEV at ref + shift; queue 1: the encoder input at ref
                    pv = bilinear_ref(prev_bev[b, :, c].view(H, W), x + shift[b, 0].item(), y + shift[b, 1].item())
                    cv = cur_in[b, q, c].item()
                else:           # no history: both entries are the running query, at ref (no shift)
                    pv = cv = query[b, q, c].item()
                assert out[b, q, c].item() == pytest.approx(query[b, q, c].item() + 0.5 * (pv + cv), abs=1e-12)


# nearest-neighbour rotation (official) moves content by up to half a cell (1.02 m; 0.32 m seen on the cases
# below), bilinear only by the bump's curvature between cells (≤ 0.02 m seen): each one's tolerance (m)
ALIGN_TOL = {'nearest': 0.6, 'bilinear': 0.05}


@pytest.mark.parametrize('interp', ['nearest', 'bilinear'])
@pytest.mark.parametrize('dyaw_deg, d_ego, yaw0', [(25.0, (4.0, 1.5), 0.7), (-25.0, (-3.0, -2.0), -2.5),
                                                   (0.0, (6.0, -3.0), 1.2), (40.0, (0.0, 0.0), 0.3),
                                                   (7.0, (3.5, 0.2), 2.0)])
def test_ego_alignment_lands_world_point(dyaw_deg, d_ego, yaw0, interp):
    """A static object (a bump at a world point) in the previous BEV, rotated + shifted as the encoder does and
    read by TSA's queue 0 (zero offsets), peaks where that point lies in the current lidar frame, within
    ALIGN_TOL[interp] (DESIGN.md H: prev_bev_interp)."""
    H = W = 50
    yaw1 = yaw0 + math.radians(dyaw_deg)
    t0 = np.array([100.0, 50.0, 0.0])
    t1 = t0 + np.array([d_ego[0] * math.cos(yaw0) - d_ego[1] * math.sin(yaw0),
                        d_ego[0] * math.sin(yaw0) + d_ego[1] * math.cos(yaw0), 0.0])
    l2e = transform_matrix((0, 0, 0), yaw_to_quat(-math.pi / 2))  # lidar x right, y forward; no lever arm
    l2g0 = transform_matrix(t0, yaw_to_quat(yaw0)) @ l2e
    l2g1 = transform_matrix(t1, yaw_to_quat(yaw1)) @ l2e
    p_cur = np.array([6.0, 14.0, 0.0, 1.0])
    p_prev = np.linalg.inv(l2g0) @ l2g1 @ p_cur
    cb = can_bus_from_poses(t0, yaw0, t1, yaw1)

    ref = bf.reference_points_2d(H, W, 1, 'cpu', torch.float64)
    xy = ref[0, :, 0] * 102.4 - 51.2                                                          # (Q, 2) metres
    bump = lambda p: torch.exp(-((xy - torch.tensor(p[:2])) ** 2).sum(-1) / (2 * 3.0 ** 2))  # (Q,) on the grid
    prev_bev = bump(p_prev)[None, :, None].repeat(1, 1, 4)
    rot = bf.rotate_bev(prev_bev, bf.rotation_theta(cb[:, 17], PC), H, W, mode=interp)
    hyb = bf.hybrid_reference(ref, bf.bev_shift(cb, PC), torch.tensor([True]))
    zeros = torch.zeros(1, H * W, 4, dtype=torch.float64)
    with torch.no_grad():
        field = identity_tsa()(zeros, zeros, torch.stack([rot, zeros], 1), torch.tensor([True]), hyb, [(H, W)])[0, :, 0]

    def peak(f):  # centroid of the top half: biased toward cell centres, so compared with the same read of
        near = f > 0.5 * f.max()  # the bump drawn right at its current position
        return (xy[near] * f[near, None]).sum(0) / f[near].sum()
    err = (peak(field) - peak(bump(p_cur))).abs().max().item()
    assert err <= ALIGN_TOL[interp], (interp, err, peak(field), p_cur[:2], p_prev[:2])
    assert not np.allclose(p_prev[:2], p_cur[:2], atol=1.0)      # the motion is not trivial


# ---------------------------------------------------------------------------------------------------
# Spatial cross-attention: rebatching (DESIGN.md O13)


def test_sca_rebatch_equals_per_sample_loop():
    g = torch.Generator().manual_seed(3)
    torch.manual_seed(3)
    B, N, Q, C, D = 2, 3, 40, 8, 4
    shapes = [(4, 5), (2, 3)]
    sca = bf.SpatialCrossAttention(C, 2, 2, 8, D, dropout=0.0).double().eval()
    with torch.no_grad():  # non-trivial offsets and weights
        for lin in (sca.deformable_attention.sampling_offsets, sca.deformable_attention.attention_weights):
            lin.weight.normal_(0, 0.3)
    query = torch.randn(B, Q, C, generator=g, dtype=torch.float64)
    value = torch.randn(B * N, 26, C, generator=g, dtype=torch.float64)
    ref_cam = torch.rand(N, B, Q, D, 2, generator=g, dtype=torch.float64)
    bev_mask = torch.rand(N, B, Q, D, generator=g) < 0.25        # differs per sample
    bev_mask[:, :, :5] = False                                    # some queries hit no camera
    out = sca(query, value, ref_cam, bev_mask, shapes)
    # explicit loop over samples and cameras with each sample's own hit indices
    slots = torch.zeros(B, Q, C, dtype=torch.float64)
    count = torch.zeros(B, Q, dtype=torch.float64)
    for b in range(B):
        for n in range(N):
            idx = torch.nonzero(bev_mask[n, b].any(-1)).flatten()
            if len(idx):
                o = sca.deformable_attention(query[b, idx][None], value[b * N + n][None], ref_cam[n, b, idx][None],
                                             shapes)[0]
                slots[b, idx] += o
                count[b, idx] += 1
    ref = sca.output_proj(slots / count.clamp(min=1)[..., None]) + query
    assert torch.allclose(out, ref, atol=1e-12)
    assert torch.allclose(out[:, :5], sca.output_proj(torch.zeros(1, C, dtype=torch.float64)) + query[:, :5])


# ---------------------------------------------------------------------------------------------------
# The whole model: batch 2 = two batch-1 runs, history, video inference (DESIGN.md C, O23)


def yawed(l2i, cam, deg):
    """Yaw camera `cam` of a (N, 4, 4) lidar2img by deg about the lidar z axis."""
    l2i = l2i.clone()
    a = math.radians(deg)
    Rz = torch.eye(4, dtype=l2i.dtype)
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
    l2i[cam] = l2i[cam] @ Rz
    return l2i


@pytest.fixture(scope='module')
def small_model():
    torch.manual_seed(0)
    cfg = small_cfg()
    return bf.BEVFormer(cfg).double().eval()


def batch_inputs(cfg, seed=4):
    g = torch.Generator().manual_seed(seed)
    B, N, (Hi, Wi) = 2, 6, cfg.img_size
    img = torch.randn(B, N, 3, Hi, Wi, generator=g, dtype=torch.float64)
    rig = torch.tensor(rig_lidar2img(Wi / 1600))
    l2i = torch.stack([rig, yawed(rig, 1, 20.0)])
    cb = torch.zeros(B, 18, dtype=torch.float64)
    cb[0, :3] = torch.tensor([1.5, 0.4, 0.0])
    cb[0, 16], cb[0, 17], cb[0, 13] = 0.4, 3.0, 3.1
    cb[1, 16], cb[1, 13] = 5.9, 0.0
    prev = torch.randn(B, cfg.bev_h * cfg.bev_w, cfg.embed_dims, generator=g, dtype=torch.float64)
    return img, l2i, cb, prev


def test_batch2_equals_two_batch1_runs(small_model):
    m, cfg = small_model, small_model.cfg
    img, l2i, cb, prev = batch_inputs(cfg)
    # SCA hit sets differ between the samples (one camera yawed)
    ref3 = bf.reference_points_3d(20, 20, 4, 2, 'cpu', torch.float64)
    _, mask = bf.point_sampling(ref3, PC, l2i, cfg.img_size)
    assert not torch.equal(mask[1, 0], mask[1, 1])
    with torch.no_grad():
        both = m(img, l2i, cb, prev, torch.tensor([True, False]))
        one0 = m(img[:1], l2i[:1], cb[:1], prev[:1], torch.tensor([True]))
        one1 = m(img[1:], l2i[1:], cb[1:])                      # no history at all
        dets = m.get_bboxes(both['cls_logits'], both['box_code'])
        dets0 = m.get_bboxes(one0['cls_logits'], one0['box_code'])
    for key, ax in (('bev', 0), ('cls_logits', 1), ('box_code', 1)):
        for b, one in enumerate((one0, one1)):
            got = both[key].select(ax, b)
            want = one[key].select(ax, 0)
            assert torch.allclose(got, want, atol=1e-10, rtol=0), (key, b, (got - want).abs().max())
    assert torch.allclose(dets[0]['boxes'], dets0[0]['boxes'], atol=1e-10)
    assert torch.equal(dets[0]['labels'], dets0[0]['labels'])
    # the history matters for sample 0 (the test would notice a dropped previous BEV)
    with torch.no_grad():
        fresh0 = m(img[:1], l2i[:1], cb[:1])
    assert not torch.allclose(fresh0['bev'], one0['bev'], atol=1e-6)


def test_history_bev_per_sample_reset_and_mode(small_model):
    m, cfg = small_model, small_model.cfg
    g = torch.Generator().manual_seed(5)
    B, Tp, N, (Hi, Wi) = 2, 2, 6, cfg.img_size
    imgs = torch.randn(B, Tp, N, 3, Hi, Wi, generator=g, dtype=torch.float64)
    rig = torch.tensor(rig_lidar2img(Wi / 1600))
    l2is = rig[None, None].repeat(B, Tp, 1, 1, 1)
    cbs = torch.zeros(B, Tp, 18, dtype=torch.float64)
    cbs[:, 1, 0], cbs[:, 1, 17], cbs[:, :, 16] = 2.0, 5.0, 0.1
    exists = torch.tensor([[False, True], [False, False]])
    m.train()
    try:
        hist = m.history_bev(imgs, l2is, cbs, exists)
        assert m.training and m.decoder.layers[0].ffn.layers[2].training
    finally:
        m.eval()
    assert not hist.requires_grad
    with torch.no_grad():
        b0 = m.encode(imgs[:1, 1], l2is[:1, 1], cbs[:1, 1], m.encode(imgs[:1, 0], l2is[:1, 0], cbs[:1, 0]),
                      torch.tensor([True]))
        b1 = m.encode(imgs[1:, 1], l2is[1:, 1], cbs[1:, 1])   # reset: frame 1 starts afresh
    assert torch.allclose(hist[0], b0[0], atol=1e-10) and torch.allclose(hist[1], b1[0], atol=1e-10)
    assert m.history_bev(imgs[:, :0], l2is[:, :0], cbs[:, :0], exists[:, :0]) is None


def moved(cb, step, turn=3.0):
    """can_bus (B, 18) absolute, the ego `step` m further along x and `turn` degrees more to the left."""
    out = cb.clone()
    out[:, 0] += step
    out[:, 17] += turn
    return out


def test_video_inference_carries_and_resets(small_model):
    """Absolute can_bus in: each call gets its deltas against the held call (bevformer.can_bus_deltas), the
    previous BEV within a scene, neither across a scene change."""
    m, cfg = small_model, small_model.cfg
    img, l2i, cb, _ = batch_inputs(cfg, seed=6)
    img, l2i, cb = img[:1], l2i[:1], cb[:1]
    yes, no = torch.tensor([True]), torch.tensor([False])
    video = evaluate.VideoInference(m)
    _, bev_a = video(img, l2i, cb, ['scene-1'])
    res_b, bev_b = video(img * 0.5, l2i, moved(cb, 2.0), ['scene-1'])
    with torch.no_grad():
        first = m(img, l2i, bf.can_bus_deltas(cb, cb, no))
        second = m(img * 0.5, l2i, bf.can_bus_deltas(moved(cb, 2.0), cb, yes), first['bev'], yes)
    assert bf.can_bus_deltas(moved(cb, 2.0), cb, yes)[0, [0, 17]].tolist() == pytest.approx([2.0, 3.0])
    assert torch.allclose(bev_a, first['bev'], atol=1e-12) and torch.allclose(bev_b, second['bev'], atol=1e-12)
    assert torch.allclose(res_b[0]['scores'], m.get_bboxes(second['cls_logits'], second['box_code'])[0]['scores'])
    _, bev_c = video(img * 0.5, l2i, cb, ['scene-2'])            # scene change: no history, can_bus deltas zeroed
    with torch.no_grad():
        assert torch.allclose(bev_c, m(img * 0.5, l2i, bf.can_bus_deltas(cb, cb, no))['bev'], atol=1e-12)


def test_video_inference_over_a_gap_reads_the_bev_k_calls_back(small_model):
    m, cfg = small_model, small_model.cfg
    img, l2i, cb, _ = batch_inputs(cfg, seed=7)
    img, l2i, cb = img[:1], l2i[:1], cb[:1]
    yes, no = torch.tensor([True]), torch.tensor([False])
    cbs = [moved(cb, 1.5 * k, 3.0 * k) for k in range(4)]
    z = [bf.can_bus_deltas(c, c, no) for c in cbs]
    m.cfg = replace(cfg, history_gap=2)
    try:
        video = evaluate.VideoInference(m)
        frames = [img * s for s in (1.0, 0.5, -0.7, 0.3)]
        bevs = [video(f, l2i, c, ['scene-1'])[1] for f, c in zip(frames[:3], cbs)]
        _, bev_d = video(frames[3], l2i, cbs[3], ['scene-2'])
    finally:
        m.cfg = cfg
    with torch.no_grad():
        first, second = m(frames[0], l2i, z[0])['bev'], m(frames[1], l2i, z[1])['bev']  # nothing 2 calls back
        d = bf.can_bus_deltas(cbs[2], cbs[0], yes)                         # against call 1, 3 m and 6° back
        third = m(frames[2], l2i, d, first, yes)['bev']                    # the BEV of call 1, not call 2
        fourth = m(frames[3], l2i, z[3])['bev']                            # the call 2 back is of another scene
    assert d[0, [0, 17]].tolist() == pytest.approx([3.0, 6.0])
    assert torch.allclose(bevs[0], first, atol=1e-12) and torch.allclose(bevs[1], second, atol=1e-12)
    assert torch.allclose(bevs[2], third, atol=1e-12) and torch.allclose(bev_d, fourth, atol=1e-12)
    with torch.no_grad():
        assert not torch.allclose(third, m(frames[2], l2i, d, second, yes)['bev'], atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# Decoder: GT-flow hooks (leak-free extra queries)


def block_mask(Nq, valid):
    B, G = valid.shape
    T = Nq + G
    allowed = torch.zeros(B, T, T, dtype=torch.bool)
    allowed[:, :Nq, :Nq] = True
    pad_self = torch.eye(G, dtype=torch.bool) & ~valid[:, :, None]        # a padded row attends only itself
    allowed[:, Nq:, Nq:] = (valid[:, :, None] & valid[:, None, :]) | pad_self
    return ~allowed


def joint_decode(m, bev, extra, mask):
    """One decoder pass over [learned ‖ extra] queries under `mask` (B, Nq + G, Nq + G)."""
    learned = m.learned_queries(bev.shape[0])
    extra = (extra['query'], extra['query_pos'], extra['reference_points'])
    return m.decode_queries(bev, *[torch.cat(pair, 1) for pair in zip(learned, extra)], self_attn_mask=mask)


@pytest.mark.parametrize('dtype, tol', [(torch.float64, 1e-12), (torch.float32, 1e-6)])
def test_decoder_extra_queries_are_leak_free(dtype, tol):
    torch.manual_seed(7)
    m = bf.BEVFormer(small_cfg()).to(dtype).eval()
    C, Nq, B, G = 32, 30, 2, 3
    g = torch.Generator().manual_seed(7)
    bev = torch.randn(B, 400, C, generator=g).to(dtype)
    extra = dict(query=torch.randn(B, G, C, generator=g).to(dtype),
                 query_pos=torch.randn(B, G, C, generator=g).to(dtype),
                 reference_points=torch.rand(B, G, 3, generator=g).to(dtype))
    valid = torch.tensor([[True, True, False], [False, False, False]])

    # GEMMs over Nq + G rows round differently from Nq rows (last bits): box centres are compared in fractions of
    # the BEV range (the decoder's reference units), everything else as it is
    unit = torch.tensor([102.4, 102.4, 1, 1, 8.0, 1, 1, 1, 1, 1], dtype=dtype)

    def close(got, want, k):
        return bool(((got - want) / (unit if k == 'box_code' else 1)).abs().max() <= tol)
    with torch.no_grad():
        plain = m.decode(bev)
        masked = joint_decode(m, bev, extra, block_mask(Nq, valid))          # the reference: one masked pass
        unmasked = joint_decode(m, bev, extra, None)
        alone = m.decode_queries(bev, **extra, self_attn_mask=block_mask(Nq, valid)[:, Nq:, Nq:])  # own pass
    assert masked['cls_logits'].shape == (2, B, Nq + G, 10) and masked['box_code'].shape == (2, B, Nq + G, 10)
    assert alone['cls_logits'].shape == (2, B, G, 10) and plain['cls_logits'].shape == (2, B, Nq, 10)
    for k in ('cls_logits', 'box_code'):
        assert torch.isfinite(masked[k]).all()                   # padded rows attend only themselves: no NaN
        assert close(masked[k][:, :, :Nq], plain[k], k)           # learned rows: as if there were no extra queries
        assert close(alone[k], masked[k][:, :, Nq:], k)           # the extra queries' own pass = the joint pass
        assert not torch.allclose(unmasked[k][:, :, :Nq], plain[k], atol=1e-4)   # without the mask they would leak
    # one-way mask (extra rows may read learned keys): learned rows equal up to rounding, extra rows change
    one_way = block_mask(Nq, valid)
    one_way[:, Nq:, :Nq] = False
    with torch.no_grad():
        joint = joint_decode(m, bev, extra, one_way)
    assert torch.allclose(joint['box_code'][:, :, :Nq], plain['box_code'], atol=1e-4 if dtype == torch.float32 else 1e-9)
    assert not torch.allclose(joint['box_code'][:, 0, Nq:Nq + 2], masked['box_code'][:, 0, Nq:Nq + 2], atol=1e-4)
    # an extra query's outputs do not depend on the other sample's extra queries, nor on padded slots
    extra2 = {k: v.clone() for k, v in extra.items()}
    extra2['query'][1] += 1.0
    extra2['query'][0, 2] += 1.0
    with torch.no_grad():
        masked2 = joint_decode(m, bev, extra2, block_mask(Nq, valid))
        alone2 = m.decode_queries(bev, **extra2, self_attn_mask=block_mask(Nq, valid)[:, Nq:, Nq:])
    assert torch.equal(masked2['box_code'][:, 0, :Nq + 2], masked['box_code'][:, 0, :Nq + 2])
    assert torch.equal(alone2['box_code'][:, 0, :2], alone['box_code'][:, 0, :2])


def test_extra_queries_receive_gradients():
    torch.manual_seed(8)
    m = bf.BEVFormer(small_cfg()).train()
    bev = torch.randn(1, 400, 32)
    extra = dict(query=torch.randn(1, 2, 32, requires_grad=True), query_pos=torch.randn(1, 2, 32),
                 reference_points=torch.full((1, 2, 3), 0.5))
    out = m.decode_queries(bev, **extra, self_attn_mask=block_mask(30, torch.tensor([[True, True]]))[:, 30:, 30:])
    out['box_code'].sum().backward()
    assert extra['query'].grad is not None and extra['query'].grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------------
# Head, box code and decoding (DESIGN.md O16, O19)


def test_box_code_round_trip_and_head_centres(small_model):
    g = torch.Generator().manual_seed(9)
    boxes = torch.cat([torch.rand(50, 3, generator=g) * 80 - 40, torch.rand(50, 3, generator=g) * 5 + 0.3,
                       torch.rand(50, 1, generator=g) * 2 * math.pi - math.pi, torch.randn(50, 2, generator=g)], 1)
    boxes = boxes.double()
    back = bf.decode_boxes(bf.encode_boxes(boxes))
    assert torch.allclose(back, boxes, atol=1e-9)
    # head: centres inside pc_range (sigmoid), the other dims raw
    with torch.no_grad():
        out = small_model.decode(torch.randn(1, 400, 32, dtype=torch.float64))
    c = out['box_code']
    assert (c[..., 0].abs() < 51.2).all() and (c[..., 1].abs() < 51.2).all()
    assert ((c[..., 4] > -5) & (c[..., 4] < 3)).all()


def test_elongated_rotated_box_footprint_on_bev_map(small_model):
    """Devkit convention on the BEV layout: l along (cos yaw, sin yaw), rows <-> y, columns <-> x (a 50×50 grid)."""
    cfg = bf.get_config('tiny', bev_h=50, bev_w=50)
    model_like = bf.BEVFormer.bev_map.__get__(type('M', (), {'cfg': cfg})())
    box = torch.tensor([[10.0, -4.0, 0.0, 4.0, 30.0, 1.5, math.radians(30.0), 0.0, 0.0]], dtype=torch.float64)
    box = bf.decode_boxes(bf.encode_boxes(box))[0]
    ref = bf.reference_points_2d(50, 50, 1, 'cpu', torch.float64)[0, :, 0] * 102.4 - 51.2   # (Q, 2) cell centres
    d = ref - box[:2]
    e_l = torch.stack([box[6].cos(), box[6].sin()])
    e_w = torch.stack([-box[6].sin(), box[6].cos()])
    inside = ((d @ e_l).abs() <= box[4] / 2) & ((d @ e_w).abs() <= box[3] / 2)
    bev = torch.zeros(1, 2500, cfg.embed_dims, dtype=torch.float64)
    bev[0, inside] = 1.0
    occ = model_like(bev)[0, 0]                                   # (H, W)
    rows, cols = torch.nonzero(occ, as_tuple=True)
    x = -51.2 + (cols.double() + 0.5) * 2.048
    y = -51.2 + (rows.double() + 0.5) * 2.048
    pts = torch.stack([x, y], 1) - torch.stack([x, y], 1).mean(0)
    evals, evecs = torch.linalg.eigh(pts.T @ pts)
    major = evecs[:, -1]
    angle = math.degrees(math.atan2(major[1].item(), major[0].item())) % 180
    assert abs(angle - 30.0) < 3.0
    assert 25 <= len(rows) <= 32                                  # ≈ 30 m × 4 m / 2.048² = 28.6 cells
    assert abs(x.mean().item() - 10.0) < 1.0 and abs(y.mean().item() + 4.0) < 1.0


def test_get_bboxes_topk_and_inclusive_range():
    cfg = small_cfg(max_num=7)
    m = bf.BEVFormer(cfg).eval()
    g = torch.Generator().manual_seed(10)
    cls = torch.randn(2, 30 + 4, 10, generator=g)
    code = torch.zeros(2, 34, 10)
    code[..., 2:4] = 0.5
    code[..., 7] = 1.0
    code[0, :, 0] = torch.linspace(0, 70, 34)                    # some centres beyond the range
    code[1, :, 0] = 61.2
    code[1, :, 4] = -10.0                                         # exactly on the bounds: kept
    cls[:, 30:] = 50.0                                            # extra queries are never decoded
    dets = m.get_bboxes(cls[None], code[None])
    for b in range(2):
        s = cls[b, :30].sigmoid().flatten()
        order = sorted(range(300), key=lambda k: -s[k].item())[:7]
        kept = [k for k in order if bool(code[b, k // 10, 0] <= torch.tensor(61.2))]    # float32 bound
        assert dets[b]['labels'].tolist() == [k % 10 for k in kept]
        assert torch.allclose(dets[b]['scores'], s[kept])
        assert torch.allclose(dets[b]['boxes'], bf.decode_boxes(code[b, [k // 10 for k in kept]]))
    assert len(dets[1]['boxes']) == 7
    with pytest.raises(ValueError, match='cls_logits'):
        m.get_bboxes(cls[:, :10], code[:, :10])


# ---------------------------------------------------------------------------------------------------
# Presets, parameter count, initialization, configuration, command line


def test_presets_forward_shapes():
    """Every preset's architecture on random inputs, B = 1, under no_grad. The ResNet presets run on reduced
    images (64×96 and 128×160 instead of 480×800 and 928×1600) and base on a 50×50 BEV instead of 200×200
    (its 40,000 queries × 6 layers take ~50 s on 2 cores); `python bevformer.py --preset NAME` runs the real
    shapes. The full base model is built for its parameter count."""
    torch.manual_seed(0)
    assert sum(p.numel() for p in bf.BEVFormer(bf.get_config('bevformer-base')).parameters()) == 67_230_203
    for name, img_size, feat_shapes, kw in [
            ('tiny', None, [(12, 30)], {}), ('bevformer-tiny', (64, 96), [(2, 3)], {}),
            ('bevformer-base', (128, 160), [(16, 20), (8, 10), (4, 5), (2, 3)], dict(bev_h=50, bev_w=50))]:
        torch.manual_seed(0)
        cfg = bf.get_config(name, **kw)
        m = bf.BEVFormer(cfg).eval()
        img, l2i, cb = bf.random_inputs(cfg, 1, img_size)
        Q, C = cfg.bev_h * cfg.bev_w, cfg.embed_dims
        with torch.no_grad():
            feats = m.extract_feats(img)
            out = m(img, l2i, cb, torch.randn(1, Q, C), torch.tensor([True]))
        assert [tuple(f.shape) for f in feats] == [(1, 6, C) + s for s in feat_shapes], name
        assert out['bev'].shape == (1, Q, C) and m.bev_map(out['bev']).shape == (1, C, cfg.bev_h, cfg.bev_w)
        L, Nq = cfg.num_decoder_layers, cfg.num_query
        assert out['cls_logits'].shape == (L, 1, Nq, 10) and out['box_code'].shape == (L, 1, Nq, 10), name
        assert torch.isfinite(out['box_code']).all() and torch.isfinite(out['cls_logits']).all()
        dets = m.get_bboxes(out['cls_logits'], out['box_code'])
        assert dets[0]['boxes'].shape[1] == 9 and len(dets[0]['boxes']) <= cfg.max_num


def test_bevformer_tiny_parameter_count_and_init():
    torch.manual_seed(0)
    m = bf.BEVFormer(bf.get_config('bevformer-tiny'))
    total = sum(p.numel() for p in m.parameters())
    assert total == 33_521_147                                           # DESIGN.md O24
    assert sum(p.numel() for p in m.img_backbone.parameters()) == 23_508_032
    assert sum(p.numel() for p in m.img_neck.parameters()) == 1_114_624
    assert sum(p.numel() for p in m.parameters() if p.requires_grad) == 33_521_147 - 222_400 - 53_120
    m.train()
    assert not m.img_backbone.bn1.training and not m.img_backbone.layer4[0].bn1.training
    assert not m.img_backbone.layer1.training and m.img_backbone.layer2.training
    assert sum(p.numel() for p in m.parameters()) == total
    # DESIGN.md O21
    for branch in m.cls_branches:
        assert torch.allclose(branch[-1].bias, torch.full((10,), -math.log(99.0)))
    tsa = m.encoder.layers[0].tsa
    bias = tsa.sampling_offsets.bias.view(8, 2, 1, 4, 2)                 # (nH, queue, L, P, 2)
    assert torch.allclose(bias[2, 1, 0, 3], torch.tensor([0.0, 4.0]), atol=1e-6)       # head 2: 90°, point 3: ×4
    assert torch.allclose(bias[1, 0, 0, 0], torch.tensor([1.0, 1.0]), atol=1e-6)       # head 1: 45°, unit square
    assert not tsa.sampling_offsets.weight.any() and not tsa.attention_weights.weight.any()
    assert not tsa.attention_weights.bias.any() and not tsa.value_proj.bias.any()
    sca = m.encoder.layers[0].sca.deformable_attention.sampling_offsets.bias.view(8, 1, 8, 2)
    assert torch.allclose(sca[0, 0, :, 0], torch.arange(1.0, 9.0))       # point i: ×(i + 1)
    assert 0.9 < m.level_embeds.std().item() < 1.1 and m.positional_encoding.row_embed.weight.min() >= 0


def test_config_errors_and_overrides():
    with pytest.raises(ValueError, match='nope'):
        bf.get_config('nope')
    with pytest.raises(ValueError, match='bogus'):
        bf.get_config('tiny', bogus=1)
    with pytest.raises(TypeError, match='embed_dims'):
        bf.get_config('tiny', embed_dims='64')
    with pytest.raises(ValueError, match='sca_points'):
        bf.get_config('tiny', sca_points=6)
    cfg = bf.get_config('tiny', dropout=0, img_size=[96, 160])
    assert cfg.dropout == 0 and cfg.img_size == (96, 160) and bf.PRESETS['tiny'].img_size == (192, 480)
    m = bf.BEVFormer(small_cfg())
    with pytest.raises(ValueError, match='img'):
        m.extract_feats(torch.zeros(1, 6, 3, 60, 96))
    img, l2i, cb = bf.random_inputs(m.cfg)
    with pytest.raises(ValueError, match='lidar2img'):
        m.encode(img, l2i[:, :5], cb)
    with pytest.raises(TypeError, match='prev_exists'):
        m.encode(img, l2i, cb, torch.zeros(1, 400, 32), torch.tensor([1]))
    with pytest.raises(ValueError, match='self_attn_mask'):
        m.decode_queries(torch.zeros(1, 400, 32), torch.zeros(1, 2, 32), torch.zeros(1, 2, 32), torch.zeros(1, 2, 3),
                         torch.zeros(1, 5, 5, dtype=torch.bool))


def test_command_line():
    ok = subprocess.run([sys.executable, 'bevformer.py', '--preset', 'tiny', '--num_query=50'],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    lines = ok.stdout.strip().splitlines()
    assert lines[-1].startswith('total parameters: ') and int(lines[-1].split(': ')[1]) > 0
    assert any('bev (1, 1024, 64)' in ln for ln in lines) and any('(3, 1, 50, 10)' in ln for ln in lines)
    bad = subprocess.run([sys.executable, 'bevformer.py', '--preset', 'nope'], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and 'nope' in bad.stderr


