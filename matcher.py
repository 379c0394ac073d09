"""Hungarian matching and the perception loss L_perc of the paper's Eq. (1), as BEVFormer does them.

    q_pred = Match(Head(q'_dec), y),   L = L_perc(q_pred, y)          Eq. (1)

Match is fundamentalvision/BEVFormer projects/mmdet3d_plugin/core/bbox/assigners/hungarian_assigner_3d.py
HungarianAssigner3D (mmdet FocalLossCost + BBox3DL1Cost, scipy linear_sum_assignment); L_perc is
BEVFormerHead.loss_single / loss (sigmoid focal classification + weighted L1 on the box code, every decoder
layer, all layers weighted equally). GT-QI (gt_qi.py, Eq. 5) reuses the same loss with a fixed assignment,
which is why the assignment is an argument of the loss and not computed inside it.

Shape legend (as in bevformer.py): Ld decoder layers, B batch, Nq queries (learned, or GT queries for GT-QI),
K classes, G (G_b) GT boxes (of sample b).
Box code (..., 10) = (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy), centres in metres
(bevformer.encode_boxes). Predictions and GT targets are both given in this code.
"""
import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from bevformer import CODE_WEIGHTS, _check_tensor

#### Input check of the public entry points (the matcher, perception_loss, detection_losses) ####


def _check_inputs(cls_logits, box_preds, gt_labels, gt_boxes, batched):
    """cls_logits (B, Nq, K) / (Nq, K) float, box_preds of the same (B, Nq) / (Nq,) with 10 code entries; GT of
    each sample: labels (G,) integer in [0, K), boxes (G, 10); batched: lists of B, else one sample's tensors."""
    lead = (None,) * (2 if batched else 1)
    _check_tensor('cls_logits', cls_logits, len(lead) + 1, lead + (None,), kind='float')
    _check_tensor('box_preds', box_preds, cls_logits.dim(), tuple(cls_logits.shape[:-1]) + (10,), kind='float')
    if batched:
        for name, v in (('gt_labels', gt_labels), ('gt_boxes', gt_boxes)):
            if not isinstance(v, (list, tuple)) or len(v) != len(cls_logits):
                raise ValueError(f'{name} must be a list of {len(cls_logits)} tensors (one per sample), got '
                                 f'{len(v) if isinstance(v, (list, tuple)) else type(v).__name__}')
    K = cls_logits.shape[-1]
    for b, (labels, boxes) in enumerate(zip(gt_labels, gt_boxes) if batched else [(gt_labels, gt_boxes)]):
        tag = f'[{b}]' if batched else ''
        _check_tensor(f'gt_labels{tag}', labels, 1, kind='int')
        _check_tensor(f'gt_boxes{tag}', boxes, 2, (labels.shape[0], 10))
        if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= K):
            raise ValueError(f'gt_labels{tag} must lie in [0, {K}), got values in [{int(labels.min())}, '
                             f'{int(labels.max())}]')


def _check_indices(indices, batch_size, num_query, gt_labels, query_valid):
    if not isinstance(indices, (list, tuple)) or len(indices) != batch_size:
        raise ValueError(f'indices must be a list of {batch_size} (pred_idx, gt_idx) pairs, got '
                         f'{len(indices) if isinstance(indices, (list, tuple)) else type(indices).__name__}')
    for b, pair in enumerate(indices):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ValueError(f'indices[{b}] must be a (pred_idx, gt_idx) pair')
        p, g = pair
        if p.dim() != 1 or p.shape != g.shape:
            raise ValueError(f'indices[{b}]: pred_idx and gt_idx must be 1-d of equal length, got '
                             f'{tuple(p.shape)} and {tuple(g.shape)}')
        if p.numel() == 0:
            continue
        G = gt_labels[b].shape[0]
        if int(p.min()) < 0 or int(p.max()) >= num_query or int(g.min()) < 0 or int(g.max()) >= G:
            raise ValueError(f'indices[{b}] out of range (Nq = {num_query}, G = {G})')
        if query_valid is not None and not bool(query_valid[b, p.to(query_valid.device)].all()):
            raise ValueError(f'indices[{b}] selects a query that query_valid marks invalid')


#### Matching cost (HungarianAssigner3D) ####


def focal_cost(cls_logits, gt_labels, alpha=0.25, gamma=2.0, eps=1e-12):
    """(Nq, K) logits, (G,) labels -> (Nq, G) classification cost (mmdet FocalLossCost, before its weight).

    p = σ(x); pos = −log(p + eps)·α·(1 − p)^γ; neg = −log(1 − p + eps)·(1 − α)·p^γ; cost = pos − neg at each
    GT's class.
    """
    p = cls_logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, gt_labels] - neg[:, gt_labels]


