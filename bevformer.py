"""BEVFormer in one file: multi-camera images -> BEV features -> 3D boxes, in plain PyTorch.

CLIP-BEVFormer's baseline detector, Eq. (1): z_bev = BEVEnc(X_views), q'_dec = Dec(z_bev, q_dec),
q_pred = Match(Head(q'_dec), y). This file is BEVEnc, Dec and Head (Match and L_perc are matcher.py).
It follows fundamentalvision/BEVFormer (BF; P/ = projects/mmdet3d_plugin/) number by number: DESIGN.md lists
the official behaviours reproduced (O1-O24) and the project's decisions (A-I), cited where they act, e.g.
"(DESIGN.md O12)". No compiled ops, no mm* packages: the deformable attention is the grid_sample form of
mmcv's multi_scale_deformable_attn_pytorch, on CPU and GPU. Read top to bottom, each piece defined before its
use. The official checkpoint and the behaviours its weights were trained with are official.py's.

Shape legend
  B   batch size                        N   cameras (6: FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT)
  C   embedding width                   nH  attention heads, Ch = C / nH
  H, W  BEV rows (<-> lidar y), BEV columns (<-> lidar x); Q = H·W BEV queries, q = i·W + j
  D   Z anchors per pillar              h, w  image feature map of one level; S = Σ h·w over L levels
  L   feature levels                    P   sampling points per head and level
  Nq  learned object queries            Nt  queries of one decoder pass (Nq, or Nq + G GT queries)
  Ld  decoder layers                    K   classes;  T' history frames of a training queue;  M = B·N
Boxes (..., 9) = (cx, cy, cz, w, l, h, yaw, vx, vy) in the LIDAR_TOP frame (devkit convention, DESIGN.md:
Conventions); box code (..., 10) = (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy), centres in m.
The BEV map is (B, C, H, W), cell (i, j) centred at (x_min + (j + .5)·Δx, y_min + (i + .5)·Δy). Images enter
normalized, zero-padded at the bottom/right to img_size = (H_pad, W_pad), a multiple of the backbone stride
(projected pixels are normalized by that padded size: DESIGN.md O10, I).
"""
import collections
import math
import sys
from dataclasses import dataclass, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from utils import PC_RANGE, Parser, config_value, literal


#### Config, presets and the input check (DESIGN.md O1, G, H) ####

CODE_WEIGHTS = (1.0,) * 8 + (0.2, 0.2)  # BF code_weights: the L1 weight of each box code entry, velocity 0.2


@dataclass
class BEVFormerConfig:
    """Every size of the model. Defaults = BEVFormer-tiny (BF projects/configs/bevformer/bevformer_tiny.py)."""
    # BEV grid and classes
    num_classes: int = 10
    pc_range: tuple = PC_RANGE
    bev_h: int = 50
    bev_w: int = 50
    num_z_anchors: int = 4               # D: pillar heights for SCA (num_points_in_pillar)
    # widths
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    dropout: float = 0.1
    # encoder: TSA -> LN -> SCA -> LN -> FFN -> LN
    num_encoder_layers: int = 3
    tsa_points: int = 4
    sca_points: int = 8                  # a multiple of num_z_anchors: point p uses anchor p mod D
    # decoder: MHA -> LN -> deformable cross-attn over the BEV -> LN -> FFN -> LN
    num_decoder_layers: int = 6
    num_query: int = 900
    dec_points: int = 4
    # images
    num_cams: int = 6
    img_size: tuple = (480, 800)         # (H_pad, W_pad) of random inputs and benchmarks
    backbone: str = 'resnet50'           # 'tiny_cnn' | 'resnet50' | 'resnet101' (no DCN)
    out_indices: tuple = (3,)            # ResNet stages fed to the FPN: 0..3 = C2..C5
    num_fpn_levels: int = 1              # L; outputs beyond len(out_indices) come from stride-2 convs
    frozen_stages: int = 1               # stem + layer1 frozen (ResNet only)
    frozen_bn: bool = True               # BN affine requires_grad=False and BN always in eval (norm_eval)
    tiny_cnn_channels: tuple = (16, 32, 64, 128)  # one conv stage per entry (backbone='tiny_cnn'): stride 2, 3×3,
    tiny_cnn_stem: int = 2                        # but the first's: a stem×stem conv of stride stem (4: patchify)
    # temporal
    queue_length: int = 3                # frames per training sample: queue_length - 1 history frames
    history_gap: int = 1                 # keyframes from a frame back to its history frame (BF: 1 = 0.5 s; DESIGN.md H)
    prev_bev_interp: str = 'nearest'     # resampling of the rotated previous BEV: 'nearest' (BF) | 'bilinear' (DESIGN.md A)
    max_num: int = 300                   # boxes kept by the NMS-free decoding (BF NMSFreeCoder)
    # the box loss's weights per code entry (matcher.py), not a parameter (the official head keeps a frozen copy)
    code_weights: tuple = CODE_WEIGHTS

    def __post_init__(self):
        def need(ok, name, what):
            if not ok:
                raise ValueError(f'BEVFormerConfig.{name} {what}, got {getattr(self, name)!r}')
        for name in ('pc_range', 'img_size', 'out_indices', 'tiny_cnn_channels', 'code_weights'):
            setattr(self, name, tuple(getattr(self, name)))
        need(len(self.pc_range) == 6 and all(self.pc_range[i + 3] > self.pc_range[i] for i in range(3)), 'pc_range',
             'must be (x0, y0, z0, x1, y1, z1) with x1 > x0, y1 > y0, z1 > z0')
        need(len(self.code_weights) == 10, 'code_weights', 'must have 10 entries')
        need(len(self.img_size) == 2 and min(self.img_size) > 0, 'img_size', 'must be (H_pad, W_pad)')
        need(self.embed_dims % self.num_heads == 0 and self.embed_dims % 2 == 0, 'embed_dims',
             'must be divisible by num_heads and by 2 (half x, half y positional embedding)')
        need(self.sca_points % self.num_z_anchors == 0, 'sca_points', 'must be a multiple of num_z_anchors')
        need(self.backbone in ('tiny_cnn', 'resnet50', 'resnet101'), 'backbone', 'must be tiny_cnn or resnet50/101')
        need(len(self.tiny_cnn_channels) >= 1, 'tiny_cnn_channels', 'must not be empty')
        need(self.tiny_cnn_stem >= 2, 'tiny_cnn_stem', 'must be >= 2 (2: a 3×3 conv of stride 2)')
        need(len(self.out_indices) == 1 if self.backbone == 'tiny_cnn' else len(self.out_indices) >= 1 and all(
            0 <= i <= 3 for i in self.out_indices) and list(self.out_indices) == sorted(set(self.out_indices)),
             'out_indices', 'must be increasing stages in 0..3 (one entry for tiny_cnn: its last stage)')
        need(len(self.out_indices) <= self.num_fpn_levels <= NUM_LEVEL_EMBEDS, 'num_fpn_levels',
             f'must be in [len(out_indices), {NUM_LEVEL_EMBEDS}]')
        for name in ('num_classes', 'bev_h', 'bev_w', 'num_z_anchors', 'num_heads', 'ffn_dims', 'num_encoder_layers',
                     'num_decoder_layers', 'num_query', 'tsa_points', 'sca_points', 'dec_points', 'num_cams', 'max_num',
                     'queue_length', 'history_gap'):
            need(getattr(self, name) >= 1, name, 'must be >= 1')
        need(0.0 <= self.dropout < 1.0, 'dropout', 'must be in [0, 1)')
        need(self.prev_bev_interp in ('nearest', 'bilinear'), 'prev_bev_interp', 'must be nearest or bilinear')


NUM_LEVEL_EMBEDS = 4  # level_embeds rows: the official 4 even with one level (DESIGN.md O6: checkpoint parity)
POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)  # decoded centres kept inside (BF NMSFreeCoder, O19)

