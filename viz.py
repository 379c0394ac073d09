"""Pictures of a run: the six cameras with their 3D boxes, the BEV, the BEV features, the training curves.

The paper shows its results as pictures too ("Visualization results on nuScenes validation set": the surround
cameras with the boxes drawn in, and the BEV, ground truth against BEVFormer against CLIP-BEVFormer). This
file draws them with matplotlib (non-interactive Agg backend) from the sample dicts of scenes.py and the
decoded predictions of bevformer.BEVFormer.get_bboxes. It holds no model code: a checkpoint is loaded through
train.py and run as evaluate.evaluate_split runs it (the val split in order, the previous BEV carried through
the scene), so a picture shows exactly what the evaluation scored.

    python viz.py --ckpt runs/tiny-clip/checkpoint.pt --sample 10 --compare runs/tiny-baseline/checkpoint.pt \
        --out runs/tiny-clip/viz         # PNGs of val sample 10: cameras, BEV, BEV features, comparison, curves
    python viz.py --ckpt runs/tiny-clip/checkpoint.pt --scene 0   # animated GIF of the BEV over val scene 0
    python viz.py --ckpt CKPT --dataroot DATAROOT --version v1.0-mini --sample 0   # on a nuScenes val split

train.py writes OUT/viz/ at the end of every run (`write_run_figures`: the curves and the first three figures
of `fixed_val_samples`; off with --no-viz); experiments.py puts the comparison figure into EXPERIMENTS.md.

Figures (one PNG each):
  cameras       FRONT_LEFT FRONT FRONT_RIGHT over BACK_LEFT BACK BACK_RIGHT; each box as its projected
                wireframe (12 edges, the front face crossed), clipped at the camera's near plane (render.NEAR),
                so a box across the image plane shows only its part in front and a box behind shows nothing.
                GT solid, predictions dashed, in the class colours of render.CLASS_COLORS.
  bev           top view in the LIDAR_TOP frame (x right, y forward): ego car, range rings, the pc_range
                square, GT footprints (filled; dotted outline = seen by no camera, num_pts = 0), predictions
                above the score threshold (dashed outline), heading lines and velocity arrows (1 s of motion).
  bev_features  what the encoder made of the scene: the first three principal components of the BEV map as
                RGB and its channel norm; for a CLIP-BEVFormer checkpoint also the GT-BEV alignment: the
                cosine similarity of every BEV cell with each GT's encoding β (Eq. (2)), the quantity that
                Eq. (4) trains, and the matrix norm(α)·norm(β)ᵀ of Eq. (4) itself (α pooled by Eq. (3)).
  losses        every term of losses.jsonl against the step, the learning rate of the schedule
                (train.lr_factor: the lr is a function of the step only) and, when a run directory holds
                several evaluations (metrics_val*.json), their NDS and mAP.
  compare       rows GT, run A, run B (cameras and BEV) for the same sample: the paper's qualitative figure.

Shape legend: N cameras (6, scenes.CAMERA_NAMES order), G boxes, E = 14 wireframe segments per box (12 edges
+ the 2 diagonals of the front face), S segments kept in one camera, (h, w) the rendered image size (padding
cut off), C BEV width, (H, W) BEV rows (lidar y) / columns (lidar x). Boxes (G, 9) = (cx, cy, cz, w, l, h,
yaw, vx, vy) in the LIDAR_TOP frame (the project convention, nuscenes_metrics.py).
"""
import io
import json
import os
import re
import sys
import time
from dataclasses import dataclass, replace

import matplotlib

matplotlib.use('Agg')  # before pyplot: files only, no display
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import patheffects  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Polygon, Rectangle  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

import bevformer  # noqa: E402
import config  # noqa: E402
import evaluate  # noqa: E402
import nuscenes_metrics as nm  # noqa: E402
import render  # noqa: E402
import scenes  # noqa: E402
import train  # noqa: E402
from gt_bev import box_pool  # noqa: E402
from utils import Parser, read_losses, write_atomic  # noqa: E402

CLASS_RGB = render.CLASS_COLORS / 255.0                                # (K, 3) in [0, 1]
# The surround layout, by camera name (scenes.CAMERA_NAMES gives the index of each).
LAYOUT = (('CAM_FRONT_LEFT', 'CAM_FRONT', 'CAM_FRONT_RIGHT'), ('CAM_BACK_LEFT', 'CAM_BACK', 'CAM_BACK_RIGHT'))
SCORE_THRESHOLD = 0.3
PANEL_INCHES = 4.8                    # most width of one camera panel: at DPI 100 a 480-pixel image maps 1:1
MIN_PANEL_INCHES = 2.4                # smaller images are shown at 1:1 down to this width
DPI = 100
BEV_BACKGROUND = (0.13, 0.13, 0.15)
RING_STEP = 10.0                      # m between range rings
EGO_SIZE = (1.8, 4.5)                 # (w, l) of the ego car drawn at the lidar origin, nominal
VELOCITY_SECONDS = 1.0                # a velocity arrow is the motion in this time
RUNNING_WINDOW = 8                    # loss curves: the running mean over this many logged points (8 × 25 steps)
MIN_SPEED = 0.2                       # m/s: slower boxes get no arrow

#### Geometry: box corners, wireframes, clipping at the near plane ####

_CORNERS = render.LOCAL_CORNERS      # (8, 3) unit box, local x along l (heading), y along w, z up
_FRONT = _CORNERS[:, 0] > 0           # the front face (+x, the heading)
_DIAGONALS = [(a, b) for a in range(8) for b in range(a + 1, 8)
              if _FRONT[a] and _FRONT[b] and (np.abs(_CORNERS[a] - _CORNERS[b]) > 0).sum() == 2]