class HungarianMatcher:
    """One-to-one assignment of queries to GT boxes (DETR-style; BEVFormer HungarianAssigner3D).

    cost = cost_class · FocalLossCost(cls_logits, gt_labels) + cost_bbox · L1(box_preds[:, :8], gt_boxes[:, :8])
    (velocity excluded from the cost; the IoU cost of the official config has weight 0 and is not built).
    Returns (pred_idx, gt_idx), int64 tensors of length min(Nq, G) on the logits' device: query pred_idx[k] is
    matched to GT gt_idx[k]; pred_idx is increasing. Every other query is background.
    """

    def __init__(self, cost_class=2.0, cost_bbox=0.25, alpha=0.25, gamma=2.0):
        self.cost_class, self.cost_bbox, self.alpha, self.gamma = cost_class, cost_bbox, alpha, gamma

    @torch.no_grad()
    def cost(self, cls_logits, box_preds, gt_labels, gt_boxes):
        """(Nq, K), (Nq, 10), (G,), (G, 10) -> (Nq, G) matching cost."""
        c_cls = focal_cost(cls_logits, gt_labels, self.alpha, self.gamma)
        c_box = torch.cdist(box_preds[:, :8], gt_boxes[:, :8].to(box_preds.dtype), p=1)
        return self.cost_class * c_cls + self.cost_bbox * c_box

    @staticmethod
    def _assign(cost, device, what):
        """(Nq, G) cost on the CPU -> (pred_idx, gt_idx) by scipy's linear_sum_assignment."""
        if cost.shape[1] == 0 or cost.shape[0] == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=device)
            return empty, empty.clone()
        c = cost.numpy()
        if not np.isfinite(c).all():
            raise ValueError(f'{what} give a non-finite matching cost (NaN/inf in cls_logits or box_preds)')
        rows, cols = linear_sum_assignment(c)
        return (torch.as_tensor(rows, dtype=torch.int64, device=device),
                torch.as_tensor(cols, dtype=torch.int64, device=device))

    @torch.no_grad()
    def __call__(self, cls_logits, box_preds, gt_labels, gt_boxes):
        _check_inputs(cls_logits, box_preds, gt_labels, gt_boxes, batched=False)
        cost = self.cost(cls_logits, box_preds, gt_labels, gt_boxes)
        return self._assign(cost.float().cpu(), cls_logits.device, 'cls_logits/box_preds')

    @torch.no_grad()
    def match_batch(self, cls_logits, box_preds, gt_labels, gt_boxes):
        """(B, Nq, K), (B, Nq, 10), lists of B (G_b,) / (G_b, 10) -> list of B (pred_idx, gt_idx).

        One cost over all queries × all GT of the batch, one copy to the CPU, then one assignment per sample
        on its diagonal block (DETR models/matcher.py); identical to calling the matcher per sample.
        """
        _check_inputs(cls_logits, box_preds, gt_labels, gt_boxes, batched=True)
        B, Nq, K = cls_logits.shape
        sizes = [int(t.shape[0]) for t in gt_labels]
        if sum(sizes) == 0:
            return [self._assign(torch.zeros(Nq, 0), cls_logits.device, '') for _ in range(B)]
        labels = torch.cat([t.to(cls_logits.device) for t in gt_labels])
        boxes = torch.cat([t.to(box_preds.device) for t in gt_boxes])
        cost = self.cost(cls_logits.flatten(0, 1), box_preds.flatten(0, 1), labels, boxes)  # (B·Nq, ΣG)
        cost = cost.float().cpu().view(B, Nq, -1).split(sizes, dim=-1)  # B chunks (B, Nq, G_b); keep block b of chunk b
        return [self._assign(c[b], cls_logits.device, f'sample {b}: cls_logits/box_preds')
                for b, c in enumerate(cost)]


#### Perception loss (BEVFormerHead.loss_single) ####


def sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0):
    """Element-wise sigmoid focal loss (mmdet py_sigmoid_focal_loss, reduction='none').

    pt = (1 − p)·t + p·(1 − t);  loss = BCE(x, t) · (α·t + (1 − α)·(1 − t)) · pt^γ.
    """
    p = logits.sigmoid()
    pt = (1 - p) * targets + p * (1 - targets)
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * pt.pow(gamma)
    return F.binary_cross_entropy_with_logits(logits, targets, reduction='none') * weight


