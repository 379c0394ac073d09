"""The CPU preset's motion head: what `python train.py --tiny` adds to BEVFormer's box head, and why.

Why it exists. With BEVFormer's own head and loss no CPU-sized run learns motion: after 2400 steps every
object comes out at about 0 m/s (mAVE > 1, so the velocity term of NDS is 0), and a time-reversal probe finds
the velocity output blind to the history frame (TUNING.md V1-V3). The history BEV does carry the motion; the
head's path from it to the velocity and the L1 loss (the static majority pins the output at its median, 0)
do not find it in that budget. This head, plugged into bevformer.py's one seam (`BEVFormer(cfg,
extension=VelocityHead)`), gives that path; the paper presets and the official weights never use it.

Per decoder layer, for each query's predicted box (its geometry detached; DESIGN.md: Velocity head):
  1. the BEV velocity read: Linear(C, 2) of the mean of K×K bilinear BEV reads inside the box;
  2. the motion read: Linear(2·K²·C, 3) of the K×K reads, kept apart, of the current BEV and of the previous
     BEV aligned as TSA sees it (rotated, read at + shift), over the box grown by MARGIN m on every side ->
     (a, b) along / across the box's heading, added to the velocity, and a moving logit g;
  3. the velocity gate: g says "does it move?" (trained by BCE against |v_GT| >= GATE, on the motion features
     detached, so its loss leaves the BEV alone), the velocity says "how fast?" (trained on moving GT only);
     in eval mode the velocity is 0 where g <= 0.
The head works in code units v / SCALE with a Huber loss of δ = HUBER on them; the box code it writes for
BEVFormer's decoding is in m/s. The losses: per decoder layer, the matched queries' velocity terms and
loss_moving through matcher.py's seam (`VelocityLoss`); the GT queries' alike (GT-QI); and `read_loss`, the
last layer's reads at every GT box ('loss_vel_read', 'loss_moving_read', weight READ_WEIGHT).
Diagnostics: `moving_speed` (how fast matched moving objects are predicted) and `velocity_by_class`.
Each constant was measured on the tiny run (TUNING.md V-rows); none is a config field, since one preset uses it.

Shape legend: B batch, C width, H, W BEV rows / columns, n boxes, Nt decoder queries, S = K² reads of a box,
Ld decoder layers. Boxes (..., ≥7) = (cx, cy, cz, w, l, h, yaw, ...) in the lidar frame.
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bevformer import decode_boxes
from gt_bev import pool_footprints, read_footprints
from nuscenes_metrics import CLASS_NAMES, NAN_ERRORS, STATIC_SPEED

SCALE = 5.0        # the head's velocity unit: its outputs and losses see (vx, vy) / SCALE
HUBER = 1.0        # δ of the Huber loss on the velocity code (the mean for small errors, not L1's median)
GRID = 4           # K: K×K bilinear reads inside a box
MARGIN = 3.0       # m: the motion read's box grown on every side (where the object stood one frame ago)
GATE = 1.0         # m/s: the gate's target is |v_GT| >= GATE
READ_WEIGHT = 0.25  # weight of read_loss's two terms in Eq. (6)'s sum (a detection loss: baseline alike)
READ_TERMS = ('loss_vel_read', 'loss_moving_read')


def motion_features(boxes, bev_map, prev_map, shift, pc_range):
    """The motion read's input for boxes (B, n, ≥7): [current ‖ previous] K×K reads kept apart over the box
    grown by MARGIN on every side -> (B, n, 2C·S); the previous BEV is read at + shift (B, 2), as TSA reads it."""
    grown = torch.cat([boxes[..., :3], boxes[..., 3:5] + 2 * MARGIN, boxes[..., 5:]], -1)
    x = torch.cat([read_footprints(bev_map, grown, pc_range, GRID),
                   read_footprints(prev_map, grown, pc_range, GRID, shift)], 1)                             # (B, 2C, n, S)
    return x.transpose(1, 2).flatten(2)                                                          # (B, n, 2C·S)


def is_moving(code_velocity):
    """The gate's target: (M, 2) velocity codes -> (M,) bool, |v| >= GATE (both in code units)."""
    return code_velocity.norm(dim=-1) >= GATE / SCALE