WIRE = np.concatenate([render.EDGES, np.array(_DIAGONALS)])  # (E, 2) corner pairs: 12 edges, 2 diagonals
WIRE_FRONT = _FRONT[WIRE[:, 0]] & _FRONT[WIRE[:, 1]]          # (E,) the segments that mark the front face


def _boxes(boxes, name='boxes'):
    b = np.asarray(boxes.detach().cpu() if isinstance(boxes, torch.Tensor) else boxes, np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f'{name} must have shape (G, >=7), got {b.shape}')
    return b


def box_corners(boxes):
    """(G, >=7) lidar boxes -> (G, 8, 3) corners in the order of scenes' unit box (x along l, the heading)."""
    b = _boxes(boxes)
    local = _CORNERS[None] * b[:, None, [4, 3, 5]]                                   # (G, 8, 3): l, w, h
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x, y = c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + b[:, None, :3]


def project_wireframes(boxes, lidar2img, near=render.NEAR):
    """The wireframes of the boxes in every camera: -> list over N of (segments (S, 2, 2) pixels, box (S,),
    front (S,) bool).

    Each 3D segment is clipped at the camera's near plane (depth = near) before projection: an endpoint
    behind it moves along the segment to the plane, a segment wholly behind is dropped. Projecting a
    point behind the camera would mirror it through the centre of the image; clipping never does. Depth is
    affine in the lidar point (row 2 of lidar2img), so the clip is exact. Pixels as scenes.project_points.
    """
    corners = box_corners(boxes)                                                     # (G, 8, 3)
    a, b = corners[:, WIRE[:, 0]].reshape(-1, 3), corners[:, WIRE[:, 1]].reshape(-1, 3)  # (G·E, 3)
    l2i = np.asarray(lidar2img, np.float64)
    _, da = scenes.project_points(a, l2i)                                            # (N, G·E)
    _, db = scenes.project_points(b, l2i)
    box = np.repeat(np.arange(len(corners)), len(WIRE))
    front = np.tile(WIRE_FRONT, len(corners))
    out = []
    for c in range(len(l2i)):
        keep = (da[c] > near) | (db[c] > near)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (near - da[c]) / (db[c] - da[c])                                     # where depth = near
        ta = np.where(da[c] > near, 0.0, t)[keep, None]
        tb = np.where(db[c] > near, 1.0, t)[keep, None]
        a_c, b_c = a[keep] + ta * (b[keep] - a[keep]), a[keep] + tb * (b[keep] - a[keep])
        uv_a = scenes.project_points(a_c, l2i[c:c + 1])[0][0]
        uv_b = scenes.project_points(b_c, l2i[c:c + 1])[0][0]
        out.append((np.stack([uv_a, uv_b], 1), box[keep], front[keep]))
    return out


def footprints(boxes):
    """(G, >=7) -> (G, 4, 2) the bottom corners' (x, y), going round the box: the front edge first."""
    return box_corners(boxes)[:, [4, 6, 2, 0], :2]


#### Inputs: images, box sets ####


def camera_images(sample):
    """sample['img'] (N, 3, H, W), uint8 or normalized float -> (N, h, w, 3) uint8 without the padding."""
    img = sample.get('img')
    h, w = sample['valid_shape']
    if img is None:
        return np.full((len(scenes.CAMERAS), h, w, 3), 128, np.uint8)
    x = torch.as_tensor(img).detach().cpu()
    if x.dtype != torch.uint8:  # undo scenes.normalize_images
        mean = torch.tensor(scenes.IMG_MEAN).view(3, 1, 1)
        std = torch.tensor(scenes.IMG_STD).view(3, 1, 1)
        x = (x.float() * std + mean).round().clamp(0, 255).to(torch.uint8)
    return x[:, :, :h, :w].permute(0, 2, 3, 1).numpy()


@dataclass
class BoxSet:
    """Boxes to draw: (G, 9) lidar boxes, (G,) labels; kind 'gt' or 'pred'; scores (G,) for predictions;
    seen (G,) bool for GT (num_pts > 0: some camera sees it)."""
    boxes: np.ndarray
    labels: np.ndarray
    kind: str = 'gt'
    scores: np.ndarray = None
    seen: np.ndarray = None


def _np(x, dtype):
    return np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype)


def gt_set(sample):
    """The GT of a sample dict (gt_boxes, gt_labels, num_pts if present) as a BoxSet."""
    boxes = _boxes(sample['gt_boxes'], 'gt_boxes').reshape(-1, 9)
    labels = _np(sample['gt_labels'], np.int64).reshape(-1)
    if len(labels) != len(boxes):
        raise ValueError(f'gt_labels has {len(labels)} entries for {len(boxes)} gt_boxes')
    seen = _np(sample['num_pts'], np.int64) > 0 if 'num_pts' in sample else np.ones(len(boxes), bool)
    return BoxSet(boxes, labels, 'gt', seen=seen)


def pred_set(det, score_threshold=SCORE_THRESHOLD):
    """A get_bboxes result dict(boxes (n, 9), scores (n,), labels (n,)) -> BoxSet of scores >= threshold."""
    scores = _np(det['scores'], np.float64).reshape(-1)
    keep = scores >= score_threshold
    return BoxSet(_boxes(det['boxes']).reshape(-1, 9)[keep], _np(det['labels'], np.int64).reshape(-1)[keep],
                  'pred', scores=scores[keep])


def _check_kind(s):
    if s.kind not in ('gt', 'pred'):
        raise ValueError(f"BoxSet.kind must be 'gt' or 'pred', got {s.kind!r}")


#### Drawing: cameras, BEV ####

_HALO = [patheffects.withStroke(linewidth=3.2, foreground='black')]


