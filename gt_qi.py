"""GT-QI (CLIP-BEVFormer §3.3): GT queries decoded beside the learned queries, without information leakage.

    q_gt = β,  q'_gt = Dec(q_gt),  q_gt^pred = Head(q'_gt),  L_GT-QI = L_perc(q_gt^pred, y)      Eq. (5)

The GT queries go through the same decoder layers, refinement and head as the learned queries, in one pass
over [learned ‖ GT]; a block self-attention mask keeps the two sets apart ("executed in a parallel manner,
preventing information leakage"). Every other decoder op acts per query (spec/bevformer.md §11), so the learned
queries' outputs equal those of a decode without GT queries. Training only: the positional projection lives
here, never in the inference model. Project decisions: spec/clip_bevformer.md §5 item 4.

Shape legend: B batch, C width, N GT instances of the batch, G the largest per-sample count (padded slots
beyond a sample's count), Nq learned queries, T = Nq + G, L decoder layers, K classes.
"""
import torch
import torch.nn as nn

from gt_bev import PC_RANGE, _check_pc_range
from matcher import detection_losses

#### GT queries ####


class GTQueries(nn.Module):
    """GT queries from β: content = β, positional part = pos_proj(β), reference point = normalized GT centre.

    Slot i of sample b holds sample b's i-th GT (list order); slots beyond a sample's count are padding
    (zero content and position, reference point at the map centre, valid = False).
    """

    def __init__(self, embed_dims=256, pc_range=PC_RANGE, eps=1e-5):
        super().__init__()
        self.pc_range, self.eps = _check_pc_range(pc_range), eps
        self.pos_proj = nn.Linear(embed_dims, embed_dims)  # training-only: not in the inference model

    def forward(self, beta, batch_index, boxes_cat, batch_size):
        """β (N, C), batch_index (N,), boxes_cat (N, ≥3), batch_size B -> dict(query (B, G, C),
        query_pos (B, G, C), reference_points (B, G, 3) inside (0, 1), valid (B, G) bool)."""
        if not isinstance(beta, torch.Tensor) or beta.dim() != 2:
            raise ValueError(f'beta must be a tensor of shape (N, C), got {getattr(beta, "shape", type(beta).__name__)}')
        N, C = beta.shape
        if not isinstance(batch_index, torch.Tensor) or batch_index.shape != (N,) or batch_index.is_floating_point():
            raise ValueError(f'batch_index must be an integer tensor of shape ({N},), got '
                             f'{getattr(batch_index, "shape", type(batch_index).__name__)}')
        if not isinstance(boxes_cat, torch.Tensor) or boxes_cat.dim() != 2 or boxes_cat.shape[0] != N \
                or boxes_cat.shape[1] < 3:
            raise ValueError(f'boxes_cat must be a tensor of shape ({N}, >=3), got '
                             f'{getattr(boxes_cat, "shape", type(boxes_cat).__name__)}')
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f'batch_size must be a positive int, got {batch_size!r}')
        if N and (int(batch_index.min()) < 0 or int(batch_index.max()) >= batch_size):
            raise ValueError(f'batch_index must lie in [0, {batch_size})')
        B, dev = batch_size, beta.device
        batch_index = batch_index.to(dev, torch.int64)

        # slot of each instance = how many earlier instances belong to the same sample
        onehot = nn.functional.one_hot(batch_index, B)                                            # (N, B)
        slot = ((onehot.cumsum(0) - 1) * onehot).sum(-1)                                          # (N,)
        counts = onehot.sum(0)                                                                    # (B,)
        G = int(counts.max()) if N else 0

        x0, y0, z0, x1, y1, z1 = self.pc_range
        lo = torch.tensor([x0, y0, z0], dtype=beta.dtype, device=dev)
        size = torch.tensor([x1 - x0, y1 - y0, z1 - z0], dtype=beta.dtype, device=dev)
        ref = ((boxes_cat[:, :3].to(beta.dtype) - lo) / size).clamp(self.eps, 1 - self.eps)     # (N, 3)

        query = beta.new_zeros(B, G, C).index_put((batch_index, slot), beta)
        query_pos = beta.new_zeros(B, G, C).index_put((batch_index, slot), self.pos_proj(beta))
        reference_points = beta.new_full((B, G, 3), 0.5).index_put((batch_index, slot), ref)
        valid = torch.arange(G, device=dev)[None, :] < counts.to(dev)[:, None]                    # (B, G)
        return dict(query=query, query_pos=query_pos, reference_points=reference_points, valid=valid)


#### Block self-attention mask ####