def moving_bce(logits, code_velocity):
    """The gate's loss, element-wise: BCE(logit, is_moving(target code)). logits (M,) -> (M,)."""
    return F.binary_cross_entropy_with_logits(logits, is_moving(code_velocity).to(logits), reduction='none')


def huber(err):
    """Element-wise Huber of δ = HUBER on velocity-code errors."""
    return F.huber_loss(err, torch.zeros_like(err), reduction='none', delta=HUBER)


class VelocityHead(nn.Module):
    """The seam's module (bevformer.BEVFormer(cfg, extension=VelocityHead)): the two reads of each decoder layer,
    zero-initialized, so that at initialization the outputs are BEVFormer's own."""

    def __init__(self, cfg):
        super().__init__()
        C, Ld, S = cfg.embed_dims, cfg.num_decoder_layers, GRID * GRID
        self.pc_range = cfg.pc_range
        self.vel_branches = nn.ModuleList(nn.Linear(C, 2) for _ in range(Ld))              # read 1
        self.motion_branches = nn.ModuleList(nn.Linear(2 * C * S, 3) for _ in range(Ld))   # read 2 -> (a, b, g)
        for lin in [*self.vel_branches, *self.motion_branches]:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def context(self, model, bev, can_bus, prev_bev=None, prev_exists=None):
        """What the motion read needs of a frame: (prev_map (B, C, H, W), shift (B, 2)), the previous BEV aligned
        as TSA sees it (rotated; read at + shift). A sample without history reads its own current BEV there with
        no shift (no displacement). Never a gradient path (the history comes from the no-grad history pass)."""
        can_bus = can_bus.to(bev.device)
        cur = bev.detach()
        shift = model.ego_shift(can_bus).to(bev.dtype)
        if prev_bev is None:
            return model.bev_map(cur), torch.zeros_like(shift)
        prev = model.rotate_prev(prev_bev.to(bev.dtype), can_bus).detach()
        if prev_exists is not None:
            keep = prev_exists.to(bev.device)
            prev, shift = torch.where(keep[:, None, None], prev, cur), shift * keep[:, None].to(shift)
        return model.bev_map(prev), shift

    def read(self, layer, boxes, bev_map, context):
        """Layer `layer`'s reads for boxes (B, n, ≥7) (pass them detached) in bev_map (B, C, H, W) -> (velocity
        code (B, n, 2) to add to the head's, moving logit (B, n)). a·e_l + b·e_w turns the motion read into the
        lidar frame."""
        prev_map, shift = context
        v = self.vel_branches[layer](pool_footprints(bev_map, boxes, self.pc_range, GRID))      # (B, n, 2)
        x = motion_features(boxes, bev_map, prev_map, shift, self.pc_range)
        branch = self.motion_branches[layer]
        out = branch(x)                                                                          # (B, n, 3)
        a, b = out[..., 0], out[..., 1]
        g = branch(x.detach())[..., 2]  # the gate reads the features detached: its BCE leaves the BEV alone
        cos, sin = boxes[..., 6].cos(), boxes[..., 6].sin()
        return v + torch.stack([a * cos - b * sin, a * sin + b * cos], -1), g

    def forward(self, layer, code, bev_map, context):
        """The seam's call per decoder layer: code (B, Nt, 10) of BEVFormer's head (velocity raw, code units)
        -> (code with the velocity in m/s, extras dict(velocity_code (B, Nt, 2), moving_logits (B, Nt))).
        velocity_code is what the losses see (ungated); in eval mode the code's velocity is 0 where g <= 0."""
        v, g = self.read(layer, decode_boxes(code.detach()), bev_map, context)
        v = code[..., 8:] + v
        extras = dict(velocity_code=v, moving_logits=g)
        if not self.training:  # moving or not (g), then how fast (v)
            v = torch.where(g.unsqueeze(-1) > 0, v, v.new_zeros(()))
        return torch.cat([code[..., :8], v * SCALE], -1), extras

    def read_loss(self, bev_map, gt_boxes, context, num_norm=None):
        """The last layer's reads applied at every GT box (B lists of (G_b, 9)) -> {'loss_vel_read':
        Σ_GT Σ_{x,y} Huber(read − v/SCALE)·moving / n, 'loss_moving_read': Σ_GT moving_bce / n}, n as in L_perc:
        the BEV itself should carry each object's motion where the head reads it."""
        prev_map, shift = context
        Ld = len(self.vel_branches)
        reads = [self.read(Ld - 1, boxes[None].to(bev_map), bev_map[b:b + 1], (prev_map[b:b + 1], shift[b:b + 1]))
                 for b, boxes in enumerate(gt_boxes)]
        read = torch.cat([v[0] for v, _ in reads])                                              # (ΣG, 2)
        target = torch.cat(gt_boxes)[:, 7:9].to(read) / SCALE                                  # (ΣG, 2)
        n = torch.clamp(torch.as_tensor(float(len(read)) if num_norm is None else num_norm, dtype=read.dtype), min=1.0)
        moving = is_moving(target)[:, None].to(read)
        logit = torch.cat([g[0] for _, g in reads])                                              # (ΣG,)
        return {'loss_vel_read': (huber(read - target) * moving).sum() / n,
                'loss_moving_read': moving_bce(logit, target).sum() / n}