PRESETS = {
    # The CPU run's BEVFormer (DESIGN.md H): the paper's ±51.2 m BEV on a 32×32 grid (3.2 m cells) at 64-d, 1 + 3
    # layers, 100 queries, 480×192 (the sky cut), a patchify-stem CNN of stride 16, a history frame 1 s back
    # rotated bilinearly, velocity weight 1.
    'tiny': BEVFormerConfig(bev_h=32, bev_w=32, embed_dims=64, num_heads=4, ffn_dims=128, num_encoder_layers=1,
                            num_decoder_layers=3, num_query=100, dropout=0.0, queue_length=2, history_gap=2,
                            prev_bev_interp='bilinear', img_size=(192, 480), backbone='tiny_cnn',
                            tiny_cnn_channels=(32, 64, 128), tiny_cnn_stem=4, frozen_stages=0, frozen_bn=False,
                            code_weights=(1.0,) * 10),
    # BF bevformer_tiny.py: ResNet-50 C5, 256-d, 800×480, 3 encoder / 6 decoder layers, 900 queries (33,521,147).
    'bevformer-tiny': BEVFormerConfig(),
    # BF bevformer_base.py without DCN (DESIGN.md G): 200×200 BEV, 6 encoder layers, FPN C3-C5 + 1 = 4 levels.
    'bevformer-base': BEVFormerConfig(bev_h=200, bev_w=200, num_encoder_layers=6, backbone='resnet101',
                                      out_indices=(1, 2, 3), num_fpn_levels=4, img_size=(928, 1600), queue_length=4),
}


def get_config(name, **overrides):
    """A copy of preset `name` with keyword overrides, each type-checked against the preset's value."""
    if name not in PRESETS:
        raise ValueError(f'unknown preset {name!r}; choose from {", ".join(PRESETS)}')
    base, unknown = PRESETS[name], set(overrides) - {f.name for f in fields(BEVFormerConfig)}
    if unknown:
        raise ValueError(f'unknown config key {sorted(unknown)[0]!r}')
    return replace(base, **{k: config_value(k, v, getattr(base, k)) for k, v in overrides.items()})


def _check_tensor(name, t, ndim, shape=None, kind=None):
    """TypeError/ValueError naming `name` unless t is a tensor of ndim dims matching shape (None = any) and, with
    kind 'float', 'int' or 'bool', of that kind of dtype: the one input check of the public entry points."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f'{name} must be a torch.Tensor, got {type(t).__name__}')
    if t.dim() != ndim or (shape is not None and any(s is not None and s != d for s, d in zip(shape, t.shape))):
        want = '(' + ', '.join('·' if s is None else str(s) for s in shape) + ')' if shape else f'{ndim}-D'
        raise ValueError(f'{name} must have shape {want}, got {tuple(t.shape)}')
    if kind is not None:
        is_float, is_bool = t.is_floating_point(), t.dtype == torch.bool
        if not {'float': is_float, 'bool': is_bool, 'int': not (is_float or is_bool or t.is_complex())}[kind]:
            raise TypeError(f'{name} must be a {kind} tensor, got {t.dtype}')


#### Coordinates and the box coder ####


def to_unit(xyz, pc_range):
    """Lidar-frame points (..., k) in m, k = 2 (x, y) or 3 -> normalized (..., k): 0 at pc_range's (x0, y0, z0), 1
    at its (x1, y1, z1). The one normalization of the BEV range (anchors, centres, GT-QI's and GT-BEV's inputs)."""
    lo, hi = xyz.new_tensor(pc_range[:xyz.shape[-1]]), xyz.new_tensor(pc_range[3:3 + xyz.shape[-1]])
    return (xyz - lo) / (hi - lo)


def to_metres(unit, pc_range):
    """to_unit's inverse: normalized (..., k) -> lidar-frame points (..., k) in m."""
    lo, hi = unit.new_tensor(pc_range[:unit.shape[-1]]), unit.new_tensor(pc_range[3:3 + unit.shape[-1]])
    return unit * (hi - lo) + lo


def encode_boxes(boxes):
    """(..., 9) boxes -> (..., 10) code (BEVFormer normalize_bbox; centres stay in metres)."""
    cx, cy, cz, w, l, h, yaw, vx, vy = boxes.unbind(-1)
    return torch.stack([cx, cy, w.log(), l.log(), cz, h.log(), yaw.sin(), yaw.cos(), vx, vy], -1)


def decode_boxes(code):
    """(..., 10) code -> (..., 9) boxes (BEVFormer denormalize_bbox: yaw = atan2(sin, cos))."""
    cx, cy, lw, ll, cz, lh, s, c, vx, vy = code.unbind(-1)
    return torch.stack([cx, cy, cz, lw.exp(), ll.exp(), lh.exp(), torch.atan2(s, c), vx, vy], -1)


#### Multi-scale deformable attention (DESIGN.md O20) ####

MSDA_CHUNK_BYTES = 24 << 20  # bytes of sampled values per chunk of queries (below glibc's 32 MiB mmap limit)
is_exporting = getattr(getattr(torch, 'compiler', None), 'is_exporting', lambda: False)  # False where torch lacks it


def ms_deform_attn(value, spatial_shapes, sampling_locations, attention_weights):
    """mmcv multi_scale_deformable_attn_pytorch, the grid_sample form (used on CPU and GPU alike).

    value (bs, S = Σ H_l·W_l, heads, C_h), levels concatenated; spatial_shapes L rows (H, W); sampling_locations
    (bs, Q, heads, L, P, 2) as (x, y) in [0, 1] of each level; attention_weights (bs, Q, heads, L, P) ->
        out[b, q, m·C_h + c] = Σ_l Σ_p A[b, q, m, l, p] · bilinear(V_l[b, :, m, c], x·W_l - 0.5, y·H_l - 0.5)
    (bs, Q, heads·C_h), pixel centres at integers, outside corners 0 (align_corners=False, zero padding); the
    levels summed one at a time (BF stacks them first: the same sum, less memory)."""
    bs, S, nH, Ch = value.shape
    shapes = [tuple(int(n) for n in hw) for hw in spatial_shapes]                                 # [(h, w)] * L
    Q, P = sampling_locations.shape[1], sampling_locations.shape[4]
    maps = [v.flatten(2).transpose(1, 2).reshape(bs * nH, Ch, h, w)                           # (bs·nH, Ch, h, w)
            for v, (h, w) in zip(value.split([h * w for h, w in shapes], dim=1), shapes)]
    if is_exporting():  # a graph samples every query at once (Q may be data there: SCA's rebatched length)
        chunks = [(sampling_locations, attention_weights)]
    else:  # chunks of independent queries bound the (bs·nH, Ch, Q, P) samples: larger ones are fresh pages each call
        step = max(1, MSDA_CHUNK_BYTES // (bs * nH * Ch * P * value.element_size()))
        chunks = [(sampling_locations[:, q0:q0 + step], attention_weights[:, q0:q0 + step])
                  for q0 in range(0, max(Q, 1), step)]  # Q = 0 (no GT queries) runs one empty chunk
    outs = []
    for loc, aw in chunks:
        grids = 2 * loc - 1                                                                      # (bs, Qc, nH, L, P, 2)
        out = None
        for lvl, v in enumerate(maps):
            g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)                                # (bs·nH, Qc, P, 2)
            s = F.grid_sample(v, g, mode='bilinear', padding_mode='zeros', align_corners=False)  # (bs·nH, Ch, Qc, P)
            a = aw[:, :, :, lvl].transpose(1, 2).reshape(bs * nH, 1, -1, P)
            o = (s * a).sum(-1)                                                                  # (bs·nH, Ch, Qc)
            out = o if out is None else out + o
        outs.append(out.view(bs, nH * Ch, -1).transpose(1, 2))                                   # (bs, Qc, nH·Ch)
    return torch.cat(outs, 1)


def project_value(linear, value, num_heads):
    """linear(value) (bs, S, C) -> (bs, S, nH, Ch) stored channel-planar (bs, C, S): the values of
    linear(value).view(bs, S, nH, Ch), with ms_deform_attn's per-level maps views, not a transposing copy."""
    bs, S, C = value.shape
    v = torch.baddbmm(linear.bias[None, :, None], linear.weight[None].expand(bs, C, C), value.transpose(1, 2))
    return v.view(bs, num_heads, C // num_heads, S).permute(0, 3, 1, 2)                      # (bs, S, nH, Ch)


#### can_bus and temporal alignment (DESIGN.md O5-O8, A) ####

class LearnedPositionalEncoding(nn.Module):
    """mmdet LearnedPositionalEncoding: pos[:, :, i, j] = [col_embed[j] ‖ row_embed[i]] -> (B, Q, 2·F), U(0, 1)
    init: channels [0, F) encode x (column), [F, 2F) y (row); flattened row-major (q = i·W + j)."""

    def __init__(self, num_feats, row_num_embed, col_num_embed):
        super().__init__()
        self.row_embed, self.col_embed = nn.Embedding(row_num_embed, num_feats), nn.Embedding(col_num_embed, num_feats)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self, B):
        (H, F), W = self.row_embed.weight.shape, self.col_embed.num_embeddings
        x, y = self.col_embed.weight[None].expand(H, W, F), self.row_embed.weight[:, None].expand(H, W, F)
        return torch.cat([x, y], -1).reshape(1, H * W, 2 * F).expand(B, -1, -1)                 # (B, Q, 2F)


