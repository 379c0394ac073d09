"""viz.py: honest geometry (where a box lands in the BEV and in each camera, against hand-made corners and
scenes.project_points), the near-plane clip, the GIF, the train.py hook's figures, the command line.

Geometry tests draw on blank camera images and compare a figure with a box against the same figure
without it: the pixels that changed are where the box was drawn, mapped back to lidar metres / image
pixels through the axes' own transform."""
import json
import os

import matplotlib
import numpy as np
import pytest
import torch
from PIL import Image

import render
import scenes
import viz

SCALE = 0.3
L2I = scenes.build_lidar2img(SCALE)
(h, w), (H, W) = scenes.image_sizes(SCALE)
CAR, PED = 0, 8


def corners_by_hand(cx, cy, cz, bw, bl, bh, yaw):
    """(8, 3) corners: explicit loops over the signs (l along the heading, w across, h up)."""
    out = []
    for sl in (-1, 1):
        for sw in (-1, 1):
            for sh in (-1, 1):
                u, v = sl * bl / 2, sw * bw / 2
                out.append((cx + u * np.cos(yaw) - v * np.sin(yaw), cy + u * np.sin(yaw) + v * np.cos(yaw),
                            cz + sh * bh / 2))
    return np.array(out)


def blank_sample(boxes=(), labels=()):
    return {'img': torch.full((6, 3, H, W), 128, dtype=torch.uint8), 'lidar2img': L2I, 'valid_shape': (h, w),
            'img_shape': (H, W), 'gt_boxes': np.array(boxes, np.float64).reshape(-1, 9),
            'gt_labels': np.array(labels, np.int64)}


def cameras(s):
    return viz.cameras_figure(s, [viz.gt_set(s)])


def bev(s):
    return viz.bev_figure([viz.gt_set(s)])


_EMPTY = {}  # make -> the rendered figure without boxes (the same for every test)


def changed(make, boxes, labels):
    """Render make(sample) with and without the boxes -> (figure with the boxes, bool mask of changed pixels)."""
    if make not in _EMPTY:
        empty = make(blank_sample())
        _EMPTY[make] = viz.figure_rgb(empty)
        matplotlib.pyplot.close(empty)
    fig = make(blank_sample(boxes, labels))
    return fig, (viz.figure_rgb(fig) != _EMPTY[make]).any(-1)


def in_axes(fig, ax, mask):
    """The changed pixels inside ax, as data coordinates (P, 2) (display y points up, image rows down)."""
    rows, cols = np.nonzero(mask)
    disp = np.stack([cols + 0.5, fig.bbox.height - (rows + 0.5)], 1)
    inside = ax.bbox.contains_points(disp) if hasattr(ax.bbox, 'contains_points') else \
        np.array([ax.bbox.contains(*p) for p in disp], bool)
    return ax.transData.inverted().transform(disp[inside])


def axes_by_label(fig):
    return {ax.get_label(): ax for ax in fig.axes}


def test_backend_is_non_interactive():
    assert matplotlib.get_backend().lower() == 'agg'


def test_bev_box_lights_its_footprint_and_nothing_else():
    box = (12.0, 25.0, -1.0, 2.0, 4.6, 1.6, 0.3, 0.0, 0.0)  # a parked car right of and ahead of the lidar
    fig, mask = changed(bev, [box], [CAR])
    ax = axes_by_label(fig)['bev']
    xy = in_axes(fig, ax, mask)
    assert len(xy) > 50
    # every changed pixel lies in the footprint (box frame, hand-made), up to the outline's width
    c, s = np.cos(0.3), np.sin(0.3)
    d = xy - (12.0, 25.0)
    u, v = d @ (c, s), d @ (-s, c)
    tol = 0.6  # m: about three pixels of the 110 m wide panel
    assert (np.abs(u) <= 2.3 + tol).all() and (np.abs(v) <= 1.0 + tol).all()
    # and the footprint is filled: interior points changed, in the car's blue
    rgb = viz.figure_rgb(fig)
    for a in np.linspace(-1.8, 1.8, 5):
        for b in np.linspace(-0.6, 0.6, 3):
            x, y = 12.0 + a * c - b * s, 25.0 + a * s + b * c
            px, py = ax.transData.transform((x, y))
            r, col = int(fig.bbox.height - py), int(px)
            assert mask[r, col] and rgb[r, col, 2] > rgb[r, col, 0] + 40, (a, b, rgb[r, col])
    # orientation without the data transform: x right -> right of the panel centre, y forward -> above it
    rows, cols = np.nonzero(mask)
    up = fig.bbox.height - rows
    x0, y0, x1, y1 = ax.bbox.extents
    inside = (cols > x0) & (cols < x1) & (up > y0) & (up < y1)
    assert cols[inside].mean() > (x0 + x1) / 2 and up[inside].mean() > (y0 + y1) / 2
    matplotlib.pyplot.close(fig)