class VelocityLoss:
    """matcher.py's seam for a decoder pass's outputs (dict with velocity_code (Ld, B, Nq, 2) and moving_logits
    (Ld, B, Nq)): called per layer on the matched rows, it replaces the velocity entries of L_perc's L1 by the
    Huber of the velocity code on moving GT only and adds 'loss_moving' = Σ moving_bce / n (weight 1)."""

    def __init__(self, out):
        self.code, self.logits = out['velocity_code'], out['moving_logits']

    def __call__(self, layer, rows, targets, rho, n):
        """rows (M,) flat (B·Nq) indices of the matched queries, targets (M, 10) their GT codes (m/s), rho (M, 10)
        L1's element-wise terms -> (rho with columns 8, 9 replaced, {'loss_moving': scalar})."""
        target = targets[:, 8:10] / SCALE
        code = self.code[layer].reshape(-1, 2)[rows]
        rho_v = huber(code - target) * is_moving(target)[:, None].to(code)
        logit = self.logits[layer].reshape(-1)[rows]
        return torch.cat([rho[:, :8], rho_v], 1), {'loss_moving': moving_bce(logit, target).sum() / n}


#### Diagnostics: do moving objects get their speed? (not devkit metrics) ####

MOVING_SPEED = 1.0  # m/s: a GT at least this fast counts as moving; one at most STATIC_SPEED as static


def _gt_boxes(entry):
    return entry['boxes'] if isinstance(entry, dict) else entry


def centre_matches(gt_boxes, dets, dist=2.0):
    """The devkit's greedy rule at one threshold, for one sample and class: the predictions `dets` in descending
    score each take the nearest GT of `gt_boxes` not yet taken within `dist` m (centre distance in x, y) ->
    [(index in dets, index in gt_boxes)] (official box dicts)."""
    if not gt_boxes:
        return []
    g_xy = np.array([b['translation'][:2] for b in gt_boxes], np.float64)
    taken = np.zeros(len(gt_boxes), bool)
    pairs = []
    for i in sorted(range(len(dets)), key=lambda i: -dets[i]['detection_score']):
        gap = np.hypot(*(g_xy - np.asarray(dets[i]['translation'][:2])).T)
        gap[taken] = np.inf
        k = int(np.argmin(gap))
        if gap[k] < dist:
            taken[k] = True
            pairs.append((i, k))
    return pairs