def can_bus_deltas(can_bus, prev, exists):
    """BEVFormer's can_bus deltas (union2one in training, forward_test at inference; DESIGN.md O5, E): can_bus, prev
    (B, 18) absolute (prev: the history frame's), exists (B,) bool -> (B, 18): [0:3] minus prev's and [17] the yaw
    change in degrees wrapped to (-180, 180], where exists; both 0 without history; the rest absolute."""
    d = can_bus[:, 17] - prev[:, 17]
    m = torch.fmod(d + 180.0, 360.0)  # Python's float (d + 180) % 360 - 180: an exact fmod, the divisor's sign
    d = torch.where(m < 0, m + 360.0, m) - 180.0
    d = torch.where(d == -180.0, torch.full_like(d, 180.0), d)
    out = can_bus.clone()
    out[:, :3] = torch.where(exists[:, None], can_bus[:, :3] - prev[:, :3], out.new_zeros(()))
    out[:, 17] = torch.where(exists, d, out.new_zeros(()))
    return out


def bev_shift(can_bus, pc_range):
    """Ego-motion shift of the previous BEV's reference points, (B, 18) -> (B, 2) = (shift_x, shift_y) in
    normalized BEV units (BF PerceptionTransformer.get_bev_features; DESIGN.md O7): with θ = yaw - atan2(Δy, Δx)
    (BF in degrees, here radians), (ℓ·sin θ, ℓ·cos θ) / the range's extent: the ego displacement, lidar axes."""
    cb = can_bus.to(torch.promote_types(can_bus.dtype, torch.float32))
    dx, dy = cb[:, 0], cb[:, 1]
    length, theta = torch.sqrt(dx ** 2 + dy ** 2), cb[:, 16] - torch.atan2(dy, dx)
    extent = cb.new_tensor([pc_range[3] - pc_range[0], pc_range[4] - pc_range[1]])
    return torch.stack([length * torch.sin(theta), length * torch.cos(theta)], -1) / extent


def rotation_theta(angle_deg, pc_range):
    """Δyaw (B,) degrees -> the affine_grid matrices (B, 2, 3) of rotate_bev: rotated(x, y) = prev(x·cos Δ -
    y·sin Δ, x·sin Δ + y·cos Δ), the official sign (DESIGN.md O8), metric (torchvision's pixel rotation for square
    cells), about the grid centre (DESIGN.md A), in affine_grid's [-1, 1] units of each axis."""
    ang = torch.deg2rad(angle_deg.to(torch.promote_types(angle_deg.dtype, torch.float32)))
    cos, sin = torch.cos(ang), torch.sin(ang)
    ax, ay = (pc_range[3] - pc_range[0]) / 2, (pc_range[4] - pc_range[1]) / 2      # half extents (m)
    zero = torch.zeros_like(cos)
    return torch.stack([torch.stack([cos, -sin * ay / ax, zero], -1), torch.stack([sin * ax / ay, cos, zero], -1)], 1)


def rotate_bev(bev, theta, bev_h, bev_w, mode='nearest'):
    """Rotate each sample's previous BEV (B, Q, C) by theta (B, 2, 3) (rotation_theta) -> (B, Q, C) (BF
    rotate_prev_bev); zero fill, `mode` nearest (BF) or bilinear."""
    B, Q, C = bev.shape
    m = bev.view(B, bev_h, bev_w, C).permute(0, 3, 1, 2)                                      # (B, C, H, W)
    grid = F.affine_grid(theta.to(bev.dtype), (B, C, bev_h, bev_w), align_corners=False)      # (B, H, W, 2)
    out = F.grid_sample(m, grid, mode=mode, padding_mode='zeros', align_corners=False)
    return out.permute(0, 2, 3, 1).reshape(B, Q, C)


#### The deformable attentions: their common layers (O21), TSA (O12), SCA (O13), the decoder's (O14) ####


