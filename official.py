"""The official BEVFormer checkpoint (bevformer_tiny_epoch_24.pth) on this project's BEVFormer, and what its
test path needs.

    python official.py bevformer_tiny_epoch_24.pth [--save OUT.pt] [--preset bevformer-tiny]   # map and report
    python train.py --eval-only --ckpt bevformer_tiny_epoch_24.pth --dataroot DIR --version v1.0-trainval

mmcv's save_checkpoint writes {'meta', 'state_dict', 'optimizer'}. BF's tools/train.py and mmcv fill the meta
with plain types only (env_info, config text, seed, exp_name, mm* versions, CLASSES tuple, PALETTE None, epoch,
iter, mmcv_version, time, hook_msgs), so torch.load(weights_only=True) reads the whole file. The official
names differ from bevformer.py's by module paths only, one name for one name (official_name); the values
differ in one place, the yaw rows of the regression branches (official_yaw_rows); the head's frozen
code_weights are checked against the config and dropped. The weights were trained with three temporal
behaviours that the project fixes (DESIGN.md A, B, E): OfficialBEVFormer, the model of every official
checkpoint (config.build_model(official_weights=True)), restores them. The official test path's inputs are the project's
own (DESIGN.md: Official weights): the one image resize of nuscenes_data.py, and can_bus entries 7:16 as the
official converter reads them (nuscenes_data.NuScenesDataset(official_can_bus=True), train.py's for an official
checkpoint).
"""
import io
import os
import re
import sys
from dataclasses import asdict

import torch

import bevformer
from nuscenes_metrics import CLASS_NAMES
from utils import Parser, write_atomic

OFFICIAL_CODE_WEIGHTS = 'pts_bbox_head.code_weights'  # the head's frozen loss weights: checked, not loaded
_HEAD, _TF = 'pts_bbox_head.', 'pts_bbox_head.transformer.'
_OFFICIAL_NAMES = [  # (bevformer.py's name, the official name); the first matching pattern wins
    (r'img_backbone\.(.+)', r'img_backbone.\1'),                                    # mmdet ResNet = torchvision
    (r'img_neck\.(lateral_convs|fpn_convs)\.(\d+)\.(.+)', r'img_neck.\1.\2.conv.\3'),  # mmcv ConvModule
    (r'(encoder|decoder)\.layers\.(\d+)\.ffn\.layers\.0\.(.+)', _TF + r'\1.layers.\2.ffns.0.layers.0.0.\3'),
    (r'(encoder|decoder)\.layers\.(\d+)\.ffn\.layers\.3\.(.+)', _TF + r'\1.layers.\2.ffns.0.layers.1.\3'),
    (r'(encoder|decoder)\.layers\.(\d+)\.norms\.(.+)', _TF + r'\1.layers.\2.norms.\3'),
    (r'encoder\.layers\.(\d+)\.tsa\.(.+)', _TF + r'encoder.layers.\1.attentions.0.\2'),
    (r'encoder\.layers\.(\d+)\.sca\.(.+)', _TF + r'encoder.layers.\1.attentions.1.\2'),
    (r'decoder\.layers\.(\d+)\.self_attn\.(.+)', _TF + r'decoder.layers.\1.attentions.0.attn.\2'),
    (r'decoder\.layers\.(\d+)\.cross_attn\.(.+)', _TF + r'decoder.layers.\1.attentions.1.\2'),
    (r'(level_embeds|cams_embeds|reference_points\..+|can_bus_mlp\..+)', _TF + r'\1'),
    (r'((bev_embedding|query_embedding|positional_encoding|cls_branches|reg_branches)\..+)', _HEAD + r'\1'),
]
_YAW_ROWS = r'reg_branches\.\d+\.4\.(weight|bias)'  # the last Linear of every reg_branch (Sequential index 4)
ROTATE_CENTER = (100, 100)  # BF PerceptionTransformer rotate_center default: (column, row) pixels from the top left


#### The behaviours the released weights were trained with (DESIGN.md: Official weights) ####