def moving_speed(gt, results, name='car', moving=MOVING_SPEED, dist=2.0):
    """How fast the detector thinks matched moving objects go.

    gt: {token: {'boxes': [...]}} (or {token: [...]}), results: {token: [...]} (or {'results': ...}), both in the
    official box dicts. Per sample, predictions of class `name` take GT of that class by centre_matches (the
    devkit's greedy rule at its 2 m TP threshold). Over the matched GT with speed >= `moving` m/s -> dict(n,
    gt_speed, pred_speed: medians in m/s, ratio: median |v_pred| / |v_gt|, aligned: share with a positive cosine
    between v_pred and v_gt); NaN if n = 0;
    over the matched GT with speed <= STATIC_SPEED: static_n, static_speed (the median predicted speed), and
    static_moving (the share predicted faster than STATIC_SPEED, i.e. given a moving attribute); and of the
    moving ones, stopped (the share predicted at most STATIC_SPEED: the gate's misses) and passed_ratio
    (the median ratio over the others).
    """
    results = results.get('results', results) if isinstance(results, dict) else results
    ratios, gts, preds, cosines, still = [], [], [], [], []
    for token, entry in gt.items():
        boxes = [b for b in _gt_boxes(entry) if b['detection_name'] == name]
        dets = [d for d in results.get(token, []) if d['detection_name'] == name]
        for i, k in centre_matches(boxes, dets, dist):
            g_v = np.asarray(boxes[k]['velocity'][:2], np.float64)
            speed = float(np.hypot(*g_v))
            v = np.asarray(dets[i]['velocity'][:2], np.float64)
            if speed <= STATIC_SPEED:
                still.append(float(np.hypot(*v)))
            if not speed >= moving:  # NaN velocity (annotated once) is neither
                continue
            gts.append(speed)
            preds.append(float(np.hypot(*v)))
            ratios.append(preds[-1] / speed)
            cosines.append(float(v @ g_v) / (speed * max(preds[-1], 1e-12)))
    out = dict(name=name, moving=moving, n=len(ratios), static_n=len(still),
               static_speed=float(np.median(still)) if still else math.nan,
               static_moving=float(np.mean(np.array(still) > STATIC_SPEED)) if still else math.nan)
    if not ratios:
        return dict(out, gt_speed=math.nan, pred_speed=math.nan, ratio=math.nan, aligned=math.nan, stopped=math.nan,
                    passed_ratio=math.nan)
    passed = [r for r, p in zip(ratios, preds) if p > STATIC_SPEED]
    return dict(out, gt_speed=float(np.median(gts)), pred_speed=float(np.median(preds)),
                ratio=float(np.median(ratios)), aligned=float(np.mean(np.array(cosines) > 0)),
                stopped=1.0 - len(passed) / len(ratios), passed_ratio=float(np.median(passed)) if passed else math.nan)


def velocity_by_class(metrics, gt, results):
    """Where mAVE comes from: {class: dict(ave=the devkit's AVE of the class, **moving_speed(gt, results, class))}
    for the classes that have a velocity error (all but barrier and traffic_cone)."""
    return {c: dict(ave=metrics['label_tp_errors'][c]['vel_err'], **moving_speed(gt, results, c))
            for c in CLASS_NAMES if 'vel_err' not in NAN_ERRORS.get(c, ())}


def format_velocity_by_class(rows):
    """velocity_by_class as a table: AVE, then the matched moving GT (n, median GT speed, median ratio, share
    predicted static) and the matched static GT (n, share predicted moving)."""
    lines = [f'{"velocity by class":21s} {"AVE":>5s} | {"moving n":>8s} {"GT m/s":>6s} {"ratio":>5s} {"static":>6s} '
             f'| {"static n":>8s} {"moving":>6s}']
    for c, r in rows.items():
        lines.append(f'{c:21s} {r["ave"]:5.2f} | {r["n"]:8d} {r["gt_speed"]:6.2f} {r["ratio"]:5.2f} {r["stopped"]:6.2f} '
                     f'| {r["static_n"]:8d} {r["static_moving"]:6.2f}')
    return '\n'.join(lines)


def format_moving_speed(r):
    return (f'moving {r["name"]} (matched, >= {r["moving"]:g} m/s): n {r["n"]}, median speed GT {r["gt_speed"]:.2f} '
            f'm/s, predicted {r["pred_speed"]:.2f} m/s, median ratio {r["ratio"]:.3f}, direction right '
            f'{r["aligned"]:.3f}, {r["stopped"]:.3f} predicted static, the rest at {r["passed_ratio"]:.3f}; static '
            f'(<= {STATIC_SPEED:g} m/s): n {r["static_n"]}, predicted {r["static_speed"]:.2f} m/s, '
            f'{r["static_moving"]:.3f} of them moving')