class DeformableAttention(nn.Module):
    """BF's deformable attentions' layers, in their order and names: sampling_offsets and attention_weights (from a
    query of in_dims, for `queue` value sets), value_proj, and with output an output_proj and dropout. Their init
    (BF init_weights): offsets weight 0, bias a per-head direction (cos, sin)(2πk/nH) scaled to the unit square,
    × (i + 1) for point i, over levels × queue; attention weights 0 (uniform); projections Xavier, bias 0."""

    def __init__(self, in_dims, C, num_heads, num_levels, num_points, queue=1, output=True, dropout=0.1):
        super().__init__()
        self.nH, self.L, self.P = num_heads, num_levels, num_points
        self.sampling_offsets = nn.Linear(in_dims, queue * num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(in_dims, queue * num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(C, C)
        if output:
            self.output_proj = nn.Linear(C, C)
            self.dropout = nn.Dropout(dropout)
        theta = torch.arange(num_heads, dtype=torch.float64) * (2 * math.pi / num_heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(num_heads, 1, 1, 2).repeat(
            1, num_levels * queue, num_points, 1) * torch.arange(1, num_points + 1, dtype=torch.float64).view(-1, 1)
        with torch.no_grad():
            nn.init.zeros_(self.sampling_offsets.weight)
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
            nn.init.zeros_(self.attention_weights.weight)
            nn.init.zeros_(self.attention_weights.bias)
            for proj in (self.value_proj, self.output_proj) if output else (self.value_proj,):
                nn.init.xavier_uniform_(proj.weight)
                nn.init.zeros_(proj.bias)

    @staticmethod
    def offsets_in_cells(off, spatial_shapes):
        """off (..., L, P, 2) in feature cells -> normalized: / (W_l, H_l) of each level."""
        return off / off.new_tensor([[w, h] for h, w in spatial_shapes])[:, None, :]


class TemporalSelfAttention(DeformableAttention):
    """BF TemporalSelfAttention: deformable attention over the 2-entry queue [previous BEV ‖ current query], its
    offsets and weights from [previous BEV (no pos) ‖ query + pos] (2C), softmax over L·P per head and entry;
    the two results averaged, then output_proj, dropout, + identity."""

    def __init__(self, C, num_heads, num_levels=1, num_points=4, dropout=0.1):
        super().__init__(2 * C, C, num_heads, num_levels, num_points, queue=2, dropout=dropout)

    def forward(self, query, query_pos, prev, exists, ref, spatial_shapes):
        """query, query_pos (B, Q, C); prev (B, 2, Q, C) = [aligned previous BEV ‖ encoder input query] or None;
        exists (B,) bool; ref (2B, Q, L, 2) the hybrid references -> (B, Q, C)."""
        B, Q, C = query.shape
        nH, L, P = self.nH, self.L, self.P
        cur = query[:, None].expand(B, 2, Q, C)
        # no history: both queue entries are the running query (official value=None rule), per sample (DESIGN.md C)
        value = cur if prev is None else torch.where(exists[:, None, None, None], prev, cur)    # (B, 2, Q, C)
        q = torch.cat([value[:, 0], query + query_pos], -1)   # (B, Q, 2C); DESIGN.md C: not BF's value[:B]
        v = project_value(self.value_proj, value.reshape(2 * B, Q, C), nH)                      # (2B, Q, nH, Ch)
        off = self.sampling_offsets(q).view(B, Q, nH, 2, L, P, 2)
        off = off.permute(0, 3, 1, 2, 4, 5, 6).reshape(2 * B, Q, nH, L, P, 2)                    # (2B, Q, nH, L, P, 2)
        aw = self.attention_weights(q).view(B, Q, nH, 2, L * P).softmax(-1)
        aw = aw.view(B, Q, nH, 2, L, P).permute(0, 3, 1, 2, 4, 5).reshape(2 * B, Q, nH, L, P)   # (2B, Q, nH, L, P)
        loc = ref[:, :, None, :, None, :] + self.offsets_in_cells(off, spatial_shapes)
        out = ms_deform_attn(v, spatial_shapes, loc, aw)                                         # (2B, Q, C)
        out = out.view(B, 2, Q, C).mean(1)                                                       # queue mean
        return self.dropout(self.output_proj(out)) + query


class MSDeformableAttention3D(DeformableAttention):
    """BF MSDeformableAttention3D: offsets in feature pixels around the projected anchors; point p = a·D + z samples
    around anchor z = p mod D; softmax over all L·P points jointly; no output_proj, dropout or residual (SCA's)."""

    def __init__(self, C, num_heads, num_levels, num_points, num_z_anchors):
        super().__init__(C, C, num_heads, num_levels, num_points, output=False)
        self.D = num_z_anchors

    def forward(self, query, value, ref, spatial_shapes):
        """query (M, Lq, C); value (M, S, C); ref (M, Lq, D, 2) normalized (u, v) -> (M, Lq, C)."""
        M, Lq, C = query.shape
        nH, L, P, D = self.nH, self.L, self.P, self.D
        v = project_value(self.value_proj, value, nH)                                            # (M, S, nH, Ch)
        off = self.sampling_offsets(query).view(M, Lq, nH, L, P, 2)
        aw = self.attention_weights(query).view(M, Lq, nH, L * P).softmax(-1).view(M, Lq, nH, L, P)
        off = self.offsets_in_cells(off, spatial_shapes).view(M, Lq, nH, L, P // D, D, 2)
        loc = (ref[:, :, None, None, None, :, :] + off).view(M, Lq, nH, L, P, 2)
        return ms_deform_attn(v, spatial_shapes, loc, aw)


class SpatialCrossAttention(nn.Module):
    """BF SpatialCrossAttention: each BEV query attends the cameras its pillar hits (one of its D anchors visible),
    averaged over them. A camera's hitting queries are rebatched for it, per sample (DESIGN.md C), and scattered
    back; / hit cameras, projected, dropout, + residual. The rebatched length is data, in export.py's graph too."""

    def __init__(self, C, num_heads, num_levels, num_points, num_z_anchors, dropout=0.1):
        super().__init__()
        self.deformable_attention = MSDeformableAttention3D(C, num_heads, num_levels, num_points, num_z_anchors)
        self.output_proj, self.dropout = nn.Linear(C, C), nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query, value, ref_cam, bev_mask, spatial_shapes):
        """query (B, Q, C); value (B·N, S, C); ref_cam (N, B, Q, D, 2); bev_mask (N, B, Q, D) -> (B, Q, C)."""
        B, Q, C = query.shape
        N, D = ref_cam.shape[0], ref_cam.shape[3]
        hit = bev_mask.any(-1).permute(1, 0, 2)                                                  # (B, N, Q)
        counts = hit.sum(-1)                                                                     # (B, N)
        max_len = counts.max().clamp(min=1).item()  # clamped as a tensor: torch.export keeps the length symbolic
        # per (sample, camera): the hit queries first, in ascending order, then the others (unique keys)
        key = (~hit).to(torch.int64) * Q + torch.arange(Q, device=query.device)
        order = torch.topk(key, max_len, dim=-1, largest=False).indices                         # (B, N, max_len)
        valid = torch.arange(max_len, device=query.device) < counts[..., None]                    # (B, N, max_len)
        rows = (order + torch.arange(B, device=order.device)[:, None, None] * Q).flatten()        # (B·N·max_len,)
        q_rb = query.reshape(B * Q, C).index_select(0, rows)                                      # rebatched queries
        cams = torch.arange(N, device=order.device)[None, :, None].expand(B, N, max_len).flatten()
        r_rb = ref_cam.reshape(N, B * Q, D, 2)[cams, rows]                                      # (B·N·max_len, D, 2)
        out = self.deformable_attention(q_rb.view(B * N, max_len, C), value, r_rb.view(B * N, max_len, D, 2),
                                        spatial_shapes)
        out = out.view(B, N, max_len, C) * valid[..., None].to(out.dtype)                       # padding adds 0
        rows, slots = rows.view(B, N, max_len), query.new_zeros(B * Q, C)
        for n in range(N):  # a camera at a time: no row twice in one scatter (onnxruntime's may race on repeats)
            slots.index_add_(0, rows[:, n].flatten(), out[:, n].reshape(-1, C))
        slots = slots.view(B, Q, C) / hit.sum(1).clamp(min=1).to(slots.dtype)[..., None]        # / hit cameras
        return self.dropout(self.output_proj(slots)) + query


class CustomMSDeformableAttention(DeformableAttention):
    """BF CustomMSDeformableAttention: the decoder's cross-attention over the BEV (value without pos),
    offsets in BEV cells around the reference (x, y), softmax over L·P, output_proj, dropout, + identity."""

    def __init__(self, C, num_heads, num_levels=1, num_points=4, dropout=0.1):
        super().__init__(C, C, num_heads, num_levels, num_points, dropout=dropout)

    def forward(self, query, query_pos, value, ref, spatial_shapes):
        """query, query_pos (B, Nt, C); value (B, Q, C) the BEV; ref (B, Nt, L, 2) -> (B, Nt, C)."""
        B, Nt, C = query.shape
        nH, L, P = self.nH, self.L, self.P
        q = query + query_pos
        v = project_value(self.value_proj, value, nH)                                            # (B, Q, nH, Ch)
        off = self.sampling_offsets(q).view(B, Nt, nH, L, P, 2)
        aw = self.attention_weights(q).view(B, Nt, nH, L * P).softmax(-1).view(B, Nt, nH, L, P)
        loc = ref[:, :, None, :, None, :] + self.offsets_in_cells(off, spatial_shapes)
        out = self.output_proj(ms_deform_attn(v, spatial_shapes, loc, aw))
        return self.dropout(out) + query


#### Encoder (DESIGN.md O9-O11) ####


def reference_points_3d(H, W, D, B, device, dtype, Z=8.0):
    """Pillar anchors for SCA, normalized (x, y, z) in [0, 1]: (B, D, Q, 3) (BF get_reference_points '3d'):
    cell-centred x, y; z = linspace(0.5, Z - 0.5, D) / Z, Z = z1 - z0 ([-4.5, -2.17, 0.17, 2.5] m for D = 4)."""
    zs = torch.linspace(0.5, Z - 0.5, D, dtype=dtype, device=device) / Z
    xs = (torch.arange(W, dtype=dtype, device=device) + 0.5) / W
    ys = (torch.arange(H, dtype=dtype, device=device) + 0.5) / H
    ref = torch.stack([xs[None, None, :].expand(D, H, W), ys[None, :, None].expand(D, H, W),
                       zs[:, None, None].expand(D, H, W)], -1)                                # (D, H, W, 3)
    return ref.reshape(1, D, H * W, 3).expand(B, D, H * W, 3)


def reference_points_2d(H, W, B, device, dtype):
    """BEV cell centres, normalized (x, y): (B, Q, 1, 2) (BF get_reference_points '2d'): the pillars' x, y."""
    return reference_points_3d(H, W, 1, B, device, dtype)[:, 0, :, None, :2]


def point_sampling(ref_3d, pc_range, lidar2img, img_shape, eps=1e-5):
    """Project the pillar anchors into every camera (BF BEVFormerEncoder.point_sampling; DESIGN.md O10):
    ref_3d (B, D, Q, 3) normalized, lidar2img (B, N, 4, 4), img_shape (H_pad, W_pad) -> ref_cam (N, B, Q, D, 2)
    (u, v) / padded size, bev_mask (N, B, Q, D): depth > eps, strictly inside (0, 1)²; float32+, no matmul (TF32)."""
    dt = torch.promote_types(lidar2img.dtype, torch.float32)
    pts = to_metres(ref_3d.to(dt), pc_range)[:, None, :, :, None, :]                        # (B, 1, D, Q, 1, 3)
    m = lidar2img.to(dt)[:, :, None, None, :3, :]                                           # (B, N, 1, 1, 3, 4)
    cam = m[..., 3] + m[..., 0] * pts[..., 0] + m[..., 1] * pts[..., 1] + m[..., 2] * pts[..., 2]  # (B, N, D, Q, 3)
    depth = cam[..., 2:3]
    uv = cam[..., 0:2] / torch.clamp(depth, min=eps)
    uv = uv / uv.new_tensor([img_shape[1], img_shape[0]])
    mask = (depth > eps) & (uv > 0).all(-1, keepdim=True) & (uv < 1).all(-1, keepdim=True)
    uv = torch.nan_to_num(uv).clamp(-1e4, 1e4)  # anchors behind a camera: bounded pixel indices, still outside
    return uv.permute(1, 0, 3, 2, 4), mask[..., 0].permute(1, 0, 3, 2)                       # (N, B, Q, D, ·)


class FFN(nn.Module):
    """mmcv FFN: Linear(C, F) -> ReLU -> Dropout -> Linear(F, C) -> Dropout, plus the identity."""

    def __init__(self, C, ffn_dims, dropout):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(C, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                    nn.Linear(ffn_dims, C), nn.Dropout(dropout))

    def forward(self, x):
        return x + self.layers(x)


class EncoderLayer(nn.Module):
    """BF BEVFormerLayer, post-norm: TSA -> LN -> SCA -> LN -> FFN -> LN; SCA gets no positional embedding (O11)."""

    def __init__(self, cfg):
        super().__init__()
        C = cfg.embed_dims
        self.tsa = TemporalSelfAttention(C, cfg.num_heads, 1, cfg.tsa_points, cfg.dropout)
        self.sca = SpatialCrossAttention(C, cfg.num_heads, cfg.num_fpn_levels, cfg.sca_points, cfg.num_z_anchors,
                                         cfg.dropout)
        self.ffn = FFN(C, cfg.ffn_dims, cfg.dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(C) for _ in range(3))

    def forward(self, query, *, bev_pos, prev, exists, hybrid_ref, bev_shapes, cams):
        """query, bev_pos (B, Q, C); prev, exists, hybrid_ref, bev_shapes: TSA's; cams: what SCA reads, built once a
        frame: (value (B·N, S, C), ref_cam (N, B, Q, D, 2), bev_mask (N, B, Q, D), L (h, w)) -> (B, Q, C)."""
        query = self.norms[0](self.tsa(query, bev_pos, prev=prev, exists=exists, ref=hybrid_ref,
                                       spatial_shapes=bev_shapes))
        query = self.norms[1](self.sca(query, *cams))
        return self.norms[2](self.ffn(query))


def hybrid_reference(ref_2d, shift, exists):
    """TSA references (B, Q, 1, 2), shift (B, 2), exists (B,) -> (2B, Q, 1, 2) [b0_prev, b0_cur, b1_prev, ..]:
    the previous BEV read at ref + shift, the current at ref (DESIGN.md B), [ref, ref] without history (C)."""
    B, Q = ref_2d.shape[:2]
    prev = ref_2d + (shift * exists[:, None].to(shift.dtype))[:, None, None, :]
    return torch.stack([prev, ref_2d], 1).reshape(2 * B, Q, *ref_2d.shape[2:])


class Encoder(nn.Module):
    """BF BEVFormerEncoder.forward (DESIGN.md O11): the layer loop (no final norm)."""

    def __init__(self, cfg):
        super().__init__()
        self.bev_h, self.bev_w = cfg.bev_h, cfg.bev_w
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.num_encoder_layers))

    def forward(self, bev_query, *, bev_pos, prev, exists, hybrid_ref, cams):
        """bev_query, bev_pos (B, Q, C); prev (B, 2, Q, C) or None; exists (B,) bool; hybrid_ref (2B, Q, 1, 2)
        TSA's references (BEVFormer.tsa_reference); cams EncoderLayer's -> (B, Q, C)."""
        bev_shapes = [(self.bev_h, self.bev_w)]
        for layer in self.layers:
            bev_query = layer(bev_query, bev_pos=bev_pos, prev=prev, exists=exists, hybrid_ref=hybrid_ref,
                              bev_shapes=bev_shapes, cams=cams)
        return bev_query


#### Decoder (DESIGN.md O14, O15) ####


def inverse_sigmoid(x, eps=1e-5):
    """BF inverse_sigmoid: log(clamp(x, eps) / clamp(1 - x, eps)) of x clamped to [0, 1]."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class DecoderLayer(nn.Module):
    """mmdet DetrTransformerDecoderLayer as BEVFormer configures it: self-attn (q = k = x + pos, v = x;
    attn dropout + output dropout) -> LN -> CustomMSDeformableAttention -> LN -> FFN -> LN."""

    def __init__(self, cfg):
        super().__init__()
        C = cfg.embed_dims
        self.num_heads = cfg.num_heads
        self.self_attn = nn.MultiheadAttention(C, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.self_attn_drop = nn.Dropout(cfg.dropout)
        self.cross_attn = CustomMSDeformableAttention(C, cfg.num_heads, 1, cfg.dec_points, cfg.dropout)
        self.ffn = FFN(C, cfg.ffn_dims, cfg.dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(C) for _ in range(3))

    def forward(self, query, query_pos, ref_xy, bev, bev_shapes, mask):
        """query, query_pos (B, Nt, C); ref_xy (B, Nt, 1, 2); bev (B, Q, C); mask (B, Nt, Nt) bool or None."""
        m = None if mask is None else mask.repeat_interleave(self.num_heads, 0)                # (B·nH, Nt, Nt)
        sa = self.self_attn(query + query_pos, query + query_pos, query, attn_mask=m, need_weights=False)[0]
        query = self.norms[0](query + self.self_attn_drop(sa))
        query = self.norms[1](self.cross_attn(query, query_pos, bev, ref_xy, bev_shapes))
        return self.norms[2](self.ffn(query))


class Decoder(nn.Module):
    """BF DetectionTransformerDecoder with iterative refinement (O15) fused with the head (O16): layer lid samples
    the BEV at its reference (x, y); t = reg_branches[lid](output) refines x, y (code 0:2) and z (code 4) in logit
    space, the next reference sigmoid(.) detached; the head's centre is that reference in metres (computed once)."""

    def __init__(self, cfg):
        super().__init__()
        self.bev_h, self.bev_w, self.pc_range = cfg.bev_h, cfg.bev_w, cfg.pc_range
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.num_decoder_layers))

    def forward(self, query, query_pos, ref, bev, reg_branches, cls_branches, mask=None):
        """query, query_pos (B, Nt, C); ref (B, Nt, 3) in (0, 1); bev (B, Q, C); mask (B, Nt, Nt) or None ->
        dict(cls_logits (Ld, B, Nt, K), box_code (Ld, B, Nt, 10))."""
        bev_shapes = [(self.bev_h, self.bev_w)]
        cls_all, code_all = [], []
        for lid, layer in enumerate(self.layers):
            query = layer(query, query_pos, ref[..., :2].unsqueeze(2), bev, bev_shapes, mask)   # (B, Nt, C)
            t = reg_branches[lid](query)                                                         # (B, Nt, 10)
            new = (torch.cat([t[..., 0:2], t[..., 4:5]], -1) + inverse_sigmoid(ref)).sigmoid()   # (B, Nt, 3)
            xyz = to_metres(new, self.pc_range)
            code_all.append(torch.cat([xyz[..., 0:2], t[..., 2:4], xyz[..., 2:3], t[..., 5:]], -1))  # (B, Nt, 10)
            cls_all.append(cls_branches[lid](query))
            ref = new.detach()
        return dict(cls_logits=torch.stack(cls_all), box_code=torch.stack(code_all))