def official_theta(angle_deg, bev_h, bev_w, center=ROTATE_CENTER):
    """Δyaw (B,) degrees -> affine_grid matrices (B, 2, 3) of torchvision's rotate(prev, Δ, center) as BF calls it:
    a pixel rotation about `center` (not the grid centre, undoing DESIGN.md A), translation c - R·c."""
    ang = torch.deg2rad(angle_deg.to(torch.promote_types(angle_deg.dtype, torch.float32)))
    cos, sin = torch.cos(ang), torch.sin(ang)
    cx, cy = center[0] - bev_w / 2, center[1] - bev_h / 2                                 # from the grid centre
    return torch.stack([torch.stack([cos, -sin * bev_h / bev_w, (cx - cos * cx + sin * cy) / (bev_w / 2)], -1),
                        torch.stack([sin * bev_w / bev_h, cos, (cy - sin * cx - cos * cy) / (bev_h / 2)], -1)], 1)


def official_hybrid_reference(ref_2d, shift, exists):
    """TSA references (2B, Q, 1, 2) as the released weights were trained: [ref + shift, ref + shift] (BF's
    shift_ref_2d aliases ref_2d, so both halves move; undoes DESIGN.md B); [ref, ref] without history."""
    return bevformer.hybrid_reference(ref_2d, shift, exists)[0::2].repeat_interleave(2, 0)  # the previous halves, twice


def official_can_bus_deltas(can_bus, prev, exists):
    """bevformer.can_bus_deltas with BF's unwrapped Δyaw (forward_test: can_bus[-1] -= the previous angle; undoes
    DESIGN.md E): a heading across north gives e.g. -356°, not +4°."""
    out = bevformer.can_bus_deltas(can_bus, prev, exists)
    out[:, 17] = torch.where(exists, can_bus[:, 17] - prev[:, 17], out.new_zeros(()))
    return out


class OfficialBEVFormer(bevformer.BEVFormer):
    """BEVFormer as the released checkpoints were trained: the same modules and names (their weights load
    strictly), the three temporal behaviours above in place of the project's fixes."""

    def rotate_prev(self, prev_bev, can_bus):
        cfg = self.cfg
        return bevformer.rotate_bev(prev_bev, official_theta(can_bus[:, 17], cfg.bev_h, cfg.bev_w), cfg.bev_h,
                                    cfg.bev_w, cfg.prev_bev_interp)

    tsa_reference = staticmethod(official_hybrid_reference)
    history_deltas = staticmethod(official_can_bus_deltas)


def official_name(name):
    """bevformer.py's state_dict name -> the official checkpoint's name, or None if the official layout has none."""
    for pattern, template in _OFFICIAL_NAMES:
        if re.fullmatch(pattern, name):
            return re.sub(pattern, template, name)
    return None


def official_yaw_rows(t):
    """Rows of the last reg-branch Linear, weight (10, C) or bias (10,): official -> devkit yaw (an involution).

    The official head regresses sin/cos of mmdet3d v0.x's yaw_o = -yaw - π/2 (its info converter; the
    export back to nuScenes is yaw = -yaw_o - π/2). sin(-yaw - π/2) = -cos yaw and cos(-yaw - π/2) = -sin yaw,
    so sin yaw = -(row 7) and cos yaw = -(row 6): the two rows swap and change sign. Linear in the rows,
    hence exact on the outputs. Every other code entry means the same in both (official normalize_bbox /
    denormalize_bbox / NMSFreeCoder, BEVFormerHead.forward and get_bboxes, mmdet3d v0.17 output_to_nusc_box):
    order (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy), w l h = nuScenes wlh (no swap), cz the box
    centre (get_bboxes subtracts h/2 for mmdet3d's bottom-centre boxes, which add it back on export),
    velocity in the lidar frame, the same 10 classes in the same order.
    """
    out = t.clone()
    out[6], out[7] = -t[7], -t[6]
    return out


def is_official_checkpoint(obj):
    """True for mmcv's checkpoint layout ({'state_dict': {...}, 'meta': ...}) or a bare official state_dict."""
    if not isinstance(obj, dict) or 'model' in obj:
        return False
    state = obj.get('state_dict', obj)
    return isinstance(state, dict) and len(state) > 0 and all(
        isinstance(k, str) and k.startswith(('img_backbone.', 'img_neck.', 'pts_bbox_head.')) for k in state)


