"""BEVFormer as one ONNX graph of standard operators that plain onnxruntime runs: one frame's inference.

    python export.py --ckpt runs/tiny-clip/checkpoint.pt --out tiny.onnx          # a train.py checkpoint
    python export.py --preset bevformer-tiny --out bevformer_tiny.onnx            # random weights
    python export.py --official bevformer_tiny_epoch_24.pth --out official.onnx   # the official weights
    python train.py --eval-only --onnx tiny.onnx                                  # the val split in onnxruntime

Needs the ONNX extra: pip install -r requirements-onnx.txt (onnx, onnxruntime, onnxscript).

The graph (GRAPH_INPUTS -> GRAPH_OUTPUTS), batch and image size fixed at export (the config's img_size):
  img (B, N, 3, H, W) float32, normalized and zero-padded; lidar2img (B, N, 4, 4) float32; can_bus (B, 18)
  float32 in the model's delta form (bevformer.can_bus_deltas); prev_bev (B, Q, C) float32 (anything where
  prev_exists is False); prev_exists (B,) bool
  -> bev (B, Q, C) (the next frame's prev_bev); cls_logits (B, Nq, K) and box_code (B, Nq, 10) of the last
  decoder layer; boxes (B, k, 9), scores (B, k), labels (B, k) int64: bevformer.top_k_decode, k = min(max_num,
  Nq·K), before the centre-range filter (a data-dependent size: bevformer.results_in_range applies it).
The model is exported as it runs in PyTorch, SCA's rebatching included (its per-camera length is computed in the
graph at run time, a data-dependent shape onnxruntime handles), by torch's dynamo exporter at opset 18. After
writing, the graph runs in onnxruntime on two frames (the first without history, the second with the first's BEV)
and each output must equal PyTorch's within TOLERANCE of that output's scale (max |PyTorch|, at least 1), or the
export fails with one line. The run's config travels in the graph's metadata: train.py --onnx reads it and runs the
graph through OnnxInference, evaluate.VideoInference's history with the graph for the model.
"""
import contextlib
import io
import json
import os
import sys
import time
import warnings
from dataclasses import asdict

import torch

import bevformer
import config
import evaluate
import official
from utils import Parser, write_atomic

GRAPH_INPUTS = ('img', 'lidar2img', 'can_bus', 'prev_bev', 'prev_exists')
GRAPH_OUTPUTS = ('bev', 'cls_logits', 'box_code', 'boxes', 'scores', 'labels')
OPSET = 18
TOLERANCE = 2e-5  # max |onnxruntime − PyTorch| / max(1, max |PyTorch|) per output (measured ≤ 2e-6: random weights)
EXTRA = 'pip install -r requirements-onnx.txt'


class OneFrame(torch.nn.Module):
    """The exported computation: BEVFormer.forward on one frame, its last decoder layer, top_k_decode."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, img, lidar2img, can_bus, prev_bev, prev_exists):
        out = self.model(img, lidar2img, can_bus, prev_bev, prev_exists)
        cls_logits, box_code = out['cls_logits'][-1], out['box_code'][-1]
        return (out['bev'], cls_logits, box_code, *bevformer.top_k_decode(cls_logits, box_code, self.model.cfg.max_num))


def frames(cfg, batch_size=1, seed=0):
    """Two frames of random inputs of the model's shapes: the second has the first's ego motion and history."""
    img, lidar2img, can_bus = bevformer.random_inputs(cfg, batch_size, generator=torch.Generator().manual_seed(seed))
    Q, C = cfg.bev_h * cfg.bev_w, cfg.embed_dims
    first = (img, lidar2img, torch.zeros_like(can_bus), torch.zeros(batch_size, Q, C),
             torch.zeros(batch_size, dtype=torch.bool))
    return first, (torch.flip(img, [-1]), lidar2img, can_bus, None, torch.ones(batch_size, dtype=torch.bool))


def run_pair(step, cfg, batch_size=1):
    """The outputs of `step` (inputs -> the six outputs) on frames(): the second frame's prev_bev is the first's bev."""
    first, second = frames(cfg, batch_size)
    a = step(*first)
    return a, step(*second[:3], a[0], second[4])


def need_extra():
    """Import onnx and onnxruntime, or ImportError naming the install command."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ImportError(f'export.py needs the ONNX extra ({e.name} is missing): {EXTRA}') from None


def ort_step(sess):
    """onnxruntime as a step function of torch tensors (GRAPH_INPUTS -> GRAPH_OUTPUTS)."""
    def step(*inputs):
        feed = {n: t.numpy() for n, t in zip(GRAPH_INPUTS, inputs)}
        return tuple(torch.from_numpy(v) for v in sess.run(list(GRAPH_OUTPUTS), feed))
    return step