#### NMS-free decoding (DESIGN.md O19) ####


def top_k_decode(cls_logits, box_code, max_num):
    """BF NMSFreeCoder.decode_single before its range filter, batched, of static shapes (export.py's graph): (B, Nq, K)
    logits, (B, Nq, 10) code -> boxes (B, k, 9), scores (B, k), labels (B, k) of the k = min(max_num, Nq·K) top
    sigmoid scores of all (query, class) pairs (a query may carry several labels; no score threshold)."""
    B, Nq, K = cls_logits.shape
    scores, idx = cls_logits.sigmoid().flatten(1).topk(min(max_num, Nq * K), dim=1)
    code = torch.gather(box_code, 1, torch.div(idx, K, rounding_mode='floor')[..., None].expand(-1, -1, 10))
    return decode_boxes(code), scores, idx % K


def results_in_range(boxes, scores, labels):
    """top_k_decode's (B, k, ·) outputs -> list over B of dict(boxes (n, 9), scores (n,), labels (n,)): the centres
    inside POST_CENTER_RANGE, bounds inclusive (BF NMSFreeCoder's filter)."""
    pcr = boxes.new_tensor(POST_CENTER_RANGE)
    keep = (boxes[..., :3] >= pcr[:3]).all(-1) & (boxes[..., :3] <= pcr[3:]).all(-1)
    return [dict(boxes=b[k], scores=s[k], labels=lab[k]) for b, s, lab, k in zip(boxes, scores, labels, keep)]


