"""nuScenes detection metrics, re-implemented (not the official evaluation server).

This section: the shared constants and the frame conversions (lidar-frame boxes <-> global-frame
result/GT dicts) that scenes.py and train.py use. The metric code follows below.

Shape legend: N boxes. Boxes in the LIDAR_TOP frame are (N, 9) = (cx, cy, cz, w, l, h, yaw, vx, vy):
cz the geometric centre, (w, l, h) in the devkit order with l along the heading, yaw of the length axis
from lidar +x, counter-clockwise, (vx, vy) the absolute velocity in lidar axes. Quaternions are
(w, x, y, z) Hamilton quaternions. Transforms are 4x4 homogeneous matrices named A2B (maps A to B).
"""
import math

import numpy as np

# ---------------------------------------------------------------------------------------------------
# Constants (nuscenes-devkit 1.2.0, detection_cvpr_2019)

# Label index order of BEVFormer / mmdet3d (the project's class order).
CLASS_NAMES = ('car', 'truck', 'construction_vehicle', 'bus', 'trailer',
               'barrier', 'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone')
# class_range of detection_cvpr_2019, in its key order (the devkit's evaluation and output order).
CLASS_RANGE = {'car': 50.0, 'truck': 50.0, 'bus': 50.0, 'trailer': 50.0, 'construction_vehicle': 50.0,
               'pedestrian': 40.0, 'motorcycle': 40.0, 'bicycle': 40.0, 'traffic_cone': 30.0, 'barrier': 30.0}
ATTRIBUTE_NAMES = ('pedestrian.moving', 'pedestrian.sitting_lying_down', 'pedestrian.standing',
                   'cycle.with_rider', 'cycle.without_rider', 'vehicle.moving', 'vehicle.parked',
                   'vehicle.stopped')
VEHICLES = ('car', 'truck', 'bus', 'trailer', 'construction_vehicle')
CYCLES = ('motorcycle', 'bicycle')
# Attributes a GT box of each class may carry ('' = none).
CLASS_ATTRIBUTES = {
    **{c: ('vehicle.moving', 'vehicle.parked', 'vehicle.stopped') for c in VEHICLES},
    **{c: ('cycle.with_rider', 'cycle.without_rider') for c in CYCLES},
    'pedestrian': ('pedestrian.moving', 'pedestrian.standing', 'pedestrian.sitting_lying_down'),
    'barrier': (), 'traffic_cone': (),
}
# Long-tail classes (the rare ones of the paper's Table 2, each <= 1.7 % of the instances).
LONG_TAIL = ('construction_vehicle', 'bus', 'motorcycle', 'bicycle', 'trailer')

# ---------------------------------------------------------------------------------------------------
# Quaternions and transforms


def quat_multiply(a, b):
    """Hamilton product a ⊗ b of (..., 4) quaternions (w, x, y, z)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_to_matrix(q):
    """(..., 4) quaternions (normalized first) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R):
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quat(yaw):
    """(...,) yaw about +z -> (..., 4) quaternions (cos yaw/2, 0, 0, sin yaw/2)."""
    yaw = np.asarray(yaw, np.float64)
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], -1)


def quaternion_yaw(q):
    """(..., 4) quaternions -> (...,) yaw of R(q)·(1, 0, 0) from +x, CCW (devkit quaternion_yaw).

    atan2(2(wz + xy), w² + x² − y² − z²): independent of the scale and sign of q; 0 for q = 0.
    """
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), w * w + x * x - y * y - z * z)


def transform_matrix(translation, rotation):
    """translation (3,) + quaternion (4,) -> the 4x4 transform [R t; 0 1]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation)
    T[:3, 3] = np.asarray(translation, np.float64)
    return T


# ---------------------------------------------------------------------------------------------------
# Lidar-frame boxes <-> global-frame boxes (nuscenes.md §1.4: what devkit Box.rotate/translate do)


def boxes_to_global(boxes, lidar2ego, ego2global):
    """Lidar-frame boxes (N, 9) -> dict of global-frame arrays.

    translation (N, 3) = T_l2g·c; size (N, 3) = (w, l, h); rotation (N, 4) = q(R_e2g·R_l2e) ⊗ q_yaw;
    velocity (N, 2) = first two components of R_l2g·(vx, vy, 0).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 9)
    l2g = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = l2g[:3, :3]
    vel3 = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], 1)
    return {
        'translation': boxes[:, :3] @ R.T + l2g[:3, 3],
        'size': boxes[:, 3:6].copy(),
        'rotation': quat_multiply(matrix_to_quat(R)[None], yaw_to_quat(boxes[:, 6])),
        'velocity': (vel3 @ R.T)[:, :2],
    }