def _style(kind):
    return dict(linestyles='solid' if kind == 'gt' else (0, (3, 1.5)), linewidths=1.4 if kind == 'gt' else 1.1)


def draw_camera(ax, image, lidar2img_cam, box_sets, name=''):
    """One camera panel: image (h, w, 3) uint8 and the wireframes of every set (lidar2img_cam (4, 4))."""
    h, w = image.shape[:2]
    ax.imshow(image, interpolation='nearest')  # pixel (u, v) centred at (u, v), as scenes.project_points
    for s in box_sets:
        _check_kind(s)
        show = s.seen if s.seen is not None else np.ones(len(s.boxes), bool)
        if not show.any():
            continue
        (seg, box, front), = project_wireframes(s.boxes[show], np.asarray(lidar2img_cam)[None])
        if len(seg):
            colors = CLASS_RGB[s.labels[show][box]]
            lc = LineCollection(seg, colors=colors, **_style(s.kind))
            lc.set_path_effects(_HALO)
            ax.add_collection(lc)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_label(name)
    ax.text(4, 4, name.replace('CAM_', ''), color='white', fontsize=8, va='top', ha='left',
            bbox=dict(facecolor='black', alpha=0.5, pad=1.5, linewidth=0))


def draw_cameras(fig, spec, sample, box_sets):
    """The six cameras of a sample in the surround layout, into a SubplotSpec (or the whole figure: None)."""
    images = camera_images(sample)
    l2i = _np(sample['lidar2img'], np.float64)
    grid = (fig.add_gridspec(2, 3, wspace=0.01, hspace=0.01) if spec is None
            else spec.subgridspec(2, 3, wspace=0.01, hspace=0.01))
    axes = {}
    for r, row in enumerate(LAYOUT):
        for c, name in enumerate(row):
            k = scenes.CAMERA_NAMES.index(name)
            axes[name] = ax = fig.add_subplot(grid[r, c])
            draw_camera(ax, images[k], l2i[k], box_sets, name)
    return axes


