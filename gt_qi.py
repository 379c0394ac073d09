"""GT-QI (CLIP-BEVFormer paper, Sec. 3.3): GT queries decoded beside the learned queries, without information leakage.

    q_gt = β,  q'_gt = Dec(q_gt),  q_gt^pred = Head(q'_gt),  L_GT-QI = L_perc(q_gt^pred, y)      Eq. (5)

The GT queries go through the same decoder layers, refinement and head as the learned queries, in one pass
with them over [learned ‖ GT] (BEVFormer.decode_queries; train.CLIPBEVFormer.forward): "executed in a parallel
manner, preventing information leakage". The self-attention mask build_self_attn_mask keeps the two sets apart
(learned ↔ GT blocked both ways) and lets a GT query attend only the valid GT queries of its own sample
(build_gt_self_attn_mask). Every other decoder op acts per query (DESIGN.md O14), so the learned rows equal
BEVFormer's own decode(bev) up to rounding: the GT flow changes nothing the learned queries see. Training
only: the positional projection lives here, never in the inference model. Project decisions: DESIGN.md S, U, V.

Shape legend: B batch, C width, N GT instances of the batch, G the largest per-sample count (padded slots
beyond a sample's count), Nq learned queries, Nt = Nq + G decoder queries, Ld decoder layers, K classes.
"""
import torch
import torch.nn as nn

from bevformer import _check_tensor, to_unit
from gt_bev import _check_pc_range
from matcher import detection_losses
from utils import PC_RANGE

#### GT queries ####


REFERENCES = ('learned', 'centre')  # GTQueries(reference=), TrainConfig.gt_qi_reference


class GTQueries(nn.Module):
    """GT queries from β through the learned queries' processes and modules (Eq. 5: q_gt = β): content β,
    positional part pos_proj(β) (a learned query's embedding carries both, 2C wide; β is C wide, so one
    Linear makes the second half), reference point the model's own reference layer on that positional part
    (reference='learned', the paper: BEVFormer.query_reference, passed in) or the normalized GT centre
    ('centre', DESIGN.md S).

    Slot i of sample b holds sample b's i-th GT (list order); slots beyond a sample's count are padding
    (zero content and position, valid = False; 'centre' puts their reference at the map centre).
    """

    def __init__(self, embed_dims=256, pc_range=PC_RANGE, reference='learned', eps=1e-5):
        super().__init__()
        if reference not in REFERENCES:
            raise ValueError(f'reference must be {" or ".join(map(repr, REFERENCES))}, got {reference!r}')
        self.pc_range, self.reference, self.eps = _check_pc_range(pc_range), reference, eps
        self.pos_proj = nn.Linear(embed_dims, embed_dims)  # training-only: not in the inference model

    def forward(self, beta, batch_index, boxes_cat, batch_size, query_reference=None):
        """β (N, C), batch_index (N,) in [0, B), boxes_cat (N, ≥3), batch_size B, as GTBEV.encode returns them
        (checked there); query_reference: the model's (query_pos (B, G, C) -> (B, G, 3)), needed for 'learned'
        -> dict(query (B, G, C), query_pos (B, G, C), reference_points (B, G, 3) inside (0, 1), valid (B, G) bool)."""
        if self.reference == 'learned' and query_reference is None:
            raise ValueError("query_reference (BEVFormer.query_reference) is needed for reference='learned'")
        (N, C), B, dev = beta.shape, batch_size, beta.device
        batch_index = batch_index.to(dev, torch.int64)

        # slot of each instance = how many earlier instances belong to the same sample
        onehot = nn.functional.one_hot(batch_index, B)                                            # (N, B)
        slot = ((onehot.cumsum(0) - 1) * onehot).sum(-1)                                          # (N,)
        counts = onehot.sum(0)                                                                    # (B,)
        G = int(counts.max()) if N else 0

        query = beta.new_zeros(B, G, C).index_put((batch_index, slot), beta)
        query_pos = beta.new_zeros(B, G, C).index_put((batch_index, slot), self.pos_proj(beta))
        if self.reference == 'learned':
            reference_points = query_reference(query_pos)
        else:
            ref = to_unit(boxes_cat[:, :3].to(beta.dtype), self.pc_range).clamp(self.eps, 1 - self.eps)  # (N, 3)
            reference_points = beta.new_full((B, G, 3), 0.5).index_put((batch_index, slot), ref)
        valid = torch.arange(G, device=dev)[None, :] < counts.to(dev)[:, None]                    # (B, G)
        return dict(query=query, query_pos=query_pos, reference_points=reference_points, valid=valid)


