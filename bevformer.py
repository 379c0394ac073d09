"""BEVFormer in one file (being written: this section holds the box coder that every module shares).

Shape legend: N boxes. Boxes (..., 9) = (cx, cy, cz, w, l, h, yaw, vx, vy) in the LIDAR_TOP frame
(devkit convention); box code (..., 10) = (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy).
"""
import torch

#### Box coder ####


def encode_boxes(boxes):
    """(..., 9) boxes -> (..., 10) code (BEVFormer normalize_bbox; centres stay in metres)."""
    cx, cy, cz, w, l, h, yaw, vx, vy = boxes.unbind(-1)
    return torch.stack([cx, cy, w.log(), l.log(), cz, h.log(), yaw.sin(), yaw.cos(), vx, vy], -1)


def decode_boxes(code):
    """(..., 10) code -> (..., 9) boxes (BEVFormer denormalize_bbox: yaw = atan2(sin, cos))."""
    cx, cy, lw, ll, cz, lh, s, c, vx, vy = code.unbind(-1)
    return torch.stack([cx, cy, cz, lw.exp(), ll.exp(), lh.exp(), torch.atan2(s, c), vx, vy], -1)
