"""export.py: the smoke model as an ONNX graph of standard operators, onnxruntime against PyTorch frame by frame
(history on the second), train.py --eval-only --onnx against --eval-only --ckpt, and the bad inputs."""
import json
import os
import sys

import pytest
import torch

onnx = pytest.importorskip('onnx')  # the ONNX extra (requirements-onnx.txt; CI installs it)
pytest.importorskip('onnxruntime')

import bevformer  # noqa: E402
import config  # noqa: E402
import evaluate  # noqa: E402
import export  # noqa: E402
import train  # noqa: E402


@pytest.fixture(scope='module')
def graph(smoke, tmp_path_factory):
    """(path of the smoke run's checkpoint exported, the checkpoint path, export's figures), exported once."""
    ckpt = os.path.join(smoke[0], 'checkpoint.pt')
    path = str(tmp_path_factory.mktemp('onnx') / 'smoke.onnx')
    lines = []
    rc = export.main(['--ckpt', ckpt, '--out', path])
    assert rc == 0
    return path, ckpt, lines


def test_graph_has_standard_operators_fixed_inputs_and_the_run_config(graph):
    path, ckpt, _ = graph
    model = onnx.load(path)
    assert all(n.domain in ('', 'ai.onnx') for n in model.graph.node)
    assert {'GridSample', 'TopK', 'Conv'} <= {n.op_type for n in model.graph.node}
    assert [i.name for i in model.graph.input] == list(export.GRAPH_INPUTS)
    assert [o.name for o in model.graph.output] == list(export.GRAPH_OUTPUTS)
    shape = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    saved = config.load_checkpoint(ckpt)
    assert shape == [1, 6, 3, *saved['config']['model']['img_size']]
    meta = json.loads({p.key: p.value for p in model.metadata_props}['clip_bevformer'])
    assert meta['train'] == json.loads(json.dumps(saved['config']['train'])) and meta['step'] == saved['step']