#### Self-attention masks ####


def build_gt_self_attn_mask(valid):
    """valid (B, G) -> (B, G, G) bool, True = blocked (torch MHA convention): the GT queries' own decoder pass.

    Allowed: GT → GT of the same sample, both valid; a padded slot → itself only (so its softmax row is never
    empty and never NaN). The decoder repeats it per head (repeat_interleave(nH, 0)) for nn.MultiheadAttention.
    """
    G, dev = valid.shape[1], valid.device
    pair = valid[:, :, None] & valid[:, None, :]                                                  # (B, G, G)
    self_pad = torch.eye(G, dtype=torch.bool, device=dev)[None] & ~valid[:, :, None]              # (B, G, G)
    return ~(pair | self_pad)


def build_self_attn_mask(num_query, valid):
    """(Nq, valid (B, G)) -> (B, Nt, Nt) bool, True = blocked, Nt = Nq + G: the one pass over [learned ‖ GT].

    Allowed learned → learned and, among the GT queries, build_gt_self_attn_mask; blocked learned ↔ GT both ways.
    """
    B, G = valid.shape
    Nt, dev = num_query + G, valid.device
    allowed = torch.zeros(B, Nt, Nt, dtype=torch.bool, device=dev)
    allowed[:, :num_query, :num_query] = True
    allowed[:, num_query:, num_query:] = ~build_gt_self_attn_mask(valid)
    return ~allowed


def split_outputs(out, num_query):
    """Decoder/head outputs over [learned ‖ GT] -> (learned dict, GT dict), split along the query axis (dim 2).

    out: dict of (Ld, B, Nt, ...) tensors: cls_logits (Ld, B, Nt, K), box_code (Ld, B, Nt, 10).
    """
    learned, gt = {}, {}
    for k, v in out.items():
        if v.shape[2] < num_query:
            raise ValueError(f'out[{k!r}] has Nt = {v.shape[2]} queries, fewer than num_query = {num_query}')
        learned[k], gt[k] = v[:, :, :num_query], v[:, :, num_query:]
    return learned, gt


#### GT-QI loss, Eq. (5) ####


def gt_qi_loss(gt_out, gt_labels, gt_boxes_code, valid, num_norm=None, prefix='gt_qi.', **loss_kwargs):
    """L_GT-QI of Eq. (5): L_perc on every decoder layer with the fixed assignment GT query i ↔ GT i.

    gt_out: dict(cls_logits (Ld, B, G, K), box_code (Ld, B, G, 10)) from BEVFormer.decode_queries; gt_labels /
    gt_boxes_code: lists of B (G_b,) / (G_b, 10) in the box code; valid (B, G) from GTQueries. No matching;
    padded slots weigh 0; normalized by the number of GT queries (num_norm, default max(#valid, 1)).
    Keys: 'gt_qi.loss_cls', 'gt_qi.loss_bbox', 'gt_qi.d0.loss_cls', ... (with the default prefix).
    loss_kwargs (weight_cls, weight_bbox, alpha, gamma, code_weights) go to matcher.detection_losses,
    so that L_GT-QI uses the very L_perc of the learned queries.
    """
    _check_tensor('valid', valid, 2, kind='bool')
    B, G = valid.shape
    _check_tensor("gt_out['cls_logits']", gt_out['cls_logits'], 4, (None, B, G, None))  # the rest: detection_losses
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