def _bev_frame(ax, pc_range, label='bev'):
    """Dark top view in the lidar frame: pc_range square, range rings, ego car, limits, label."""
    x0, y0, _, x1, y1, _ = pc_range
    ax.set_facecolor(BEV_BACKGROUND)
    r = RING_STEP
    while r < max(abs(x0), abs(x1), abs(y0), abs(y1)):
        ax.add_patch(Circle((0, 0), r, fill=False, color='0.45', lw=0.6, ls=':'))
        ax.text(r * 0.707, r * 0.707, f'{r:.0f} m', color='0.55', fontsize=6)
        r += RING_STEP
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color='0.75', lw=0.8))
    ew, el = EGO_SIZE  # the ego drives along lidar +y
    ax.add_patch(Rectangle((-ew / 2, -el / 2), ew, el, color='0.85'))
    ax.plot([0, 0], [el / 2, el / 2 + 2.5], color='0.85', lw=1)
    m = 0.04 * (x1 - x0)
    ax.set_xlim(x0 - m, x1 + m)
    ax.set_ylim(y0 - m, y1 + m)
    ax.set_aspect('equal')
    ax.set_xlabel('lidar x (m)', fontsize=7)
    ax.set_ylabel('lidar y (m), forward', fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_label(label)


def draw_boxes_bev(ax, s, fill=True):
    """Footprints of one BoxSet on a BEV axes: GT filled (dotted outline if unseen), predictions dashed;
    a heading line from the centre to the front edge and a velocity arrow per moving box."""
    _check_kind(s)
    if not len(s.boxes):
        return
    fp = footprints(s.boxes)
    colors = CLASS_RGB[s.labels]
    seen = s.seen if s.seen is not None else np.ones(len(s.boxes), bool)
    if s.kind == 'gt':
        if fill and seen.any():
            ax.add_collection(PatchCollection([Polygon(p) for p in fp[seen]], facecolors=colors[seen],
                                              edgecolors=colors[seen], alpha=0.55, lw=0.8))
        for p, c, sn in zip(fp, colors, seen):
            if not (fill and sn):
                ax.add_patch(Polygon(p, fill=False, edgecolor=c, lw=0.9, ls='-' if sn else ':'))
    else:
        for p, c in zip(fp, colors):
            ax.add_patch(Polygon(p, fill=False, edgecolor=c, lw=1.1, ls=(0, (3, 1.5))))
    centre, front = s.boxes[:, :2], fp[:, :2].mean(1)  # front-right and front-left corners: the front edge
    ax.add_collection(LineCollection(np.stack([centre, front], 1), colors=colors, linewidths=1.0))
    moving = np.hypot(s.boxes[:, 7], s.boxes[:, 8]) >= MIN_SPEED
    if moving.any():
        v = s.boxes[moving, 7:9] * VELOCITY_SECONDS
        ax.quiver(centre[moving, 0], centre[moving, 1], v[:, 0], v[:, 1], color=colors[moving], angles='xy',
                  scale_units='xy', scale=1, width=0.004, headwidth=3, headlength=4)


def draw_bev(ax, box_sets, pc_range=scenes.PC_RANGE, title=None, label='bev'):
    """The BEV panel: frame + every BoxSet (GT first)."""
    _bev_frame(ax, pc_range, label)
    for s in sorted(box_sets, key=lambda s: s.kind != 'gt'):
        draw_boxes_bev(ax, s)
    if title:
        ax.set_title(title, fontsize=8)


def _legend(fig, box_sets, score_threshold, ncol=7):
    labels = sorted({int(k) for s in box_sets for k in s.labels})
    handles = [Patch(color=CLASS_RGB[k], label=nm.CLASS_NAMES[k]) for k in labels]
    kinds = {s.kind for s in box_sets}
    if 'gt' in kinds:
        handles.append(Line2D([], [], color='0.2', lw=1.4, label='GT'))
    if 'pred' in kinds:
        handles.append(Line2D([], [], color='0.2', lw=1.1, ls=(0, (3, 1.5)),
                              label=f'prediction (score ≥ {score_threshold:g})'))
    if handles:
        fig.legend(handles=handles, loc='lower center', ncol=min(len(handles), ncol), fontsize=7, frameon=False)


#### Figures ####


def _image_aspect(sample):
    h, w = sample['valid_shape']
    return h / w


def cameras_figure(sample, box_sets, title='', score_threshold=SCORE_THRESHOLD):
    """The six cameras with the wireframes of every set -> matplotlib Figure (axes labelled by camera)."""
    pw = min(PANEL_INCHES, max(MIN_PANEL_INCHES, sample['valid_shape'][1] / DPI))
    ph = pw * _image_aspect(sample)
    fig = plt.figure(figsize=(3 * pw, 2 * ph + 0.7), dpi=DPI)
    spec = fig.add_gridspec(1, 1, left=0, right=1, bottom=0.45 / (2 * ph + 0.7), top=1 - 0.25 / (2 * ph + 0.7))
    draw_cameras(fig, spec[0], sample, box_sets)
    fig.suptitle(title, fontsize=9, y=1 - 0.02 / (2 * ph + 0.7), va='top')
    _legend(fig, box_sets, score_threshold)
    return fig


def bev_figure(box_sets, pc_range=scenes.PC_RANGE, title='', score_threshold=SCORE_THRESHOLD):
    """The BEV with every set -> Figure (the BEV axes is labelled 'bev')."""
    fig = plt.figure(figsize=(6.4, 7.0), dpi=DPI)
    ax = fig.add_axes((0.1, 0.12, 0.86, 0.8))
    draw_bev(ax, box_sets, pc_range, title)
    _legend(fig, box_sets, score_threshold, ncol=4)
    return fig


def bev_pca_rgb(bev_map):
    """(C, H, W) -> (H, W, 3) in [0, 1]: the first three principal components of the cells' features, each
    stretched between its 1st and 99th percentile (component signs are arbitrary)."""
    x = torch.as_tensor(bev_map).detach().cpu().double()
    C, H, W = x.shape
    f = x.reshape(C, -1).t()
    f = f - f.mean(0)
    _, _, vt = torch.linalg.svd(f, full_matrices=False)
    k = min(3, vt.shape[0])
    p = (f @ vt[:k].t()).numpy()                                                      # (H·W, k)
    lo, hi = np.percentile(p, 1, 0), np.percentile(p, 99, 0)
    p = np.clip((p - lo) / np.where(hi > lo, hi - lo, 1.0), 0, 1)
    rgb = np.zeros((H * W, 3))
    rgb[:, :k] = p
    return rgb.reshape(H, W, 3)


def bev_channel_norm(bev_map):
    """(C, H, W) -> (H, W) the L2 norm over channels."""
    return torch.as_tensor(bev_map).detach().cpu().double().norm(dim=0).numpy()


@torch.no_grad()
def gt_alignment(bev_map, gt_bev, labels, boxes):
    """The GT-BEV alignment of one sample under a trained gt_bev.GTBEV module.

    -> (cell (G, H, W): cosine similarity of every BEV cell's feature with each GT's encoding β_g = GTEnc
    (Eq. (2)); M (G, G): norm(α_i)·norm(β_j) with α_i the footprint pool of Eq. (3), the matrix that
    Eq. (4) pushes to the identity (before the temperature λ)).
    """
    z = torch.as_tensor(bev_map).detach().float().cpu()
    C, H, W = z.shape
    boxes = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 9)
    labels = torch.as_tensor(labels, dtype=torch.int64).reshape(-1)
    dev = next(gt_bev.parameters()).device
    beta = gt_bev.encode([labels.to(dev)], [boxes.to(dev)])[0].float().cpu()          # (G, C)
    cell = F.normalize(beta, dim=-1) @ F.normalize(z.reshape(C, -1), dim=0)          # (G, H·W)
    alpha = box_pool(z[None], boxes, torch.zeros(len(boxes), dtype=torch.int64), gt_bev.pc_range, gt_bev.grid)
    M = F.normalize(alpha, dim=-1) @ F.normalize(beta, dim=-1).t()
    return cell.reshape(-1, H, W).numpy(), M.numpy()