def read_checkpoint(path):
    """torch.load(path, weights_only=True) -> the loaded object; ValueError (one line) if it cannot be read.
    The one checked reader of a checkpoint file (config.load_checkpoint reads through it too)."""
    if not os.path.isfile(path):
        raise ValueError(f'{path}: no such file')
    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except Exception as e:  # truncated, corrupt, not a torch file, or an object weights_only refuses
        msg = (str(e).strip().splitlines() or [''])[0][:200]
        raise ValueError(f'{path}: cannot be read with torch.load(weights_only=True) ({type(e).__name__}: {msg})') \
            from None


def _check_layout(state, expected, source):
    """{official name: this model's name} for every name of `expected`; ValueError at the first unknown or missing
    key of the official state (a file of another preset or a model with modules BEVFormer does not have)."""
    names = {}
    for name in expected:
        off = official_name(name)
        if off is None:
            raise ValueError(f'{source}: this config\'s {name!r} has no counterpart in the official layout')
        names[off] = name
    unknown = [k for k in state if k not in names and k != OFFICIAL_CODE_WEIGHTS]
    missing = [k for k in list(names) + [OFFICIAL_CODE_WEIGHTS] if k not in state]
    for what, keys in (('unknown key', unknown), ('missing key', missing)):
        if keys:
            more = f' (and {len(keys) - 1} more)' if len(keys) > 1 else ''
            raise ValueError(f'{source}: {what} {keys[0]!r}{more} for this config (a file of another preset?)')
    return names


def official_state_dict(obj, cfg, source='checkpoint', model=None):
    """An official checkpoint (read_checkpoint's object) -> (state_dict for BEVFormer(cfg), report lines).

    Every name of the model (`model`, or BEVFormer(cfg) built here) must come from exactly one official key with
    the same shape; the official code_weights must equal cfg.code_weights and is then dropped; floating tensors
    are cast to the model's dtype (an fp16 file loads too); the yaw rows are converted (official_yaw_rows).
    ValueError naming `source` and the first unknown, missing or misshapen key otherwise.
    """
    if not is_official_checkpoint(obj):
        raise ValueError(f'{source}: not an official BEVFormer checkpoint (no mmcv state_dict of '
                         f'img_backbone./img_neck./pts_bbox_head. keys)')
    if model is not None and (not isinstance(model, bevformer.BEVFormer) or model.cfg != cfg):
        raise TypeError('model must be a BEVFormer built from cfg')
    state, meta = obj.get('state_dict', obj), obj.get('meta') if 'state_dict' in obj else None
    meta = meta if isinstance(meta, dict) else {}
    classes = meta.get('CLASSES')
    if classes is not None and tuple(classes) != CLASS_NAMES[:cfg.num_classes]:
        raise ValueError(f'{source}: its classes {tuple(classes)} are not the project order {CLASS_NAMES}')
    expected = {k: (tuple(v.shape), v.dtype) for k, v in (model or bevformer.BEVFormer(cfg)).state_dict().items()}
    names = _check_layout(state, expected, source)
    cw = state[OFFICIAL_CODE_WEIGHTS]
    if not isinstance(cw, torch.Tensor) or tuple(cw.shape) != (len(cfg.code_weights),) or not torch.allclose(
            cw.double(), torch.tensor(cfg.code_weights, dtype=torch.float64)):
        raise ValueError(f'{source}: {OFFICIAL_CODE_WEIGHTS} = {cw.tolist() if isinstance(cw, torch.Tensor) else cw} '
                         f'differs from the config\'s code_weights {list(cfg.code_weights)}')
    out, values = {}, 0
    for off, name in names.items():
        t, (shape, dtype) = state[off], expected[name]
        if not isinstance(t, torch.Tensor):
            raise ValueError(f'{source}: key {off!r} holds a {type(t).__name__}, not a tensor')
        if tuple(t.shape) != shape:
            raise ValueError(f'{source}: key {off!r} has shape {tuple(t.shape)}, this config needs {shape} '
                             f'for {name!r} (a file of another preset?)')
        if t.is_floating_point() != dtype.is_floating_point:
            raise ValueError(f'{source}: key {off!r} has dtype {t.dtype}, this config needs {dtype}')
        t = t.detach().to(dtype)
        out[name] = official_yaw_rows(t) if re.fullmatch(_YAW_ROWS, name) else t
        values += t.numel()
    yaw = sum(1 for n in out if re.fullmatch(_YAW_ROWS, n))
    report = [f'{len(out)} tensors mapped one to one ({values:,} values); {OFFICIAL_CODE_WEIGHTS} '
              f'{[round(x, 4) for x in cw.tolist()]} equals the config and is dropped',
              f'yaw rows 6, 7 of the last layer of {yaw // 2} reg branches (weight, bias) converted to the devkit '
              f'yaw: sin, cos of yaw = -row 7, -row 6']
    shown = {k: meta[k] for k in ('mmcv_version', 'mmdet3d_version', 'exp_name', 'epoch', 'iter', 'time') if k in meta}
    if shown or classes is not None:
        report.append(f'meta: {shown}' + ('; CLASSES match the project order' if classes is not None else ''))
    return out, report