def test_camera_box_lights_its_projection_in_the_cameras_that_see_it():
    box = (2.0, 15.0, -0.9, 2.0, 4.6, 1.6, 0.2, 0.0, 0.0)  # 15 m ahead: CAM_FRONT only
    corners = corners_by_hand(*box[:7])
    uv, depth, seen = scenes.project_points(corners, L2I, (h, w))
    assert seen[0].all() and not seen[1:].any()
    fig, mask = changed(cameras, [box], [CAR])
    axes = axes_by_label(fig)
    for k, name in enumerate(scenes.CAMERA_NAMES):
        pix = in_axes(fig, axes[name], mask)
        if k == 0:
            lo, hi = uv[0].min(0), uv[0].max(0)
            tol = 4.0  # px: the line and its halo
            assert len(pix) > 100
            assert (pix >= lo - tol).all() and (pix <= hi + tol).all()
            assert np.allclose(pix.min(0), lo, atol=tol) and np.allclose(pix.max(0), hi, atol=tol)
        else:
            assert len(pix) == 0, name
    matplotlib.pyplot.close(fig)


def test_box_behind_a_camera_draws_nothing_in_it():
    box = (0.5, -12.0, -0.9, 2.0, 4.6, 1.6, 0.3, 0.0, 0.0)  # behind: CAM_BACK sees it, CAM_FRONT must not
    _, depth = scenes.project_points(corners_by_hand(*box[:7]), L2I)
    assert (depth[0] < 0).all()
    segs = viz.project_wireframes(np.array([box]), L2I)
    assert len(segs[0][0]) == 0 and len(segs[3][0]) == 14  # 12 edges + 2 front diagonals
    fig, mask = changed(cameras, [box], [CAR])
    axes = axes_by_label(fig)
    for name in ('CAM_FRONT', 'CAM_FRONT_LEFT', 'CAM_FRONT_RIGHT'):
        assert len(in_axes(fig, axes[name], mask)) == 0, name
    assert len(in_axes(fig, axes['CAM_BACK'], mask)) > 50
    matplotlib.pyplot.close(fig)