def bev_features_figure(bev_map, gt, pc_range=scenes.PC_RANGE, gt_bev=None, title=''):
    """BEV features of one sample (bev_map (C, H, W)), with the GT footprints (a BoxSet) drawn over them;
    with gt_bev (the trained GT-BEV module) the alignment panels of `gt_alignment` are added."""
    x0, y0, _, x1, y1, _ = pc_range
    extent = (x0, x1, y0, y1)  # row i <-> y, column j <-> x: origin='lower' puts row 0 at y_min
    gt_seen = BoxSet(gt.boxes[gt.seen], gt.labels[gt.seen], 'gt', seen=gt.seen[gt.seen])
    n = 4 if gt_bev is not None and len(gt_seen.boxes) else 2
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.8), dpi=DPI, squeeze=False)
    axes = axes[0]

    def outlines(ax):
        for p, c in zip(footprints(gt_seen.boxes), CLASS_RGB[gt_seen.labels]):
            ax.add_patch(Polygon(p, fill=False, edgecolor='white', lw=1.6))
            ax.add_patch(Polygon(p, fill=False, edgecolor=c, lw=0.8))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.tick_params(labelsize=6)

    axes[0].imshow(bev_pca_rgb(bev_map), origin='lower', extent=extent, interpolation='nearest')
    axes[0].set_title('BEV features: first 3 principal components as RGB', fontsize=8)
    outlines(axes[0])
    im = axes[1].imshow(bev_channel_norm(bev_map), origin='lower', extent=extent, cmap='magma',
                        interpolation='nearest')
    fig.colorbar(im, ax=axes[1], fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
    axes[1].set_title('channel norm |z_bev|', fontsize=8)
    outlines(axes[1])
    if n == 4:
        cell, M = gt_alignment(bev_map, gt_bev, gt_seen.labels, gt_seen.boxes)
        im = axes[2].imshow(cell.max(0), origin='lower', extent=extent, cmap='viridis', vmin=-1, vmax=1,
                            interpolation='nearest')
        fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
        H, W = cell.shape[1:]
        best = cell.reshape(len(cell), -1).argmax(1)
        bx = x0 + (best % W + 0.5) * (x1 - x0) / W
        by = y0 + (best // W + 0.5) * (y1 - y0) / H
        outlines(axes[2])
        axes[2].add_collection(LineCollection(np.stack([np.stack([gt_seen.boxes[:, 0], gt_seen.boxes[:, 1]], 1),
                                                        np.stack([bx, by], 1)], 1), colors='white', linewidths=0.7))
        axes[2].scatter(bx, by, s=10, c='white', marker='x', linewidths=0.8)
        axes[2].set_title('GT-BEV: max over GT of cos(z_bev cell, β_g);\n'
                          'x = the most similar cell of each GT (line to its centre)', fontsize=8)
        im = axes[3].imshow(M, cmap='viridis', vmin=-1, vmax=1, interpolation='nearest')
        fig.colorbar(im, ax=axes[3], fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
        top1 = float((M.argmax(1) == np.arange(len(M))).mean())
        axes[3].set_title(f'Eq. (4): cos(α_i, β_j), {len(M)} GT\nrow argmax on the diagonal: {top1:.0%}',
                          fontsize=8)
        axes[3].set_xlabel('β_j (GT encoding)', fontsize=7)
        axes[3].set_ylabel('α_i (pooled BEV, Eq. 3)', fontsize=7)
        axes[3].tick_params(labelsize=6)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.04, right=0.97, bottom=0.1, top=0.8, wspace=0.35)
    return fig


def compare_figure(sample, rows, pc_range=scenes.PC_RANGE, title='', score_threshold=SCORE_THRESHOLD):
    """The paper's qualitative figure: one row per (name, [BoxSet, ...]) in rows (GT, run A, run B ...),
    each the six cameras and the BEV of the same sample."""
    pw = 2.6
    ph = pw * _image_aspect(sample)
    row_h = 2 * ph
    fig = plt.figure(figsize=(3 * pw + row_h + 0.6, len(rows) * (row_h + 0.3) + 0.9), dpi=DPI)
    outer = fig.add_gridspec(len(rows), 2, width_ratios=(3 * pw, row_h), left=0.04, right=0.99, bottom=0.07,
                             top=0.94, wspace=0.03, hspace=0.12)
    everything = []
    for r, (name, sets) in enumerate(rows):
        axes = draw_cameras(fig, outer[r, 0], sample, sets)
        count = f'{sum(len(x.boxes) for x in sets)} boxes'
        axes['CAM_FRONT_LEFT'].text(-0.03, 0.0, f'{name}\n{count}', transform=axes['CAM_FRONT_LEFT'].transAxes,
                                    rotation=90, ha='right', va='center', fontsize=9)
        ax = fig.add_subplot(outer[r, 1])
        draw_bev(ax, sets, pc_range, label=f'bev {r}')
        ax.set_xlabel('')
        ax.set_ylabel('')
        everything += sets
    fig.suptitle(title, fontsize=9)
    _legend(fig, everything, score_threshold)
    return fig


#### Training curves ####


def loss_history(records):
    """losses.jsonl records in file order -> the records of the run as it stands: a record at step s
    supersedes every earlier one at step >= s (a --resume from an older checkpoint, an --overwrite)."""
    kept = []
    for r in records:
        while kept and kept[-1]['step'] >= r['step']:
            kept.pop()
        kept.append(r)
    return kept


def _family(key):
    """'d3.loss_cls' -> 'loss_cls', 'gt_qi.d0.loss_bbox' -> 'gt_qi.loss_bbox': one panel per term family."""
    return re.sub(r'(^|\.)d\d+\.', r'\1', key)


def running_mean(v, window=RUNNING_WINDOW):
    """(n,) -> (n,): the mean of the last `window` finite values up to each point (fewer at the start; NaN where
    none is finite yet): the trend under a loss's per-step noise."""
    v = np.asarray(v, np.float64)
    ok = np.isfinite(v)
    c, k = np.concatenate([[0.0], np.cumsum(np.where(ok, v, 0.0))]), np.concatenate([[0], np.cumsum(ok)])
    lo = np.maximum(np.arange(1, len(v) + 1) - window, 0)
    n = k[1:] - k[lo]
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where(n > 0, (c[1:] - c[lo]) / n, np.nan)


def losses_figure(records, cfg=None, evaluations=None, title=''):
    """Every loss term of losses.jsonl records against the step, one panel per family (the last decoder
    layer bold, the earlier layers thin): the raw logged points faint, their running mean (RUNNING_WINDOW
    points) drawn over them; the lr of cfg's schedule, and the NDS / mAP of several evaluations ({name:
    metrics dict}) when there are at least two."""
    records = loss_history(records)
    if not records:
        raise ValueError('records must hold at least one losses.jsonl entry')
    families = {}  # family -> its keys, in order of first appearance ('loss' first, as train.py writes it)
    for r in records:
        for k in r:
            keys = families.setdefault(_family(k), [])
            if k != 'step' and k not in keys:
                keys.append(k)
    families.pop('step', None)
    panels = list(families) + (['lr'] if cfg is not None else []) + (['eval'] if evaluations and len(evaluations) > 1
                                                                     else [])
    ncol = min(4, len(panels))
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.8 * nrow), dpi=DPI, squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, panels):
        ax.tick_params(labelsize=6)
        ax.set_label(name)
        if name == 'lr':
            steps = np.arange(0, max(r['step'] for r in records) + 1)
            lr = np.array([cfg.lr * train.lr_factor(int(s), cfg) for s in steps])
            ax.plot(steps, lr, color='k', lw=1, label='lr')
            if cfg.backbone_lr_mult != 1:
                ax.plot(steps, lr * cfg.backbone_lr_mult, color='0.5', lw=1, label='backbone lr')
                ax.legend(fontsize=6)
            ax.set_title('learning rate (train.lr_factor)', fontsize=8)
            ax.set_xlabel('step', fontsize=7)
            continue
        if name == 'eval':
            names = list(evaluations)
            x = np.arange(len(names))
            ax.bar(x - 0.2, [evaluations[n]['nd_score'] for n in names], 0.4, label='NDS')
            ax.bar(x + 0.2, [evaluations[n]['mean_ap'] for n in names], 0.4, label='mAP')
            ax.set_xticks(x, names, fontsize=6, rotation=20)
            ax.legend(fontsize=6)
            ax.set_title('val evaluations of this run', fontsize=8)
            continue
        values = []
        for k in families[name]:
            pts = [(r['step'], r[k]) for r in records if k in r and r[k] is not None]
            if not pts:
                continue
            s, v = np.array(pts, np.float64).T
            values.append(v)
            last = k == name
            line, = ax.plot(s, running_mean(v), lw=1.3 if last else 0.7, alpha=1.0 if last else 0.55, label=k,
                            color='k' if last else None, zorder=3)
            ax.plot(s, v, lw=0.4, alpha=0.25, color=line.get_color(), zorder=2)  # the raw points
        allv = np.concatenate(values) if values else np.zeros(0)
        finite = allv[np.isfinite(allv)]
        if len(finite) and finite.min() > 0 and finite.max() / finite.min() > 5:
            ax.set_yscale('log')  # the total and the L1 terms fall by orders of magnitude
        ax.set_title(name + (' (bold: last decoder layer)' if len(families[name]) > 1 else ''), fontsize=8)
        ax.set_xlabel('step', fontsize=7)
        if len(families[name]) > 1:
            ax.legend(fontsize=5, ncol=2)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.1, top=1 - 0.5 / (2.8 * nrow), hspace=0.5, wspace=0.25)
    return fig