def test_onnxruntime_follows_pytorch_over_a_video_with_history(graph):
    """OnnxInference against evaluate.VideoInference on the smoke val split's frames in order: the same
    boxes, scores and labels, and the BEV carried from frame to frame (history from the second frame on)."""
    path, ckpt, _ = graph
    saved = config.load_checkpoint(ckpt)
    cfg = config.config_from_checkpoint(saved, ckpt)
    model = config.build_model(cfg)
    model.load_state_dict(saved['model'])
    ds = train.synthetic_split(cfg, 'val')
    assert ds[1]['prev_token'] == ds[0]['sample_token']
    ort = list(evaluate.infer_video(export.OnnxInference(path, model.cfg), ds, range(3), 'cpu'))
    pt = list(evaluate.infer_video(model, ds, range(3), 'cpu'))
    for (_, _, a, bev_a), (_, _, b, bev_b) in zip(ort, pt):
        assert torch.equal(a['labels'], b['labels'])
        torch.testing.assert_close(a['scores'], b['scores'], rtol=0, atol=1e-5)
        torch.testing.assert_close(a['boxes'], b['boxes'], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(bev_a, bev_b, rtol=0, atol=1e-4)
    # the history matters: the second frame without it gives another BEV
    first = ds[0]
    img, l2i = first['img'][None], first['lidar2img'].float()[None]
    with torch.no_grad():
        plain = model.eval()(img, l2i, torch.zeros(1, 18))['bev']
    assert not torch.allclose(plain, pt[1][3], atol=1e-3)


def test_the_graph_computes_scas_rebatched_length_at_run_time(tmp_path):
    """SCA rebatches the queries each camera hits, a length of the data: rigs with other hit counts than the
    export's frames (focal lengths x 0.5: more hits, x 2: fewer; every point behind the cameras: none, the length
    clamped to 1) give PyTorch's BEV and head outputs, run after run at two threads (the tiny preset, random
    weights: at the smoke size onnxruntime's scatter would not race if SCA wrote a row twice in one)."""
    torch.manual_seed(0)
    model = config.build_model(config.TRAIN_PRESETS['tiny']).eval()
    path = str(tmp_path / 'tiny.onnx')
    export.export(model, path, {'preset': 'tiny'}, log=lambda m: None)
    cfg = model.cfg
    (img, lidar2img, *rest), _ = export.frames(cfg)
    ref = bevformer.reference_points_3d(cfg.bev_h, cfg.bev_w, cfg.num_z_anchors, 1, 'cpu', torch.float32)

    def longest(l2i):  # the rebatched length: the most queries one camera hits
        return int(bevformer.point_sampling(ref, cfg.pc_range, l2i, img.shape[-2:])[1].any(-1).sum(-1).max())

    wide, narrow, away = lidar2img.clone(), lidar2img.clone(), lidar2img.clone()
    wide[:, :, :2] *= 0.5                                             # u, v about the image corner
    narrow[:, :, :2] *= 2
    away[:, :, 2] = torch.tensor([0.0, 0.0, 0.0, -1.0])              # depth -1 everywhere
    lengths = [longest(m) for m in (wide, lidar2img, narrow, away)]
    assert lengths[0] > lengths[1] > lengths[2] > lengths[3] == 0
    step = export.ort_step(export.onnx_session(path, threads=2))  # SCA's scatter-back must not race
    for l2i in (wide, lidar2img, narrow, away):
        with torch.no_grad():
            want = export.OneFrame(model)(img, l2i, *rest)
        for _ in range(3):
            got = step(img, l2i, *rest)
            for name in ('bev', 'cls_logits', 'box_code'):
                a, b = (t[export.GRAPH_OUTPUTS.index(name)] for t in (want, got))
                assert export.scaled_error(a, b) <= export.TOLERANCE, name


def test_eval_only_onnx_gives_the_checkpoints_metrics(graph, tmp_path, call_main):
    path, ckpt, _ = graph
    outs = {}
    for flag, target in (('--onnx', path), ('--ckpt', ckpt)):
        out = tmp_path / flag[2:]
        rc, _, err = call_main(train.main, '--eval-only', flag, target, '--out', str(out))
        assert rc == 0, err
        outs[flag] = json.load(open(out / 'metrics_val.json'))
    for key in ('nd_score', 'mean_ap'):
        assert abs(outs['--onnx'][key] - outs['--ckpt'][key]) <= 1e-3
    assert json.load(open(tmp_path / 'onnx' / 'summary_eval.json'))['inference_parameters'] == \
        json.load(open(tmp_path / 'ckpt' / 'summary_eval.json'))['inference_parameters']


def test_verification_fails_with_one_line_when_the_graph_differs(graph, monkeypatch):
    path, ckpt, _ = graph
    saved = config.load_checkpoint(ckpt)
    model = config.build_model(config.config_from_checkpoint(saved, ckpt))
    model.load_state_dict(saved['model'])
    assert max(export.verify(path, model.eval()).values()) <= export.TOLERANCE
    with torch.no_grad():
        model.reg_branches[-1][-1].bias += 1e-2          # PyTorch is now another model than the graph
    with pytest.raises(ValueError, match=r"^.*smoke.onnx: onnxruntime differs from PyTorch on frame 0 output 'box_code'"):
        export.verify(path, model)


@pytest.mark.parametrize('argv, message', [
    (['--ckpt', 'no/such.pt'], 'does not exist'),
    (['--preset', 'nope'], '--preset'),
    (['--ckpt', 'x.pt', '--preset', 'smoke'], 'not allowed with'),
])
def test_bad_exports_exit_2_with_one_line(argv, message, tmp_path, call_main):
    rc, _, err = call_main(export.main, *argv, '--out', str(tmp_path / 'x.onnx'))
    assert rc == 2 and message in err and err.count('\n') == 1 and 'Traceback' not in err, err
    assert not os.path.exists(tmp_path / 'x.onnx')


def test_another_presets_graph_and_a_missing_extra_one_line(graph, tmp_path, call_main, monkeypatch):
    path, _, _ = graph
    rc, _, err = call_main(train.main, '--eval-only', '--onnx', path, '--tiny')
    assert rc == 2 and "is of preset 'smoke', not 'tiny'" in err and err.count('\n') == 1, err
    not_a_graph = tmp_path / 'x.onnx'
    not_a_graph.write_bytes(b'not a graph')
    rc, _, err = call_main(train.main, '--eval-only', '--onnx', str(not_a_graph))
    assert rc == 2 and 'cannot be read' in err and err.count('\n') == 1, err
    monkeypatch.setitem(sys.modules, 'onnxruntime', None)   # as if the extra were not installed
    for main, argv in ((export.main, ['--preset', 'smoke', '--out', str(tmp_path / 'y.onnx')]),
                       (train.main, ['--eval-only', '--onnx', path])):
        rc, _, err = call_main(main, *argv)
        assert rc == 2 and 'pip install -r requirements-onnx.txt' in err and err.count('\n') == 1, err