def load_official(path, cfg, model=None):
    """The official BEVFormer checkpoint at `path` -> a state_dict for BEVFormer(cfg) (strict load).

    Evaluate it with OfficialBEVFormer(cfg): the temporal behaviours the weights were trained with.
    model: a BEVFormer(cfg) to read the expected names and shapes from (default: one is built here).
    """
    return official_state_dict(read_checkpoint(path), cfg, str(path), model)[0]


def as_train_checkpoint(obj, path, train_cfg, model_cfg):
    """An official checkpoint -> a checkpoint dict of train.py's layout for --eval-only (config.load_checkpoint):
    the weights mapped onto BEVFormer(model_cfg), marked 'official' (evaluated by OfficialBEVFormer), no GT
    modules, no optimizer, the preset 'bevformer-tiny' and the meta's iteration as its step."""
    state, _ = official_state_dict(obj, model_cfg, f'checkpoint {path}')
    meta = obj.get('meta') if isinstance(obj.get('meta'), dict) else {}
    return {'model': state, 'gt_modules': {}, 'optimizer': None, 'scheduler': None, 'rng': [], 'official': True,
            'step': meta['iter'] if isinstance(meta.get('iter'), int) else 0,
            'config': {'preset': 'bevformer-tiny', 'train': asdict(train_cfg), 'model': asdict(model_cfg)}}


#### Command line ####


def main(argv=None):
    """Map an official checkpoint onto OfficialBEVFormer(preset), report; --save OUT.pt writes
    {'model': state_dict, 'config': BEVFormerConfig fields}, read back with torch.load(OUT, weights_only=True)
    and no mm* package. Exit 0, or 2 with one line on stderr."""
    p = Parser(prog='official.py', description='Map the official BEVFormer checkpoint (mmcv layout) onto '
               "bevformer.py's BEVFormer and report; the weights then load with strict=True.")
    p.add_argument('ckpt', help='the official checkpoint, e.g. bevformer_tiny_epoch_24.pth')
    p.add_argument('--save', help='write the mapped state_dict and its config to this .pt file')
    p.add_argument('--preset', default='bevformer-tiny', help='model preset (default bevformer-tiny)')
    args = p.parse_args(argv)
    try:
        cfg = bevformer.get_config(args.preset)
        sd, report = official_state_dict(read_checkpoint(args.ckpt), cfg, args.ckpt)
    except (ValueError, TypeError) as e:
        print(f'official.py: {e}', file=sys.stderr)
        return 2
    print(f'{args.ckpt} -> OfficialBEVFormer({args.preset}): every name and shape of its state_dict')
    for line in report:
        print(f'  {line}')
    if args.save:
        buf = io.BytesIO()
        torch.save({'model': sd, 'config': asdict(cfg)}, buf)
        try:
            write_atomic(args.save, buf.getvalue())
        except OSError as e:
            print(f'official.py: cannot write {args.save} ({e.strerror or e})', file=sys.stderr)
            return 2
        print(f'saved {args.save}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