def run_evaluations(run_dir):
    """{name: metrics} of the run directory's metrics_val*.json files (the full evaluation and masked ones)."""
    out = {}
    for f in sorted(os.listdir(run_dir)):
        m = re.fullmatch(r'metrics_val(.*)\.json', f)
        if m:
            with open(os.path.join(run_dir, f)) as fh:
                out[m.group(1).lstrip('_') or 'all cameras'] = json.load(fh)
    return out


#### Writing ####


def figure_rgb(fig):
    """The rendered figure as an (h, w, 3) uint8 array (what savefig writes at the figure's dpi)."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def save_figure(fig, path):
    """PNG, written atomically (temp file in the same directory + rename); the figure is closed."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format='png', dpi=fig.dpi)
    finally:
        plt.close(fig)
    write_atomic(path, buf.getvalue())
    return path


def save_gif(frames, path, seconds_per_frame=0.5):
    """(h, w, 3) uint8 frames -> an animated GIF (looping), written atomically."""
    from PIL import Image
    if not frames:
        raise ValueError('frames must not be empty')
    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format='GIF', save_all=True, append_images=images[1:],
                   duration=int(1000 * seconds_per_frame), loop=0, disposal=1)
    write_atomic(path, buf.getvalue())
    return path


#### Running a checkpoint (through train.py) ####


@dataclass
class Run:
    """A loaded checkpoint: its TrainConfig, the inference BEVFormer, the GT-BEV module (None unless the
    run trained GT-BEV), a short name."""
    path: str
    cfg: object
    model: bevformer.BEVFormer
    gt_bev: object
    step: int
    name: str


def load_run(path, device='cpu'):
    """A train.py checkpoint -> Run (config.UsageError, one line, when it is missing, unreadable or does not fit)."""
    ckpt = config.load_checkpoint(path)
    cfg = config.config_from_checkpoint(ckpt, path)
    model = config.build_model(cfg)
    trainer = train.CLIPBEVFormer(model, cfg)
    try:
        model.load_state_dict(ckpt['model'])
        for k, m in trainer.gt_modules().items():
            m.load_state_dict(ckpt['gt_modules'][k])
    except (RuntimeError, KeyError) as e:
        raise config.UsageError(f'checkpoint {path} does not fit its own config ({str(e).splitlines()[0][:200]})') \
            from None
    trainer.to(device).eval()
    return Run(path, cfg, model, trainer.gt_bev if cfg.gt_bev_weight > 0 else None, int(ckpt['step']),
               f'{config.variant_name(cfg)} (step {ckpt["step"]})')