def test_box_across_the_image_plane_is_clipped_not_mirrored():
    # a 14 m long box along y at x = -3, from 6 m behind to 8 m ahead of the lidar: CAM_FRONT's image plane
    # (depth 0, about 0.8 m ahead of the lidar) cuts it
    box = (-3.0, 1.0, -1.0, 2.5, 14.0, 3.0, np.pi / 2, 0.0, 0.0)
    corners = corners_by_hand(*box[:7])
    # brute force: dense points on the 12 edges, those in front of the near plane, projected
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.isclose(np.abs(corners[a] - corners[b]).max(), np.linalg.norm(corners[a] - corners[b]))]
    assert len(pairs) == 12
    t = np.linspace(0, 1, 2001)[:, None]
    pts = np.concatenate([corners[a] + t * (corners[b] - corners[a]) for a, b in pairs])
    uv, depth, inimg = scenes.project_points(pts, L2I[:1], (h, w))
    front = (depth[0] > render.NEAR) & inimg[0]
    assert front.any() and (depth[0] < 0).any()  # it does cross the plane
    ref = uv[0][front]
    cx = scenes.intrinsics(SCALE)[0, 0, 2]  # CAM_FRONT's principal point u
    assert (ref[:, 0] < cx).all()  # the visible part is left of the centre (the box is left of the camera)
    # what a naive projection of the points behind would draw: mirrored to the right half, inside the image
    X = np.einsum('ij,pj->pi', L2I[0], np.concatenate([pts, np.ones((len(pts), 1))], 1))
    behind = X[:, 2] < -render.NEAR
    mirrored = X[behind, :2] / X[behind, 2:3]
    mirrored = mirrored[(mirrored[:, 0] > 0) & (mirrored[:, 0] < w) & (mirrored[:, 1] > 0) & (mirrored[:, 1] < h)]
    assert len(mirrored) and (mirrored[:, 0] > cx).all()
    fig, mask = changed(cameras, [box], [PED])
    pix = in_axes(fig, axes_by_label(fig)['CAM_FRONT'], mask)
    tol = 4.0
    assert len(pix) > 100
    assert (pix[:, 0] < cx + tol).all()  # nothing on the mirrored side
    assert (pix >= ref.min(0) - tol).all() and (pix <= ref.max(0) + tol).all()
    assert np.allclose(pix.min(0), ref.min(0), atol=tol) and np.allclose(pix.max(0), ref.max(0), atol=tol)
    matplotlib.pyplot.close(fig)


def test_wireframe_segments_against_hand_corners():
    box = np.array([[2.0, 15.0, -0.9, 2.0, 4.6, 1.6, 0.2, 0.0, 0.0]])
    corners = corners_by_hand(*box[0, :7])
    got = viz.box_corners(box)[0]
    assert np.allclose(np.sort(got, 0), np.sort(corners, 0))
    seg, idx, front = viz.project_wireframes(box, L2I)[0]
    assert len(seg) == 14 and (idx == 0).all() and front.sum() == 6  # 4 front edges + 2 diagonals
    uv = scenes.project_points(corners, L2I[:1])[0][0]
    # every segment end is a projected corner (no clipping in front of the camera)
    ends = seg.reshape(-1, 2)
    assert np.abs(ends[:, None] - uv[None]).max(-1).min(1).max() < 1e-9
    # the front face is the one on the heading side: its corners are farther along (cos yaw, sin yaw)
    head = np.array([np.cos(0.2), np.sin(0.2)])
    front_3d = viz.box_corners(box)[0][viz.WIRE[viz.WIRE_FRONT].ravel()]
    assert ((front_3d[:, :2] - box[0, :2]) @ head > 0).all()


def test_loss_history_and_every_term_plotted():
    rec = [{'step': s, 'loss': 10.0 / s, 'loss_cls': 1.0, 'd0.loss_cls': 1.1} for s in (1, 2, 3, 4)]
    resumed = rec + [{'step': 3, 'loss': 9.0, 'loss_cls': 0.5, 'd0.loss_cls': 0.6}]  # resumed from step 2
    hist = viz.loss_history(resumed)
    assert [r['step'] for r in hist] == [1, 2, 3] and hist[-1]['loss'] == 9.0
    assert [r['step'] for r in viz.loss_history(rec + rec[:2])] == [1, 2]  # an --overwrite restarts
    cfg = viz.config.TRAIN_PRESETS['smoke']
    fig = viz.losses_figure(rec + [{**rec[-1], 'step': 5, 'gt_qi.d0.loss_bbox': 2.0, 'gt_qi.loss_bbox': 1.0}], cfg)
    labels = {line.get_label() for ax in fig.axes for line in ax.get_lines()}
    assert {'loss', 'loss_cls', 'd0.loss_cls', 'gt_qi.loss_bbox', 'gt_qi.d0.loss_bbox', 'lr'} <= labels
    lr = next(line for ax in fig.axes for line in ax.get_lines() if line.get_label() == 'lr')
    assert np.allclose(lr.get_ydata(), [cfg.lr * viz.train.lr_factor(int(s), cfg) for s in lr.get_xdata()])
    # the labelled curve of a term is its running mean; its raw points are drawn faint beside it
    loss = next(line for ax in fig.axes for line in ax.get_lines() if line.get_label() == 'loss')
    assert np.allclose(loss.get_ydata(), viz.running_mean([10.0, 5.0, 10 / 3, 2.5, 2.5]))
    matplotlib.pyplot.close(fig)
    with pytest.raises(ValueError, match='records'):
        viz.losses_figure([])