def onnx_session(path, threads=0):
    """An onnxruntime CPU session of the graph at `path` (threads 0: onnxruntime's default); UsageError (one line)
    naming the ONNX extra when onnxruntime is missing, or the file when it cannot be read."""
    try:
        import onnxruntime
    except ImportError:
        raise config.UsageError(f'evaluating an ONNX graph needs the ONNX extra: {EXTRA}') from None
    opts = onnxruntime.SessionOptions()
    if threads:
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    if not os.path.isfile(path):
        raise config.UsageError(f'ONNX graph {path} does not exist')
    try:
        return onnxruntime.InferenceSession(path, opts, providers=['CPUExecutionProvider'])
    except Exception as e:  # onnxruntime's own errors: not a graph, a truncated file
        first = str(e).splitlines()[0][:200]
        raise config.UsageError(f'ONNX graph {path} cannot be read ({type(e).__name__}: {first})') from None


def onnx_checkpoint(path):
    """A graph of export.py -> the checkpoint-like dict resolve_run checks (its config and step, from the graph's
    metadata); config.UsageError (one line) for a graph export.py did not write."""
    meta = onnx_session(path).get_modelmeta().custom_metadata_map
    try:
        saved = json.loads(meta['clip_bevformer'])
        return {'config': {k: saved[k] for k in ('preset', 'train', 'model')}, 'step': saved['step'], 'onnx': True,
                'official': bool(saved.get('official')), 'inference_parameters': saved.get('inference_parameters')}
    except (KeyError, ValueError, TypeError):
        raise config.UsageError(f'ONNX graph {path} holds no export.py config (metadata clip_bevformer)') from None


class OnnxInference(evaluate.VideoInference):
    """evaluate.VideoInference through a graph of export.py in onnxruntime: the same history and can_bus rules
    (official.py's for a graph of official weights), the graph's positional inputs (img, lidar2img, can_bus,
    prev_bev, prev_exists) and outputs (bev, cls_logits, box_code, boxes, scores, labels), the centre-range filter
    of get_bboxes applied here."""

    def __init__(self, path, cfg, threads=0, official_weights=False):
        model_class = official.OfficialBEVFormer if official_weights else bevformer.BEVFormer
        super().__init__(None, cfg, model_class.history_deltas)  # the can_bus rule of the model the graph holds
        self.session = onnx_session(path, threads)
        inputs = self.session.get_inputs()
        self.names, self.img_shape = [i.name for i in inputs], tuple(inputs[0].shape)

    def frame(self, img, lidar2img, can_bus, prev_bev, exists):
        if tuple(img.shape) != self.img_shape:
            raise config.UsageError(f'the ONNX graph takes img {self.img_shape}, this split gives {tuple(img.shape)}')
        if prev_bev is None:
            prev_bev = torch.zeros(img.shape[0], self.cfg.bev_h * self.cfg.bev_w, self.cfg.embed_dims)
        feed = {n: t.cpu().numpy() for n, t in zip(self.names, (img, lidar2img, can_bus, prev_bev, exists))}
        bev, _, _, *decoded = (torch.from_numpy(o) for o in self.session.run(None, feed))
        return bevformer.results_in_range(*decoded), bev


def scaled_error(want, got):
    """max |got − want| / max(1, max |want|): an output's error relative to its scale (0 for empty outputs)."""
    return float((got - want).abs().max()) / max(1.0, float(want.abs().max())) if want.numel() else 0.0


def verify(path, model):
    """onnxruntime against PyTorch on two frames -> {output: max |Δ| / max(1, max |PyTorch|)}; ValueError (one
    line) for an output beyond TOLERANCE. Decoded boxes and labels are compared at the ranks whose score stands
    apart from its neighbours' by more than the tolerance (a near-tie may rank either way in either runtime)."""
    with torch.no_grad():
        want = run_pair(OneFrame(model), model.cfg)
    got = run_pair(ort_step(onnx_session(path)), model.cfg)
    worst = {}
    for f, (w, g) in enumerate(zip(want, got)):
        scores = w[GRAPH_OUTPUTS.index('scores')].double()
        gap = torch.full_like(scores, float('inf'))
        gap[:, 1:] = scores[:, :-1] - scores[:, 1:]
        apart = (gap > 10 * TOLERANCE) & torch.cat([gap[:, 1:], torch.full_like(gap[:, :1], float('inf'))], 1).gt(
            10 * TOLERANCE)                                                            # (B, k): unambiguous ranks
        for name, a, b in zip(GRAPH_OUTPUTS, w, g):
            a, b = a.double(), b.double()
            if name in ('boxes', 'labels'):
                a, b = a[apart], b[apart]
            err = scaled_error(a, b)
            worst[name] = max(worst.get(name, 0.0), err)
            if not err <= TOLERANCE:
                raise ValueError(f'{path}: onnxruntime differs from PyTorch on frame {f} output {name!r} by '
                                 f'{err:.2e} of its scale (tolerance {TOLERANCE:g})')
    return worst