#### Image backbone and neck (DESIGN.md O2) ####


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (pytorch style: the stride sits in the 3×3 conv), torchvision parameter names."""

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNet(nn.Module):
    """Bottleneck ResNet-50/101 without fc (mmdet ResNet, style pytorch) -> the stages in out_indices. frozen_stages
    (stem + layer1..k) and, with frozen_bn, every BN: requires_grad=False and eval mode (mmdet _freeze_stages,
    norm_eval). torchvision's names (its weights load with strict=False) and random init; no DCN (DESIGN.md G)."""

    def __init__(self, depth=50, out_indices=(3,), frozen_stages=1, frozen_bn=True):
        super().__init__()
        blocks = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}[depth]
        self.out_indices, self.frozen_stages, self.frozen_bn = tuple(out_indices), frozen_stages, frozen_bn
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes, layers = 64, []
        for i, n in enumerate(blocks):
            planes, stride = 64 * 2 ** i, 1 if i == 0 else 2
            down = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride, bias=False), nn.BatchNorm2d(planes * 4))
            mods = [Bottleneck(inplanes, planes, stride, down)] + [Bottleneck(planes * 4, planes) for _ in range(n - 1)]
            layers.append(nn.Sequential(*mods))
            inplanes = planes * 4
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.out_channels = [256 * 2 ** i for i in self.out_indices]
        self.stride = 4 * 2 ** self.out_indices[-1]                                  # C2..C5: strides 4..32
        for m in self.modules():  # torchvision init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')
        for m in self._frozen_modules():
            m.requires_grad_(False)

    def _frozen_modules(self):
        """frozen_stages -1: nothing, 0: the stem, k: the stem + layer1..layer{k}; with frozen_bn every BN too."""
        stages = [] if self.frozen_stages < 0 else [self.conv1, self.bn1] + [
            getattr(self, f'layer{i}') for i in range(1, self.frozen_stages + 1)]
        return stages + ([m for m in self.modules() if isinstance(m, nn.BatchNorm2d)] if self.frozen_bn else [])

    def train(self, mode=True):
        super().train(mode)
        for m in self._frozen_modules() if mode else ():  # frozen parts stay in eval mode (BN statistics fixed)
            m.eval()
        return self

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i, layer in enumerate((self.layer1, self.layer2, self.layer3, self.layer4)):
            x = layer(x)
            if i in self.out_indices:
                outs.append(x)
            if i == self.out_indices[-1]:
                break
        return outs


class TinyCNN(nn.Module):
    """CPU backbone of the `tiny` preset: per entry of `channels` a stride-2 3×3 conv + BN + ReLU, the first a
    stem×stem conv of stride stem if stem > 2 (patchify), from scratch -> [last stage] at stride stem·2^(L-1)."""

    def __init__(self, channels=(16, 32, 64, 128), stem=2):
        super().__init__()
        mods, cin = [], 3
        for k, c in enumerate(channels):
            conv = nn.Conv2d(cin, c, stem, stem, bias=False) if k == 0 and stem > 2 else \
                nn.Conv2d(cin, c, 3, 2, 1, bias=False)
            nn.init.kaiming_normal_(conv.weight, mode='fan_out', nonlinearity='relu')
            mods, cin = mods + [conv, nn.BatchNorm2d(c), nn.ReLU(inplace=True)], c
        self.body = nn.Sequential(*mods)
        self.out_channels, self.stride = [cin], stem * 2 ** (len(channels) - 1)

    def forward(self, x):
        return [self.body(x)]


class FPN(nn.Module):
    """mmdet FPN: 1×1 lateral convs, top-down nearest upsampling + add, 3×3 output convs (bias, no norm, no
    activation); extra levels by stride-2 3×3 convs on the last output (add_extra_convs='on_output'; with
    relu_before_extra_convs only the second and later extra convs see a ReLU). Xavier-uniform init, bias 0."""

    def __init__(self, in_channels, out_channels, num_outs):
        super().__init__()
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, 1, 1) for _ in in_channels)
        self.extra_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, 2, 1)
                                         for _ in range(num_outs - len(in_channels)))
        for m in [*self.lateral_convs, *self.fpn_convs, *self.extra_convs]:
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, feats):
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode='nearest')
        outs = [conv(x) for conv, x in zip(self.fpn_convs, lat)]
        for k, conv in enumerate(self.extra_convs):
            outs.append(conv(F.relu(outs[-1]) if k > 0 else outs[-1]))
        return outs


#### Detector (DESIGN.md O3, O6, O23) ####