def test_running_mean_against_a_loop():
    """The mean of the last `window` finite values at each point (a NaN skipped, none yet -> NaN)."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=40)
    v[[3, 17, 18]] = np.nan
    for window in (1, 3, 8, 50):
        want = []
        for i in range(len(v)):
            last = [x for x in v[max(0, i + 1 - window):i + 1] if np.isfinite(x)]
            want.append(sum(last) / len(last) if last else np.nan)
        np.testing.assert_allclose(viz.running_mean(v, window), want, rtol=1e-12, atol=1e-12)
    assert np.isnan(viz.running_mean([np.nan, 1.0], 1)[0]) and viz.running_mean([np.nan, 1.0], 1)[1] == 1.0


def test_figures_are_written_atomically(tmp_path, monkeypatch):
    path = str(tmp_path / 'f.png')
    viz.save_figure(viz.bev_figure([]), path)
    before = open(path, 'rb').read()
    assert Image.open(path).format == 'PNG'

    def broken(*args, **kwargs):
        raise OSError('disk full')
    fig = viz.bev_figure([])
    monkeypatch.setattr(fig, 'savefig', broken)
    with pytest.raises(OSError):
        viz.save_figure(fig, path)
    assert open(path, 'rb').read() == before and os.listdir(tmp_path) == ['f.png']


def test_bev_features_and_alignment_against_direct_formulas():
    rng = np.random.default_rng(0)
    z = torch.tensor(rng.standard_normal((16, 10, 12)))
    rgb = viz.bev_pca_rgb(z)
    assert rgb.shape == (10, 12, 3) and rgb.min() >= 0 and rgb.max() <= 1
    assert np.allclose(viz.bev_channel_norm(z), np.sqrt((z.numpy() ** 2).sum(0)))
    from gt_bev import GTBEV
    torch.manual_seed(0)
    mod = GTBEV(10, 16)
    boxes = torch.tensor([[10.0, -5.0, -1.0, 2.0, 4.5, 1.6, 0.1, 0.0, 0.0], [-20.0, 30.0, -1.0, 0.6, 0.7, 1.7, 0.0, 0, 0]])
    labels = torch.tensor([CAR, PED])
    cell, M = viz.gt_alignment(z.float(), mod, labels, boxes)
    beta = mod.encoder(labels, boxes).detach()
    i, j, g = 3, 7, 1  # one cell, by the explicit formula
    ref = float(torch.dot(z[:, i, j].float(), beta[g]) / (z[:, i, j].float().norm() * beta[g].norm()))
    assert cell.shape == (2, 10, 12) and abs(cell[g, i, j] - ref) < 1e-5
    assert M.shape == (2, 2) and np.abs(M).max() <= 1 + 1e-6


#### With a trained (smoke) checkpoint: conftest.py's shared smoke runs ####


def test_train_writes_viz_at_the_end_of_a_run(smoke):
    for run_dir, panels in zip(smoke, (4, 2)):
        d = os.path.join(run_dir, 'viz')
        names = sorted(os.listdir(d))
        assert names == ['losses.png', 'sample0001_bev.png', 'sample0001_bev_features.png',
                         'sample0001_cameras.png'], names  # smoke: one val scene of 3 frames -> sample 1
        for n in names:
            assert Image.open(os.path.join(d, n)).format == 'PNG'
        assert 'viz: 4 figures in' in open(os.path.join(run_dir, 'log.txt')).read()
    # CLIP-BEVFormer's feature figure has the GT-BEV panels, the baseline's not: wider
    wide = [Image.open(os.path.join(r, 'viz', 'sample0001_bev_features.png')).size[0] for r in smoke]
    assert wide[0] == 2 * wide[1]


def test_cli_gif_has_one_frame_per_keyframe(smoke, tmp_path, call_main):
    # (--sample's figures come from the same sample_figures as the hook's, tested above; the comparison figure:
    # test_experiments_comparison_figure; what --sample rejects: the bad-input test. Seconds saved.)
    out = tmp_path / 'v'
    rc, stdout, err = call_main(viz.main, '--ckpt', os.path.join(smoke[0], 'checkpoint.pt'), '--scene', '0',
                                '--out', str(out), '--score-thr', '0.05', '--no-losses')
    assert rc == 0, err
    paths = stdout.split()
    assert [os.path.basename(p) for p in paths] == ['scene000_bev.gif']
    assert all(os.path.isfile(p) for p in paths) and not [n for n in os.listdir(out) if n.startswith('.tmp')]
    gif = Image.open(out / 'scene000_bev.gif')
    assert gif.n_frames == viz.config.TRAIN_PRESETS['smoke'].frames_per_scene
    frames = []
    for k in range(gif.n_frames):
        gif.seek(k)
        frames.append(np.asarray(gif.convert('RGB')))
    assert all((a != b).any() for a, b in zip(frames, frames[1:]))  # each frame its own keyframe


def test_cli_bad_inputs_exit_2_with_one_line(smoke, tmp_path, call_main):
    clip = os.path.join(smoke[0], 'checkpoint.pt')
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a checkpoint')
    other = tmp_path / 'other.pt'  # the same weights, another val split
    ck = torch.load(clip, map_location='cpu', weights_only=True)
    ck['config']['train']['val_scenes'] = 2
    torch.save(ck, other)
    afile = tmp_path / 'afile'
    afile.write_text('x')
    cases = [
        ([], '--ckpt'),
        (['--ckpt', str(tmp_path / 'none.pt'), '--sample', '0'], 'does not exist'),
        (['--ckpt', str(bad), '--sample', '0'], 'cannot be read'),
        (['--ckpt', clip, '--sample', '3'], '--sample 3 out of range'),
        (['--ckpt', clip, '--sample', 'one'], '--sample'),
        (['--ckpt', clip, '--scene', '1'], '--scene 1 out of range'),
        (['--ckpt', clip, '--sample', '0', '--score-thr', '2'], '--score-thr'),
        (['--ckpt', clip, '--sample', '0', '--compare', str(other)], 'another val split'),
        (['--ckpt', clip, '--sample', '0', '--out', str(afile)], 'not a directory'),
        (['--ckpt', clip, '--no-losses'], 'nothing to draw'),
        (['--ckpt', clip, '--sample', '0', '--dataroot', str(tmp_path / 'no-such-root')], 'no-such-root'),
    ]
    for args, message in cases:
        rc, out, err = call_main(viz.main, *args)
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and message in lines[0] and 'Traceback' not in err, (args, err)
        assert lines[0].startswith('viz.py: error:')
    assert sorted(os.listdir(tmp_path)) == ['afile', 'bad.pt', 'other.pt']  # nothing written


def test_experiments_comparison_figure(smoke, tmp_path):
    import experiments as ex
    out = tmp_path / 'set'
    out.mkdir()
    for variant, d in zip(('clip', 'baseline'), smoke):
        os.symlink(d, out / ex.run_name(variant, 0))
    report_dir = tmp_path / 'report'
    lines = ex.comparison_figures(str(out), str(report_dir), 0)
    text = '\n'.join(lines)
    pngs = sorted(os.listdir(report_dir / 'figures'))
    assert pngs == ['compare_s0_sample0001.png'] and f'](figures/{pngs[0]})' in text
    assert 'frames_per_scene // 2' in text or 'middle keyframe' in text
    assert Image.open(report_dir / 'figures' / pngs[0]).format == 'PNG'
    # checkpoints gone (the committed results of a set): the PNGs there are kept, the same section
    (report_dir / 'figures' / 'compare_s1_sample0002.png').write_bytes(b'')  # another seed's: not shown
    assert ex.comparison_figures(str(tmp_path / 'empty'), str(report_dir), 0) == lines
    assert ex.comparison_figures(str(tmp_path / 'empty'), str(tmp_path / 'nothing'), 0) == []  # neither: none
    json.dumps(lines)