def op_types(path):
    """(domain, op type) of every node of the graph, sorted: all in the standard domain ('') for onnxruntime."""
    import onnx
    return sorted({(n.domain, n.op_type) for n in onnx.load(path).graph.node})


def export(model, path, meta, log=print):
    """Write `model` (a BEVFormer, or OfficialBEVFormer) as the one-frame graph to `path` atomically, with `meta` (a
    train.py checkpoint's 'config' dict, step and source) in its metadata; verify it -> verify's figures."""
    need_extra()
    import onnx
    model = model.eval()
    first, _ = frames(model.cfg)
    t0 = time.time()
    buf, chatter = io.BytesIO(), io.StringIO()
    with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(chatter), \
            contextlib.redirect_stderr(chatter):  # the exporter's progress lines and warnings
        warnings.simplefilter('ignore')
        program = torch.onnx.export(OneFrame(model), first, dynamo=True, opset_version=OPSET,
                                    input_names=list(GRAPH_INPUTS), output_names=list(GRAPH_OUTPUTS), verbose=False)
    proto = program.model_proto
    meta = {**meta, 'inference_parameters': sum(p.numel() for p in model.parameters())}
    onnx.helper.set_model_props(proto, {'clip_bevformer': json.dumps(meta)})
    onnx.save(proto, buf)
    write_atomic(path, buf.getvalue())
    log(f'wrote {path} ({len(buf.getvalue()) / 2 ** 20:.1f} MiB, opset {OPSET}) in {time.time() - t0:.0f} s')
    bad = [f'{d}:{op}' for d, op in op_types(path) if d not in ('', 'ai.onnx')]
    if bad:
        raise ValueError(f'{path}: non-standard operators {", ".join(bad)}')
    worst = verify(path, model)
    log('onnxruntime = PyTorch on two frames, max |Δ| / scale: ' + ', '.join(f'{k} {v:.1e}' for k, v in worst.items()))
    return worst


#### Command line ####


def source(args):
    """(model, config dict for the metadata) of --ckpt, --official or --preset."""
    if args.preset:
        cfg = config.TRAIN_PRESETS[args.preset]
        torch.manual_seed(0)
        model = config.build_model(cfg)
        return model, {'preset': args.preset, 'train': asdict(cfg), 'model': asdict(model.cfg), 'step': 0,
                       'source': f'--preset {args.preset} (random weights)'}
    ckpt = config.load_checkpoint(args.ckpt or args.official)
    if args.official and not ckpt.get('official'):
        raise config.UsageError(f'{args.official} is not an official BEVFormer checkpoint (give it with --ckpt)')
    cfg = config.config_from_checkpoint(ckpt, args.ckpt or args.official)
    model = config.build_model(cfg, official_weights=bool(ckpt.get('official')))
    model.load_state_dict(ckpt['model'])
    return model, {**ckpt['config'], 'step': ckpt['step'], 'official': bool(ckpt.get('official')),
                   'source': os.path.abspath(args.ckpt or args.official)}


def main(argv=None):
    p = Parser(prog='export.py', description='Export BEVFormer (one frame, batch 1) as an ONNX graph of standard '
               'operators and verify it with onnxruntime. The image size is fixed at export: the config\'s '
               f'img_size (the padded size its train.py run evaluates at). Needs: {EXTRA}.')
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument('--ckpt', help='a train.py checkpoint (e.g. runs/tiny-clip/checkpoint.pt)')
    what.add_argument('--official', help='the official BEVFormer-tiny checkpoint (official.py)')
    what.add_argument('--preset', choices=sorted(config.TRAIN_PRESETS), help='a train preset with random weights')
    p.add_argument('--out', required=True, help='the .onnx file to write')
    p.add_argument('--threads', type=int, default=0, help='torch threads (0: all cores)')
    args = p.parse_args(argv)
    try:
        need_extra()
        if args.threads:
            torch.set_num_threads(args.threads)
        model, meta = source(args)
        export(model, args.out, meta)
        print('operators: ' + ' '.join(op for _, op in op_types(args.out)))
    except (ImportError, ValueError, TypeError, config.UsageError) as e:
        print(f'export.py: error: {e}', file=sys.stderr)
        return 2
    except OSError as e:
        print(f'export.py: error: cannot write {args.out} ({e.strerror or e})', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