@torch.no_grad()
def infer_samples(model, ds, indices, device='cpu'):
    """Predictions and BEV of samples `indices` of ds, each as evaluate.evaluate_split computes it: the frames of
    its scene in order from the scene's first (sample i - frame_idx) through evaluate.infer_video.

    -> {i: (sample dict, det dict of numpy arrays (boxes (n, 9), scores, labels), bev map (C, H, W) cpu)}.
    """
    want = {int(i) for i in indices}
    last = {}  # scene start -> the last wanted sample of that scene
    for i in sorted(want):
        start = i - int(ds.meta(i)['frame_idx'])
        last[start] = max(last.get(start, i), i)
    out = {}
    for start in sorted(last):
        for i, s, det, bev in evaluate.infer_video(model, ds, range(start, last[start] + 1), device):
            if i in want:
                out[i] = (s, {k: v.cpu().numpy() for k, v in det.items()}, model.bev_map(bev)[0].cpu())
    return out


def scene_samples(ds):
    """{scene_idx: [sample indices, in time order]} of a dataset (SyntheticScenes: from its sizes; any other
    dataset of that interface, e.g. nuscenes_data.NuScenesDataset: from meta(i)['scene_idx'])."""
    if isinstance(ds, scenes.SyntheticScenes):
        F_ = ds.frames_per_scene
        return {k: list(range(k * F_, (k + 1) * F_)) for k in range(ds.num_scenes)}
    out = {}
    for i in range(len(ds)):
        out.setdefault(int(ds.meta(i)['scene_idx']), []).append(i)
    return out