def boxes_from_global(translation, size, rotation, velocity, lidar2ego, ego2global):
    """Global-frame boxes (the inverse of boxes_to_global) -> lidar-frame boxes (N, 9).

    yaw = quaternion_yaw(q_l2g⁻¹ ⊗ q); velocity = xy of R_l2g⁻¹·(vx, vy, 0). Exact inverse for boxes
    exported by boxes_to_global, except the velocity's vertical component, which export drops.
    """
    t = np.asarray(translation, np.float64).reshape(-1, 3)
    q = np.asarray(rotation, np.float64).reshape(-1, 4)
    v = np.asarray(velocity, np.float64).reshape(-1, 2)
    l2g = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = l2g[:3, :3]
    q_g2l = matrix_to_quat(R) * np.array([1.0, -1.0, -1.0, -1.0])
    vel3 = np.concatenate([v, np.zeros((len(v), 1))], 1)
    out = np.zeros((len(t), 9))
    out[:, :3] = (t - l2g[:3, 3]) @ R
    out[:, 3:6] = np.asarray(size, np.float64).reshape(-1, 3)
    out[:, 6] = quaternion_yaw(quat_multiply(q_g2l[None], q))
    out[:, 7:9] = (vel3 @ R)[:, :2]
    return out


def default_attribute(name, velocity):
    """The attribute of a prediction from its class and velocity (mmdet3d NuScenesDataset rule).

    Speed = |(vx, vy)| > 0.2 m/s (strict) means moving.
    """
    moving = math.hypot(float(velocity[0]), float(velocity[1])) > 0.2
    if name in ('car', 'truck', 'trailer', 'construction_vehicle'):
        return 'vehicle.moving' if moving else 'vehicle.parked'
    if name == 'bus':
        return 'vehicle.moving' if moving else 'vehicle.stopped'
    if name == 'pedestrian':
        return 'pedestrian.moving' if moving else 'pedestrian.standing'
    if name in CYCLES:
        return 'cycle.with_rider' if moving else 'cycle.without_rider'
    return ''


def _box_dicts(boxes, lidar2ego, ego2global):
    g = boxes_to_global(boxes, lidar2ego, ego2global)
    return [{'translation': g['translation'][i].tolist(), 'size': g['size'][i].tolist(),
             'rotation': g['rotation'][i].tolist(), 'velocity': g['velocity'][i].tolist()}
            for i in range(len(g['size']))]


def result_boxes(sample_token, boxes, scores, labels, lidar2ego, ego2global, attributes=None):
    """One sample's predictions -> the official results list (global frame).

    boxes (N, 9) lidar frame; scores (N,) in [0, 1]; labels (N,) indices into CLASS_NAMES;
    attributes: N names, or None for the default attribute rule on the exported velocity.
    """
    out = []
    for i, d in enumerate(_box_dicts(boxes, lidar2ego, ego2global)):
        name = CLASS_NAMES[int(labels[i])]
        attr = attributes[i] if attributes is not None else default_attribute(name, d['velocity'])
        out.append({'sample_token': sample_token, **d, 'detection_name': name,
                    'detection_score': float(scores[i]), 'attribute_name': attr})
    return out


def gt_entry(boxes, labels, attributes, num_pts, lidar2ego, ego2global):
    """One sample's GT -> {"ego_translation", "boxes": [...]} of the evaluator's GT format."""
    ego_translation = np.asarray(ego2global, np.float64)[:3, 3].tolist()
    out = []
    for i, d in enumerate(_box_dicts(boxes, lidar2ego, ego2global)):
        box = {**d, 'detection_name': CLASS_NAMES[int(labels[i])], 'attribute_name': attributes[i]}
        if num_pts is not None:
            box['num_pts'] = int(num_pts[i])
        out.append(box)
    return {'ego_translation': ego_translation, 'boxes': out}