def perception_loss(cls_logits, box_preds, gt_labels, gt_boxes, indices, num_norm=None, query_valid=None,
                    weight_cls=2.0, weight_bbox=0.25, alpha=0.25, gamma=2.0, code_weights=CODE_WEIGHTS):
    """L_perc of Eq. (1) for one decoder layer, given the assignment -> {'loss_cls', 'loss_bbox', ...}.

    cls_logits (B, Nq, K), box_preds (B, Nq, 10); gt_labels / gt_boxes lists of B (G_b,) / (G_b, 10) code;
    indices list of B (pred_idx, gt_idx); query_valid (B, Nq) bool or None (False rows contribute nothing).
    - loss_cls = weight_cls · Σ_{valid q, c} focal(q, c) / n: matched queries target their GT's one-hot
      class, every other valid query is background (all-zero target).
    - loss_bbox = weight_bbox · Σ_{matched q} Σ_d code_weights[d]·|pred − target|_d / n.
      Matched rows only (official: background rows leave through the isfinite filter on log 0); like the
      official filter, a matched GT whose code is not finite (e.g. a zero size) is left out of the L1.
    - n = max(num_norm, 1), num_norm defaulting to the number of matched queries (official cls_avg_factor and
      num_total_pos, which train.py replaces by the DDP-averaged count).
    Deviation: no nan_to_num on the losses (official does it), so a diverging run is caught by train.py.
    """
    _check_inputs(cls_logits, box_preds, gt_labels, gt_boxes, batched=True)
    B, Nq, K = cls_logits.shape
    if query_valid is not None:
        _check_tensor('query_valid', query_valid, 2, (B, Nq), kind='bool')
    _check_indices(indices, B, Nq, gt_labels, query_valid)
    dev = cls_logits.device

    # flat positions of the matched queries in (B·Nq) and their targets
    rows = torch.cat([p.to(dev) + b * Nq for b, (p, _) in enumerate(indices)])                    # (M,)
    labels = torch.cat([gt_labels[b].to(dev)[g.to(dev)] for b, (_, g) in enumerate(indices)])   # (M,)
    targets = torch.cat([gt_boxes[b].to(box_preds)[g.to(dev)] for b, (_, g) in enumerate(indices)])  # (M, 10)
    num_matched = rows.numel()
    n = float(num_matched) if num_norm is None else num_norm
    n = torch.clamp(torch.as_tensor(n, dtype=cls_logits.dtype, device=dev), min=1.0)

    # classification: one-hot at matched rows, zeros (background) elsewhere
    onehot = torch.zeros(B * Nq, K, dtype=cls_logits.dtype, device=dev)
    onehot[rows, labels] = 1.0
    focal = sigmoid_focal_loss(cls_logits.reshape(B * Nq, K), onehot, alpha, gamma)              # (B·Nq, K)
    if query_valid is not None:
        focal = torch.where(query_valid.reshape(B * Nq, 1), focal, focal.new_zeros(()))
    loss_cls = weight_cls * focal.sum() / n

    # regression: matched rows with a finite target code
    keep = torch.isfinite(targets).all(-1)                                                       # (M,)
    w = torch.as_tensor(code_weights, dtype=box_preds.dtype, device=dev)
    l1 = (box_preds.reshape(B * Nq, 10)[rows[keep]] - targets[keep]).abs()                       # (M', 10)
    return {'loss_cls': loss_cls, 'loss_bbox': weight_bbox * (l1 * w).sum() / n}


def detection_losses(all_cls, all_box, gt_labels, gt_boxes, matcher=None, indices=None, num_norm=None,
                     query_valid=None, prefix='', **loss_kwargs):
    """L_perc on every decoder layer, summed with equal weights by the caller (BEVFormerHead.loss).

    all_cls (Ld, B, Nq, K), all_box (Ld, B, Nq, 10). Either `indices` (one fixed assignment for all layers, as
    GT-QI uses) or a `matcher` (matched again on every layer, as BEVFormer does; default HungarianMatcher()).
    Keys: f'{prefix}loss_cls', f'{prefix}loss_bbox' for the last layer and f'{prefix}d{i}.loss_cls',
    f'{prefix}d{i}.loss_bbox' for layers i = 0..Ld-2 (mmdet DETRHead naming). loss_kwargs go to perception_loss.
    """
    _check_tensor('all_cls', all_cls, 4)
    _check_tensor('all_box', all_box, 4, tuple(all_cls.shape[:-1]) + (10,))
    if matcher is not None and indices is not None:
        raise ValueError('give either matcher or indices, not both')
    if indices is None and matcher is None:
        matcher = HungarianMatcher()
    Ld = all_cls.shape[0]
    losses = {}
    for i in range(Ld):
        idx = indices if indices is not None else matcher.match_batch(all_cls[i].detach(), all_box[i].detach(),
                                                                      gt_labels, gt_boxes)
        terms = perception_loss(all_cls[i], all_box[i], gt_labels, gt_boxes, idx, num_norm=num_norm,
                                query_valid=query_valid, **loss_kwargs)
        tag = prefix if i == Ld - 1 else f'{prefix}d{i}.'
        losses.update({tag + k: v for k, v in terms.items()})
    return losses