def fixed_val_samples(ds, n=2):
    """The samples every run pictures, fixed before any result is seen: the middle keyframe (frame
    len // 2 of its scene, so that the BEV carries history) of the first n scenes of the val split."""
    by_scene = scene_samples(ds)
    return [by_scene[k][len(by_scene[k]) // 2] for k in sorted(by_scene)[:n]]


def sample_figures(run, ds, indices, out_dir, score_threshold=SCORE_THRESHOLD, device='cpu', compare=None, got=None):
    """cameras / bev / bev_features PNGs of samples `indices` of ds (and compare, rows GT / compare / run,
    with a second Run) -> list of paths, OUT_DIR/sample<i>_<figure>.png. got: infer_samples of run, if done."""
    os.makedirs(out_dir, exist_ok=True)
    got = {i: got[i] for i in indices} if got is not None else infer_samples(run.model, ds, indices, device)
    pc_range = run.model.cfg.pc_range
    paths = []
    for i in sorted(got):
        s, det, bev = got[i]
        gt, pred = gt_set(s), pred_set(det, score_threshold)
        head = f'val sample {i} ({s["sample_token"]})'
        stem = os.path.join(out_dir, f'sample{i:04d}')
        paths.append(save_figure(cameras_figure(s, [gt, pred], f'{head}: GT (solid) and {run.name} predictions '
                                                f'(dashed)', score_threshold), f'{stem}_cameras.png'))
        paths.append(save_figure(bev_figure([gt, pred], pc_range, f'{head}\nGT and {run.name}, score ≥ '
                                            f'{score_threshold:g}', score_threshold), f'{stem}_bev.png'))
        paths.append(save_figure(bev_features_figure(bev, gt, pc_range, run.gt_bev, f'{head}: BEV of {run.name}'),
                                 f'{stem}_bev_features.png'))
    if compare is not None:
        paths += comparison_pngs([compare, run], ds, indices, out_dir, score_threshold=score_threshold, device=device)
    return sorted(paths)


def comparison_pngs(runs, ds, indices, out_dir, name='sample{:04d}_compare.png', score_threshold=SCORE_THRESHOLD,
                    device='cpu'):
    """The paper's qualitative figure for each sample of `indices`: rows GT, then each Run of runs in order,
    the cameras and the BEV -> paths OUT_DIR/name.format(i)."""
    os.makedirs(out_dir, exist_ok=True)
    got = [infer_samples(r.model, ds, indices, device) for r in runs]
    paths = []
    for i in sorted(got[0]):
        s = got[0][i][0]
        rows = [('ground truth', [gt_set(s)])] + [(r.name, [pred_set(g[i][1], score_threshold)])
                                                   for r, g in zip(runs, got)]
        title = (f'val sample {i} ({s["sample_token"]}): ' + ' vs '.join(name for name, _ in rows)
                 + f' (predictions with score ≥ {score_threshold:g})')
        paths.append(save_figure(compare_figure(s, rows, runs[0].model.cfg.pc_range, title, score_threshold),
                                 os.path.join(out_dir, name.format(i))))
    return paths


def losses_png(run_dir, out_path, cfg=None):
    """The training-curves figure of a run directory (its losses.jsonl) -> out_path, or None without a log."""
    records = read_losses(os.path.join(run_dir, 'losses.jsonl'))
    if not records:
        return None
    evaluations = run_evaluations(run_dir)
    return save_figure(losses_figure(records, cfg, evaluations, f'training curves: {run_dir}'), out_path)


def scene_gif(run, ds, scene, path, score_threshold=SCORE_THRESHOLD, device='cpu', got=None):
    """Every keyframe of val scene `scene`, history carried as at evaluation, as an animated BEV GIF (one
    frame per keyframe). got: infer_samples of run over the scene, if done."""
    indices = scene_samples(ds)[scene]
    F_ = len(indices)
    got = {i: got[i] for i in indices} if got is not None else infer_samples(run.model, ds, indices, device)
    frames = []
    for i in sorted(got):
        s, det, _ = got[i]
        fig = bev_figure([gt_set(s), pred_set(det, score_threshold)], run.model.cfg.pc_range,
                         f'val scene {scene}, keyframe {s["frame_idx"] + 1}/{F_} ({s["sample_token"]})'
                         f'\nGT and {run.name}, score ≥ {score_threshold:g}', score_threshold)
        fig.set_dpi(70)
        frames.append(figure_rgb(fig))
        plt.close(fig)
    return save_gif(frames, path)


def write_run_figures(out_dir, model, gt_bev, cfg, val, device='cpu', log=print):
    """train.py's end-of-run pictures: OUT/viz/losses.png and the cameras / bev / bev_features figures of the
    fixed val samples (`fixed_val_samples` of val, the run's val split).

    Costs one inference per frame from each sample's scene start (seconds) and a few PNGs."""
    t0 = time.time()
    viz_dir = os.path.join(out_dir, 'viz')
    os.makedirs(viz_dir, exist_ok=True)
    run = Run(os.path.join(out_dir, 'checkpoint.pt'), cfg, model, gt_bev, 0, config.variant_name(cfg))
    paths = [p for p in [losses_png(out_dir, os.path.join(viz_dir, 'losses.png'), cfg)] if p]
    paths += sample_figures(run, val, fixed_val_samples(val), viz_dir, device=device)
    log(f'viz: {len(paths)} figures in {time.time() - t0:.1f} s -> {viz_dir}')
    return paths


#### Command line ####


def build_parser():
    p = Parser(prog='viz.py', description='Pictures of a CLIP-BEVFormer / BEVFormer checkpoint on its val split.')
    p.add_argument('--ckpt', required=True, help='train.py checkpoint')
    p.add_argument('--sample', type=int, nargs='+', default=[], help='val sample index(es): cameras, bev, '
                   'bev_features (and compare with --compare) PNGs')
    p.add_argument('--compare', help='a second checkpoint (e.g. the baseline) for the comparison figure')
    p.add_argument('--scene', type=int, help='val scene index: an animated GIF of its BEV, every keyframe')
    p.add_argument('--dataroot', help="a nuScenes dataroot: draw on its val split instead of the run's own")
    p.add_argument('--version', help='the dataroot version (default: the run\'s, v1.0-mini)')
    p.add_argument('--out', help='output directory (default: the checkpoint directory/viz)')
    p.add_argument('--score-thr', type=float, default=SCORE_THRESHOLD, help='predictions drawn at or above it')
    p.add_argument('--no-losses', action='store_true', help='skip the training-curves figure')
    p.add_argument('--device', choices=('cpu', 'cuda'), default='cpu')
    p.add_argument('--threads', type=int, default=0, help='torch threads (0: torch default)')
    p.add_argument('--run-figures', action='store_true', help="the run's own figures into CHECKPOINT_DIR/viz: the "
                   'curves and the fixed val samples (what train.py writes at the end of a run)')
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except (config.UsageError, ValueError, OSError) as e:
        print(f'viz.py: error: {e}', file=sys.stderr)
        return 2


def _run(args):
    if args.run_figures:
        if args.threads:
            torch.set_num_threads(args.threads)
        run = load_run(args.ckpt, args.device)
        write_run_figures(os.path.dirname(os.path.abspath(args.ckpt)), run.model, run.gt_bev, run.cfg,
                          train.synthetic_split(run.cfg, 'val'), args.device)
        return 0
    if not args.sample and args.scene is None and args.no_losses:
        raise ValueError('nothing to draw: give --sample, --scene, or leave out --no-losses')
    if not 0 <= args.score_thr <= 1:
        raise ValueError(f'--score-thr must be in [0, 1], got {args.score_thr}')
    if args.threads < 0:
        raise ValueError(f'--threads must be >= 0, got {args.threads}')
    if args.device == 'cuda' and not torch.cuda.is_available():
        raise ValueError('--device cuda: CUDA is not available on this machine')
    if args.threads:
        torch.set_num_threads(args.threads)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.ckpt)), 'viz')
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f'--out {out} exists and is not a directory')
    run = load_run(args.ckpt, args.device)
    cfg = run.cfg
    if args.dataroot:  # the checkpoint's model on the val split of a nuScenes dataroot (nuscenes_data.py)
        cfg = replace(cfg, dataroot=args.dataroot, nusc_version=args.version or cfg.nusc_version)
    ds = train.synthetic_split(cfg, 'val')
    n = len(ds)
    for i in args.sample:
        if not 0 <= i < n:
            raise ValueError(f'--sample {i} out of range: the val split of this run has {n} samples (0-{n - 1})')
    by_scene = scene_samples(ds) if args.scene is not None else {}
    if args.scene is not None and args.scene not in by_scene:
        raise ValueError(f'--scene {args.scene} out of range: the val split of this run has {len(by_scene)} '
                         f'scene(s)')
    other = None
    if args.compare:
        other = load_run(args.compare, args.device)
        keys = ('val_scenes', 'frames_per_scene', 'data_seed', 'image_scale', 'image_crop_top', 'dataroot',
                'nusc_version')
        diff = [k for k in keys if getattr(other.cfg, k) != getattr(run.cfg, k)]
        if diff and not args.dataroot:
            raise ValueError(f'--compare {args.compare} has another val split ({", ".join(diff)} differ)')
    os.makedirs(out, exist_ok=True)
    paths = []
    if not args.no_losses:
        p = losses_png(os.path.dirname(os.path.abspath(args.ckpt)), os.path.join(out, 'losses.png'), cfg)
        paths += [p] if p else []
    scene = by_scene.get(args.scene, [])
    got = infer_samples(run.model, ds, set(args.sample) | set(scene), args.device)  # one pass for both
    if args.sample:
        paths += sample_figures(run, ds, args.sample, out, args.score_thr, args.device, other, got)
    if args.scene is not None:
        paths.append(scene_gif(run, ds, args.scene, os.path.join(out, f'scene{args.scene:03d}_bev.gif'),
                               args.score_thr, args.device, got))
    for p in paths:
        print(p)
    return 0


if __name__ == '__main__':
    sys.exit(main())