def build_self_attn_mask(num_query, valid):
    """(Nq, valid (B, G)) -> (B, T, T) bool, True = blocked (torch MHA convention), T = Nq + G.

    Allowed: learned → learned; GT → GT of the same sample, both valid; a padded slot → itself only (so its
    softmax row is never empty and never NaN). Blocked: learned ↔ GT both ways, and every padded column for
    every other row. The decoder repeats it per head (repeat_interleave(nH, 0)) for nn.MultiheadAttention.
    """
    if not isinstance(num_query, int) or num_query < 1:
        raise ValueError(f'num_query must be a positive int, got {num_query!r}')
    if not isinstance(valid, torch.Tensor) or valid.dim() != 2 or valid.dtype != torch.bool:
        raise ValueError(f'valid must be a bool tensor of shape (B, G), got {getattr(valid, "shape", type(valid).__name__)}')
    B, G = valid.shape
    T, dev = num_query + G, valid.device
    allowed = torch.zeros(B, T, T, dtype=torch.bool, device=dev)
    allowed[:, :num_query, :num_query] = True
    pair = valid[:, :, None] & valid[:, None, :]                                                  # (B, G, G)
    self_pad = torch.eye(G, dtype=torch.bool, device=dev)[None] & ~valid[:, :, None]              # (B, G, G)
    allowed[:, num_query:, num_query:] = pair | self_pad
    return ~allowed


def split_outputs(out, num_query):
    """Decoder/head outputs over [learned ‖ GT] -> (learned dict, GT dict), split along the query axis (dim 2).

    out: dict of (L, B, T, ...) tensors, e.g. cls_logits (L, B, T, K) and box_code (L, B, T, 10).
    """
    if not isinstance(out, dict) or not out:
        raise ValueError('out must be a non-empty dict of (L, B, T, ...) tensors')
    learned, gt = {}, {}
    for k, v in out.items():
        if not isinstance(v, torch.Tensor) or v.dim() < 3 or v.shape[2] < num_query:
            raise ValueError(f'out[{k!r}] must be a tensor (L, B, T, ...) with T >= num_query = {num_query}, '
                             f'got {getattr(v, "shape", type(v).__name__)}')
        learned[k], gt[k] = v[:, :, :num_query], v[:, :, num_query:]
    return learned, gt


#### GT-QI loss, Eq. (5) ####


def gt_qi_loss(gt_out, gt_labels, gt_boxes_code, valid, num_norm=None, prefix='gt_qi.', **loss_kwargs):
    """L_GT-QI of Eq. (5): L_perc on every decoder layer with the fixed assignment GT query i ↔ GT i.

    gt_out: dict(cls_logits (L, B, G, K), box_code (L, B, G, 10)) from split_outputs; gt_labels /
    gt_boxes_code: lists of B (G_b,) / (G_b, 10) in the box code; valid (B, G) from GTQueries. No matching;
    padded slots weigh 0; normalized by the number of GT queries (num_norm, default max(#valid, 1)).
    Keys: 'gt_qi.loss_cls', 'gt_qi.loss_bbox', 'gt_qi.d0.loss_cls', ... (with the default prefix).
    loss_kwargs (weight_cls, weight_bbox, alpha, gamma, code_weights) go to matcher.perception_loss, so that
    L_GT-QI uses the very L_perc of the learned queries.
    """
    if not isinstance(gt_out, dict) or 'cls_logits' not in gt_out or 'box_code' not in gt_out:
        raise ValueError("gt_out must be a dict with 'cls_logits' and 'box_code'")
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool or valid.dim() != 2:
        raise ValueError(f'valid must be a bool tensor of shape (B, G), got {getattr(valid, "shape", type(valid).__name__)}')
    B, G = valid.shape
    if gt_out['cls_logits'].shape[1:3] != (B, G):
        raise ValueError(f"gt_out['cls_logits'] must be (L, {B}, {G}, K) to match valid, got "
                         f"{tuple(gt_out['cls_logits'].shape)}")
    if not isinstance(gt_labels, (list, tuple)) or len(gt_labels) != B:
        raise ValueError(f'gt_labels must be a list of {B} tensors')
    indices = []
    for b, lab in enumerate(gt_labels):
        n = int(lab.shape[0])
        if n > G or not bool(valid[b, :n].all()) or bool(valid[b, n:].any()):
            raise ValueError(f'valid[{b}] must mark exactly the first {n} slots (len(gt_labels[{b}])) as valid')
        idx = torch.arange(n, device=valid.device)
        indices.append((idx, idx))
    if num_norm is None:
        num_norm = max(float(valid.sum()), 1.0)
    return detection_losses(gt_out['cls_logits'], gt_out['box_code'], gt_labels, gt_boxes_code, indices=indices,
                            num_norm=num_norm, query_valid=valid, prefix=prefix, **loss_kwargs)
