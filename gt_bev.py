"""GT-BEV (CLIP-BEVFormer §3.2): align each GT object's pooled BEV feature with its encoded ground truth.

    β_i = GTEnc(c_i, p_i)                                              Eq. (2)
    α_i = Pool(Crop(z_bev, p_i))                                       Eq. (3)
    M = λ · norm(α) ⊗ norm(β)ᵀ,  L_GT-BEV = (CE(M, I) + CE(Mᵀ, I)) / 2   Eq. (4)

Training only: nothing here is part of the inference model (bevformer.BEVFormer). No public code exists;
every choice below the paper's text is a project decision (spec/clip_bevformer.md §5, items 1–3).

Shape legend: B batch, C BEV width, H, W BEV rows (lidar y) / columns (lidar x), N GT instances of the whole
batch, G_b those of sample b, K classes, S = grid² footprint samples per box.
Boxes (N, 9) = (cx, cy, cz, w, l, h, yaw, vx, vy), lidar frame, devkit convention: l along
e_l = (cos yaw, sin yaw), w along e_w = (−sin yaw, cos yaw).
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def _check_pc_range(pc_range):
    if len(pc_range) != 6 or not all(pc_range[i + 3] > pc_range[i] for i in range(3)):
        raise ValueError(f'pc_range must be (x_min, y_min, z_min, x_max, y_max, z_max), got {pc_range}')
    return tuple(float(v) for v in pc_range)


def _check_boxes(boxes, min_dims, name='boxes'):
    if not isinstance(boxes, torch.Tensor) or boxes.dim() != 2 or boxes.shape[1] < min_dims \
            or not boxes.is_floating_point():
        raise ValueError(f'{name} must be a float tensor of shape (N, >={min_dims}), got '
                         f'{getattr(boxes, "shape", type(boxes).__name__)}')


#### GT encoder, Eq. (2) ####


def digit_features(labels, boxes, num_classes, pc_range):
    """The "digit" GT format: (N,), (N, ≥7) -> (N, K + 8) = one-hot class ‖ normalized box.

    Normalized box (project decision 1): cx, cy, cz scaled to [0, 1] by pc_range; log w, log l, log h;
    sin yaw, cos yaw. Velocity is not an input, so GT queries cannot copy it.
    """
    x0, y0, z0, x1, y1, z1 = pc_range
    cx, cy, cz, w, l, h, yaw = boxes[:, :7].unbind(-1)
    box = torch.stack([(cx - x0) / (x1 - x0), (cy - y0) / (y1 - y0), (cz - z0) / (z1 - z0),
                       w.log(), l.log(), h.log(), yaw.sin(), yaw.cos()], -1)                   # (N, 8)
    return torch.cat([F.one_hot(labels, num_classes).to(box.dtype), box], -1)                  # (N, K + 8)


class GTEncoder(nn.Module):
    """GTEnc of Eq. (2), the paper's MLP on the digit format: Linear(K+8 → C) → ReLU → Linear(C → C).

    The seam for other encoders: GTBEV accepts any module with forward(labels (N,), boxes (N, 9)) -> (N, C);
    a frozen text model for the 'semantic'/'scene' formats (paper §4.5) would build its sentences from the
    same raw (labels, boxes) and end in a trainable projection to C.
    """

    def __init__(self, num_classes=10, embed_dims=256, pc_range=PC_RANGE):
        super().__init__()
        self.num_classes, self.embed_dims, self.pc_range = num_classes, embed_dims, _check_pc_range(pc_range)
        self.mlp = nn.Sequential(nn.Linear(num_classes + 8, embed_dims), nn.ReLU(inplace=True),
                                 nn.Linear(embed_dims, embed_dims))

    def forward(self, labels, boxes):
        """labels (N,) int, boxes (N, 9) -> β (N, C)."""
        _check_boxes(boxes, 7)
        if not isinstance(labels, torch.Tensor) or labels.shape != boxes.shape[:1] or labels.is_floating_point():
            raise ValueError(f'labels must be an integer tensor of shape ({boxes.shape[0]},), got '
                             f'{getattr(labels, "shape", type(labels).__name__)}')
        if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= self.num_classes):
            raise ValueError(f'labels must lie in [0, {self.num_classes})')
        x = digit_features(labels, boxes, self.num_classes, self.pc_range).to(self.mlp[0].weight.dtype)
        return self.mlp(x)


#### Crop and pool, Eq. (3) ####


def footprint_points(boxes, grid=4):
    """(N, ≥7) boxes -> (N, grid², 2) lidar (x, y) points spread uniformly inside each rotated footprint.

    p = c + u·l·e_l + v·w·e_w, u, v ∈ {(k + ½)/grid − ½} (project decision 2).
    """
    u = (torch.arange(grid, dtype=boxes.dtype, device=boxes.device) + 0.5) / grid - 0.5          # (grid,)
    uu, vv = torch.meshgrid(u, u, indexing='ij')
    uu, vv = uu.reshape(1, -1), vv.reshape(1, -1)                                                 # (1, S)
    cx, cy, w, l, yaw = boxes[:, 0:1], boxes[:, 1:2], boxes[:, 3:4], boxes[:, 4:5], boxes[:, 6:7]
    cos, sin = yaw.cos(), yaw.sin()
    a, b = uu * l, vv * w                                                                        # (N, S)
    return torch.stack([cx + a * cos - b * sin, cy + a * sin + b * cos], -1)                     # (N, S, 2)


def box_pool(bev, boxes, batch_index, pc_range=PC_RANGE, grid=4):
    """α = Pool(Crop(z_bev, p)), Eq. (3): bev (B, C, H, W), boxes (N, ≥7), batch_index (N,) -> α (N, C).

    Each box reads grid × grid bilinear samples inside its rotated footprint (grid_sample, align_corners=False,
    zero padding) from its own sample's map and averages them; a box smaller than a cell still reads its
    footprint, a box off the map reads zeros. Row ↔ lidar y, column ↔ lidar x: grid = (2·x_n − 1, 2·y_n − 1).
    """
    if not isinstance(bev, torch.Tensor) or bev.dim() != 4:
        raise ValueError(f'bev must be a tensor of shape (B, C, H, W), got {getattr(bev, "shape", type(bev).__name__)}')
    _check_boxes(boxes, 7)
    B, C = bev.shape[:2]
    N = boxes.shape[0]
    if not isinstance(batch_index, torch.Tensor) or batch_index.shape != (N,) or batch_index.is_floating_point():
        raise ValueError(f'batch_index must be an integer tensor of shape ({N},), got '
                         f'{getattr(batch_index, "shape", type(batch_index).__name__)}')
    if N and (int(batch_index.min()) < 0 or int(batch_index.max()) >= B):
        raise ValueError(f'batch_index must lie in [0, {B})')
    if not isinstance(grid, int) or grid < 1:
        raise ValueError(f'grid must be a positive int, got {grid!r}')
    x0, y0, _, x1, y1, _ = _check_pc_range(pc_range)

    pts = footprint_points(boxes.to(bev.dtype), grid)                                             # (N, S, 2)
    norm = torch.stack([(pts[..., 0] - x0) / (x1 - x0), (pts[..., 1] - y0) / (y1 - y0)], -1)
    loc = 2 * norm - 1                                                                            # (N, S, 2)
    alpha = bev.new_zeros(N, C)
    for b in range(B):  # B is small; each sample's boxes read only that sample's map
        sel = (batch_index == b).nonzero().squeeze(1)
        if sel.numel() == 0:
            continue
        read = F.grid_sample(bev[b:b + 1], loc[sel][None], mode='bilinear', padding_mode='zeros',
                             align_corners=False)                                                # (1, C, n, S)
        alpha = alpha.index_copy(0, sel, read[0].mean(-1).t())                                   # (n, C)
    return alpha


#### Contrastive loss, Eq. (4) ####


def contrastive_loss(alpha, beta, logit_scale):
    """Eq. (4): M = exp(s).clamp(max=100) · norm(α) @ norm(β)ᵀ; (CE(M, I) + CE(Mᵀ, I)) / 2 -> scalar.

    alpha, beta (N, C); logit_scale s a scalar tensor (CLIP's learnable log temperature). Row i of α and β is
    the same GT instance, every other row of the batch is a negative. Fewer than two rows have no negative:
    the loss is 0, still connected to the graph so that backward is uniform.
    """
    if not isinstance(alpha, torch.Tensor) or alpha.dim() != 2:
        raise ValueError(f'alpha must be a tensor of shape (N, C), got {getattr(alpha, "shape", type(alpha).__name__)}')
    if not isinstance(beta, torch.Tensor) or beta.shape != alpha.shape:
        raise ValueError(f'beta must have the shape of alpha {tuple(alpha.shape)}, got '
                         f'{getattr(beta, "shape", type(beta).__name__)}')
    if not isinstance(logit_scale, torch.Tensor) or logit_scale.numel() != 1:
        raise ValueError('logit_scale must be a one-element tensor')
    s = logit_scale.reshape(())
    if alpha.shape[0] < 2:
        return 0 * (alpha.sum() + beta.sum() + s)
    logits = s.exp().clamp(max=100) * F.normalize(alpha, dim=-1) @ F.normalize(beta, dim=-1).t()  # (N, N)
    target = torch.arange(alpha.shape[0], device=alpha.device)
    return (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target)) / 2


#### GT-BEV module ####


class GTBEV(nn.Module):
    """The GT-BEV training module: the GT encoder (Eq. 2) and the learnable logit scale λ = exp(s) (Eq. 4).

    s starts at log(1 / 0.07) as in CLIP. `encode` flattens the batch's GT lists (also feeding GT-QI);
    `loss` crops/pools the BEV map (Eq. 3) and contrasts over every GT instance of the batch (Eq. 4).
    """

    def __init__(self, num_classes=10, embed_dims=256, pc_range=PC_RANGE, grid=4, encoder=None):
        super().__init__()
        self.pc_range, self.grid = _check_pc_range(pc_range), grid
        self.encoder = encoder if encoder is not None else GTEncoder(num_classes, embed_dims, pc_range)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def encode(self, gt_labels, gt_boxes):
        """Lists of B (G_b,) / (G_b, 9) -> (β (N, C), batch_index (N,), boxes_cat (N, 9), labels_cat (N,)).

        Instances keep list order: sample 0's GT first, each sample in its own order.
        """
        if not isinstance(gt_labels, (list, tuple)) or not isinstance(gt_boxes, (list, tuple)) \
                or len(gt_labels) != len(gt_boxes) or len(gt_labels) == 0:
            raise ValueError('gt_labels and gt_boxes must be non-empty lists of equal length (one entry per sample)')
        for b, (lab, box) in enumerate(zip(gt_labels, gt_boxes)):
            _check_boxes(box, 9, name=f'gt_boxes[{b}]')
            if not isinstance(lab, torch.Tensor) or lab.shape != box.shape[:1]:
                raise ValueError(f'gt_labels[{b}] must have shape ({box.shape[0]},), got '
                                 f'{getattr(lab, "shape", type(lab).__name__)}')
        labels_cat = torch.cat(list(gt_labels)).long()
        boxes_cat = torch.cat(list(gt_boxes))
        batch_index = torch.cat([torch.full((len(lab),), b, dtype=torch.int64, device=lab.device)
                                 for b, lab in enumerate(gt_labels)])
        return self.encoder(labels_cat, boxes_cat), batch_index, boxes_cat, labels_cat

    def loss(self, bev_map, boxes_cat, batch_index, beta):
        """L_GT-BEV over all GT of the batch: bev_map (B, C, H, W) -> scalar (key 'loss_gt_bev' in train.py)."""
        alpha = box_pool(bev_map, boxes_cat, batch_index, self.pc_range, self.grid)
        return contrastive_loss(alpha, beta, self.logit_scale)