class BEVFormer(nn.Module):
    """BEVFormer (BF P/bevformer/detectors/bevformer.py + PerceptionTransformer + BEVFormerHead), flat; no GridMask
    (DESIGN.md D); float32 and float64 both work. One behaviour, the paper's with the project's fixes (DESIGN.md
    A-C, E); official.OfficialBEVFormer overrides the three methods where the released weights were trained
    otherwise: rotate_prev, tsa_reference, history_deltas. Inputs are checked at the public methods."""

    def __init__(self, cfg: BEVFormerConfig):
        super().__init__()
        if not isinstance(cfg, BEVFormerConfig):
            raise TypeError(f'cfg must be a BEVFormerConfig, got {type(cfg).__name__}')
        self.cfg = cfg
        C, Q = cfg.embed_dims, cfg.bev_h * cfg.bev_w
        self.img_backbone = TinyCNN(cfg.tiny_cnn_channels, cfg.tiny_cnn_stem) if cfg.backbone == 'tiny_cnn' else \
            ResNet(50 if cfg.backbone == 'resnet50' else 101, cfg.out_indices, cfg.frozen_stages, cfg.frozen_bn)
        self.img_neck = FPN(self.img_backbone.out_channels, C, cfg.num_fpn_levels)
        self.stride = self.img_backbone.stride  # padded image size must be a multiple (extra FPN levels round up)
        # BEV queries and their embeddings (BEVFormerHead, PerceptionTransformer.init_layers; DESIGN.md O6)
        self.bev_embedding = nn.Embedding(Q, C)
        self.positional_encoding = LearnedPositionalEncoding(C // 2, cfg.bev_h, cfg.bev_w)
        self.can_bus_mlp = nn.Sequential(nn.Linear(18, C // 2), nn.ReLU(inplace=True), nn.Linear(C // 2, C),
                                         nn.ReLU(inplace=True))
        self.can_bus_mlp.add_module('norm', nn.LayerNorm(C))
        self.level_embeds = nn.Parameter(torch.empty(NUM_LEVEL_EMBEDS, C))
        self.cams_embeds = nn.Parameter(torch.empty(cfg.num_cams, C))
        self.encoder = Encoder(cfg)
        # decoder side
        self.query_embedding = nn.Embedding(cfg.num_query, 2 * C)  # [query_pos ‖ content]
        self.reference_points = nn.Linear(C, 3)
        self.decoder = Decoder(cfg)
        # the head, per decoder layer (with_box_refine=True; BEVFormerHead._init_layers, DESIGN.md O16): cls =
        # [Linear, LayerNorm, ReLU] × 2 -> Linear(C, K), reg = [Linear, ReLU] × 2 -> Linear(C, 10)
        self.cls_branches = nn.ModuleList(nn.Sequential(
            nn.Linear(C, C), nn.LayerNorm(C), nn.ReLU(inplace=True), nn.Linear(C, C), nn.LayerNorm(C),
            nn.ReLU(inplace=True), nn.Linear(C, cfg.num_classes)) for _ in range(cfg.num_decoder_layers))
        self.reg_branches = nn.ModuleList(nn.Sequential(nn.Linear(C, C), nn.ReLU(), nn.Linear(C, C), nn.ReLU(),
                                                        nn.Linear(C, 10)) for _ in range(cfg.num_decoder_layers))
        self._init_weights()
        # convolutions run channels-last (NHWC), oneDNN's and cuDNN's faster layout: the same values up to rounding
        self.img_backbone.to(memory_format=torch.channels_last)
        self.img_neck.to(memory_format=torch.channels_last)

    @torch.no_grad()
    def _init_weights(self):
        """What BF PerceptionTransformer / BEVFormerHead.init_weights leave (O21), each parameter drawn once: Xavier on
        the transformer's weights but the deformable modules' and SCA's (they init themselves), normal level / camera
        embeddings, reference_points bias 0, the last cls bias -log(99) (prior 0.01), other head layers torch's."""
        own = {id(p) for m in self.modules() if isinstance(m, (DeformableAttention, SpatialCrossAttention))
               for p in m.parameters()}
        for part in (self.encoder, self.decoder, self.reference_points, self.can_bus_mlp):
            for p in part.parameters():
                if p.dim() > 1 and id(p) not in own:
                    nn.init.xavier_uniform_(p)
        nn.init.normal_(self.level_embeds)
        nn.init.normal_(self.cams_embeds)
        nn.init.zeros_(self.reference_points.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, -math.log((1 - 0.01) / 0.01))

    def extract_feats(self, img):  # BF extract_img_feat, no GridMask
        """img (B, N, 3, H, W) -> list over L levels of (B, N, C, h, w)."""
        _check_tensor('img', img, 5)
        B, N, c, H, W = img.shape
        if N != self.cfg.num_cams or c != 3 or H % self.stride or W % self.stride:
            raise ValueError(f'img must be (B, {self.cfg.num_cams}, 3, H, W) with H and W multiples of the stride '
                             f'{self.stride} (pad at the bottom/right), got {tuple(img.shape)}')
        x = img.reshape(B * N, 3, H, W).contiguous(memory_format=torch.channels_last)
        feats = self.img_neck(self.img_backbone(x))
        return [f.view(B, N, *f.shape[1:]) for f in feats]

    # ---- BEV encoder, Eq. (1) z_bev = BEVEnc(X_views) ----

    def encode(self, img, lidar2img, can_bus, prev_bev=None, prev_exists=None):
        """BEV features of one frame: (B, N, 3, H, W) -> bev (B, Q, C), q = i·W + j. lidar2img (B, N, 4, 4): lidar
        points to padded-image pixels; can_bus (B, 18) in the delta form (O5); prev_bev (B, Q, C) or None;
        prev_exists (B,) bool (None: all True): a sample without history takes the no-history rule (C, O12)."""
        feats = self.extract_feats(img)
        B, N = img.shape[:2]
        _check_tensor('lidar2img', lidar2img, 4, (B, N, 4, 4))
        _check_tensor('can_bus', can_bus, 2, (B, 18))
        if prev_bev is not None:
            _check_tensor('prev_bev', prev_bev, 3, (B, self.cfg.bev_h * self.cfg.bev_w, self.cfg.embed_dims))
        if prev_exists is not None:
            _check_tensor('prev_exists', prev_exists, 1, (B,), kind='bool')
            if prev_bev is None and bool(prev_exists.any()):
                raise ValueError('prev_exists is True for a sample but prev_bev is None')
        return self._encode_feats(feats, lidar2img, can_bus, img.shape[-2:], prev_bev, prev_exists)

    def _encode_feats(self, feats, lidar2img, can_bus, img_shape, prev_bev, prev_exists):
        cfg = self.cfg
        B, N = feats[0].shape[:2]
        C, H, W = cfg.embed_dims, cfg.bev_h, cfg.bev_w
        dtype, device = self.bev_embedding.weight.dtype, self.bev_embedding.weight.device
        can_bus = can_bus.to(device)
        exists = prev_exists.to(device) if prev_exists is not None else torch.full((B,), prev_bev is not None,
                                                                                   device=device)

        # BEV queries + learned positional embedding + can_bus MLP (DESIGN.md O6-O8)
        bev_query = self.bev_embedding.weight[None] + self.can_bus_mlp(can_bus.to(dtype))[:, None, :]  # (B, Q, C)
        bev_pos = self.positional_encoding(B).to(dtype)                                          # (B, Q, C)
        shift = bev_shift(can_bus, cfg.pc_range).to(dtype)                                        # (B, 2)
        # (B, 2, Q, C) [the rotated previous BEV ‖ the encoder input], TSA's queue (O12)
        prev = None if prev_bev is None else torch.stack([self.rotate_prev(prev_bev.to(dtype), can_bus), bev_query], 1)

        # image features: + camera and level embeddings, levels concatenated (DESIGN.md O6)
        flat, img_shapes = [], []
        for lvl, f in enumerate(feats):                                                          # (B, N, C, h, w)
            img_shapes.append(tuple(f.shape[-2:]))
            f = f.flatten(3).transpose(2, 3)                                                     # (B, N, h·w, C)
            flat.append(f + self.cams_embeds[None, :, None, :] + self.level_embeds[None, None, lvl:lvl + 1, :])
        value = torch.cat(flat, 2).reshape(B * N, -1, C)                                        # (B·N, S, C)

        ref_3d = reference_points_3d(H, W, cfg.num_z_anchors, B, device, dtype, cfg.pc_range[5] - cfg.pc_range[2])
        ref_2d = reference_points_2d(H, W, B, device, dtype)                                   # (B, Q, 1, 2)
        ref_cam, bev_mask = point_sampling(ref_3d, cfg.pc_range, lidar2img.to(device), img_shape)
        cams = (value, ref_cam.to(dtype), bev_mask, img_shapes)
        return self.encoder(bev_query, bev_pos=bev_pos, prev=prev, exists=exists,
                            hybrid_ref=self.tsa_reference(ref_2d, shift, exists), cams=cams)

    def rotate_prev(self, prev_bev, can_bus):
        """The previous BEV (B, Q, C) rotated by the ego's Δyaw (can_bus[:, 17]) about the grid centre (O8, A)."""
        c = self.cfg
        return rotate_bev(prev_bev, rotation_theta(can_bus[:, 17], c.pc_range), c.bev_h, c.bev_w, c.prev_bev_interp)

    tsa_reference = staticmethod(hybrid_reference)  # TSA's references (2B, Q, 1, 2), the previous half shifted (B)

    history_deltas = staticmethod(can_bus_deltas)  # VideoInference's can_bus rule: Δyaw wrapped (DESIGN.md E)

    def bev_map(self, bev):
        """(B, Q, C) -> (B, C, H, W) view: row i <-> lidar y, column j <-> lidar x (q = i·W + j)."""
        return bev.view(bev.shape[0], self.cfg.bev_h, self.cfg.bev_w, -1).permute(0, 3, 1, 2)

    # ---- decoder + head, Eq. (1) q'_dec = Dec(z_bev, q_dec); Head ----

    def learned_queries(self, batch_size):
        """The Nq learned object queries of official BEVFormer for a batch: (query (B, Nq, C), query_pos (B, Nq, C),
        reference_points (B, Nq, 3) in (0, 1)); query_embedding = [query_pos ‖ content], ref = σ(Linear(pos))."""
        C, Nq = self.cfg.embed_dims, self.cfg.num_query
        query_pos, query = self.query_embedding.weight.split(C, dim=1)                          # (Nq, C) each
        query_pos, query = query_pos[None].expand(batch_size, Nq, C), query[None].expand(batch_size, Nq, C)
        return query, query_pos, self.query_reference(query_pos)                               # ref (B, Nq, 3)

    def query_reference(self, query_pos):
        """A decoder query's reference point from its positional part: σ(Linear(query_pos)), (..., C) -> (..., 3)
        in (0, 1) (BF); the learned queries' and, in training, GT-QI's (DESIGN.md S)."""
        return self.reference_points(query_pos).sigmoid()

    def decode(self, bev):
        """Decoder + head over the BEV (B, Q, C) -> dict(cls_logits (Ld, B, Nq, K), box_code (Ld, B, Nq, 10)): the Nq
        learned queries, iterative refinement, per layer; box centres in metres (DESIGN.md O16)."""
        _check_tensor('bev', bev, 3, (None, self.cfg.bev_h * self.cfg.bev_w, self.cfg.embed_dims))
        return self._decode(bev, *self.learned_queries(bev.shape[0]))

    def decode_queries(self, bev, query, query_pos, reference_points, self_attn_mask=None):
        """A given query set through decode's layers, refinement and head: bev (B, Q, C); query, query_pos (B, Nt, C);
        reference_points (B, Nt, 3) in (0, 1); self_attn_mask (B, Nt, Nt) bool, True = blocked, or None -> decode's
        outputs over the Nt queries. GT-QI (Eq. 5) decodes [learned ‖ GT] here (train.CLIPBEVFormer.forward)."""
        C = self.cfg.embed_dims
        _check_tensor('bev', bev, 3, (None, self.cfg.bev_h * self.cfg.bev_w, C))
        B = bev.shape[0]
        _check_tensor('query', query, 3, (B, None, C))
        Nt = query.shape[1]
        _check_tensor('query_pos', query_pos, 3, (B, Nt, C))
        _check_tensor('reference_points', reference_points, 3, (B, Nt, 3))
        if self_attn_mask is not None:
            _check_tensor('self_attn_mask', self_attn_mask, 3, (B, Nt, Nt), kind='bool')
        return self._decode(bev, query, query_pos, reference_points, self_attn_mask)

    def _decode(self, bev, query, query_pos, reference_points, mask=None):
        dtype = self.query_embedding.weight.dtype
        mask = mask if mask is not None and bool(mask.any()) else None  # no mask: the very ops of official BEVFormer
        return self.decoder(query.to(dtype), query_pos.to(dtype), reference_points.to(dtype), bev, self.reg_branches,
                            self.cls_branches, mask)

    def forward(self, img, lidar2img, can_bus, prev_bev=None, prev_exists=None):
        """One frame: encode + decode -> dict(bev (B, Q, C), cls_logits (Ld, B, Nq, K), box_code (Ld, B, Nq, 10))."""
        bev = self.encode(img, lidar2img, can_bus, prev_bev, prev_exists)
        return dict(bev=bev, **self._decode(bev, *self.learned_queries(bev.shape[0])))

    @torch.no_grad()
    def history_bev(self, imgs, lidar2imgs, can_buses, exists):
        """The training queue's history (BF obtain_history_bev): its last frame's BEV (B, Q, C), None if T' = 0.
        imgs (B, T', N, 3, H, W), lidar2imgs (B, T', N, 4, 4), can_buses (B, T', 18), exists (B, T') bool; in eval
        mode, no grad (the mode restored after); frame i > 0 aligned to frame i-1 where exists[:, i]."""
        _check_tensor('imgs', imgs, 6)
        B, Tp = imgs.shape[:2]
        _check_tensor('lidar2imgs', lidar2imgs, 5, (B, Tp, imgs.shape[2], 4, 4))
        _check_tensor('can_buses', can_buses, 3, (B, Tp, 18))
        _check_tensor('exists', exists, 2, (B, Tp), kind='bool')
        if Tp == 0:
            return None
        was_training = self.training
        self.eval()
        try:
            feats = [f.view(B, Tp, *f.shape[1:]) for f in self.extract_feats(imgs.flatten(0, 1))]  # one pass
            prev = None
            for i in range(Tp):
                prev = self._encode_feats([f[:, i] for f in feats], lidar2imgs[:, i], can_buses[:, i],
                                          imgs.shape[-2:], prev, None if prev is None else exists[:, i])
        finally:
            self.train(was_training)
        return prev

    # ---- NMS-free decoding (DESIGN.md O19) ----

    @torch.no_grad()
    def get_bboxes(self, cls_logits, box_code):
        """Decoder outputs (Ld, B, Nt, K), (Ld, B, Nt, 10), Nt >= Nq -> list over B of dict(boxes (n, 9), scores (n,),
        labels (n,)): the last layer's first Nq (learned) queries through top_k_decode and results_in_range."""
        cfg, Nq = self.cfg, self.cfg.num_query
        _check_tensor('cls_logits', cls_logits, 4, (None, None, None, cfg.num_classes))
        _check_tensor('box_code', box_code, 4, tuple(cls_logits.shape[:3]) + (10,))
        if cls_logits.shape[2] < Nq:
            raise ValueError(f'cls_logits must hold at least the {Nq} learned queries, got {cls_logits.shape[2]}')
        return results_in_range(*top_k_decode(cls_logits[-1, :, :Nq], box_code[-1, :, :Nq], cfg.max_num))


#### Parameter count (DESIGN.md O24) and command line ####


def random_inputs(cfg, batch_size=1, img_size=None, dtype=torch.float32, generator=None):
    """Random (img (B, N, 3, H, W), lidar2img (B, N, 4, 4), can_bus (B, 18)) of a config's shapes, for shapes and
    timing: a ring of N cameras 1.5 m up looking outward (focal W/2, ≈ 90°), 1 m forward motion, Δyaw 2°."""
    (H, W), N = img_size or cfg.img_size, cfg.num_cams
    img = torch.randn(batch_size, N, 3, H, W, generator=generator, dtype=dtype)
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    mats = []
    for a in (2 * math.pi * n / N + math.pi / 2 for n in range(N)):  # camera n looks out at yaw a: its axes
        c, s = math.cos(a), math.sin(a)                                 # (x right, y down, z forward) in lidar
        mats.append(K @ torch.tensor([[s, -c, 0, 0], [0, 0, -1, 1.5], [c, s, 0, 0], [0, 0, 0, 1]], dtype=torch.float64))
    lidar2img = torch.stack(mats)[None].expand(batch_size, N, 4, 4).to(dtype).clone()
    can_bus = torch.zeros(batch_size, 18, dtype=dtype)
    can_bus[:, 0], can_bus[:, 1] = math.cos(0.3), math.sin(0.3)
    can_bus[:, 3], can_bus[:, 6] = math.cos(0.15), math.sin(0.15)
    can_bus[:, 9], can_bus[:, 13], can_bus[:, 16], can_bus[:, 17] = 9.8, 2.0, 0.3, 2.0
    return img, lidar2img, can_bus


def main(argv=None):
    """python bevformer.py [--preset NAME] [--key=value ...]: build, one random forward, print the sizes."""
    p = Parser(prog='bevformer.py', description='Build a BEVFormer preset, run one random frame, print its sizes.',
               epilog='Any BEVFormerConfig field can be set with --key=value (type-checked).')
    p.add_argument('--preset', default='tiny', choices=sorted(PRESETS), help='model preset (default tiny)')
    args, rest = p.parse_known_args(argv)
    try:
        if any(not t.startswith('--') or '=' not in t for t in rest):
            raise ValueError(f'unexpected argument {next(t for t in rest if not t.startswith("--") or "=" not in t)!r}')
        cfg = get_config(args.preset, **{k: literal(v) for k, _, v in (t[2:].partition('=') for t in rest)})
    except (ValueError, TypeError) as e:
        print(f'bevformer.py: error: {e}', file=sys.stderr)
        return 2
    model = BEVFormer(cfg).eval()  # random weights: no seed needed, sizes only
    parts = collections.Counter()  # top-level part -> parameters, in definition order (frozen ones included)
    for name, p in model.named_parameters():
        parts[name.split('.')[0]] += p.numel()
    print(f'preset {args.preset}: {cfg}\n' + '\n'.join(f'  {part:<22s} {n:>12,d}' for part, n in parts.items())
          + f'\ntrainable parameters: {sum(p.numel() for p in model.parameters() if p.requires_grad):,d}')
    img, lidar2img, can_bus = random_inputs(cfg)
    with torch.no_grad():
        feats, out = model.extract_feats(img), model(img, lidar2img, can_bus)
    shapes = {'img': img, **{f'feature level {k}': f for k, f in enumerate(feats)}, **out,
              **{f'decoded {k}': v for k, v in model.get_bboxes(out['cls_logits'], out['box_code'])[0].items()}}
    print('  '.join(f'{k} {tuple(v.shape)}' for k, v in shapes.items()))
    print(f'total parameters: {sum(p.numel() for p in model.parameters())}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
