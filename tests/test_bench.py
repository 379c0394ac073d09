"""bench.py: every benchmark runs at a smoke size (seconds) and prints its figures in the format its docstring and
the README quote. The timings themselves are not checked (bench.py is where speed is measured, not the suite)."""
import re

import pytest

import bench
import config

NUM = r'[0-9]+(\.[0-9]+)?'
# benchmark -> (smoke-size arguments, patterns its output must hold, the packages it needs)
SMOKE = {
    'metrics_eval': (dict(sizes=(3, 6), repeats=1), [
        rf'nuscenes_metrics\.py, 3 samples × 40 GT × 100 predictions: {NUM} s \({NUM} ms/sample\)',
        rf'nuscenes_metrics\.py, 6 samples', r'devkit: not timed|nuscenes-devkit 1\.2\.0 whole process, 6 samples']),
    'scenes_sample': (dict(num_scenes=1, frames=2, every=1, repeats=1), [
        rf'ds\[i\] \(render \+ normalize\) +{NUM} ms/sample', rf'meta\(i\), num_pts cached +{NUM} ms/sample',
        rf'world generation +{NUM} ms/scene \(2 keyframes\)']),
    'nuscenes_sample': (dict(frames=1, export_scale=0.2, repeats=1), [
        rf'6 JPEGs of 320x180, mean {NUM} kB', rf'ds\[i\] \(320x180 JPEG -> 480x270, normalized\) +{NUM} ms/sample',
        rf'meta\(i\) \(no image\) +{NUM} ms/sample']),
    'sca_tsa_scaling': (dict(sides=(8, 16), repeats=1), [
        rf'Q = 8² = +64: TSA +{NUM} ms', rf'Q = 16² = +256: TSA', rf'TSA fitted exponent \(time ∝ Q\^k\): k = -?{NUM}',
        rf'SCA fitted exponent']),
    'tiny_step': (dict(overrides={**config.TRAIN_PRESETS['smoke'].model_overrides, 'img_size': (96, 160)},
                       repeats=1), [
        rf'images 160x96 \(scale 0\.1\)', rf'B = 1: forward +{NUM} ms/sample, forward\+backward +{NUM} ms/sample',
        rf'B = 2: forward', rf'training-like step \(1 history frame\(s\) \+ current, B = 1\): +{NUM} ms']),
    'matcher_gt_flow': (dict(queries=30, gt=5, width=32, repeats=1), [
        rf'match_batch, one layer \(B=2, Q=30, G=5/sample\): {NUM} ms', rf'detection_losses, 6 layers incl\. matching',
        rf'GT-BEV loss forward\+backward \(N=10, grid 4\): {NUM} ms',
        rf'GT-QI self-attention mask of the \[learned ‖ GT\] pass \(B=2, Q=30, G=5\): {NUM} ms']),
    'lm_gt_encoders': (dict(sentences=4, preset='smoke', small=True, rounds=1), [
        rf'minilm  D =  384: +{NUM} sentences/s', rf'clip +D = +64: +{NUM} sentences/s', r'gpt2 +D = +64',
        rf'precompute minilm semantic, 3 train samples',
        rf'smoke train step: mlp {NUM} ms, minilm \(cached\) {NUM} ms, ratio {NUM}']),
    'onnx_inference': (dict(presets=('smoke',), repeats=1), [
        rf'smoke: onnxruntime {NUM} ms, PyTorch eager {NUM} ms per frame \({NUM}x\), 2 threads, batch 1']),
    'train_step': (dict(preset='smoke', frames=2, repeats=1), [
        rf'smoke: torch threads [0-9]+, median step {NUM} ms over 1 steps on 2 cached frames',
        rf'history BEV \(no grad\) +{NUM} ms +{NUM} %', rf'AdamW +{NUM} ms']),
}
NEEDS = {'lm_gt_encoders': 'transformers', 'onnx_inference': 'onnxruntime'}


def test_every_benchmark_has_a_smoke_size():
    assert set(SMOKE) == set(bench.BENCHES)


@pytest.mark.parametrize('name', sorted(SMOKE))
def test_benchmark_runs_at_smoke_size_and_prints_its_figures(name, capsys):
    if name in NEEDS:
        pytest.importorskip(NEEDS[name])
    kwargs, patterns = SMOKE[name]
    bench.BENCHES[name](**kwargs)
    out = capsys.readouterr().out
    missing = [p for p in patterns if not re.search(p, out)]
    assert not missing, f'{missing}\n{out}'


def test_main_runs_the_named_benchmarks_and_rejects_unknown_ones(call_main):
    rc, _, err = call_main(bench.main, 'no_such_benchmark')
    assert rc == 2 and 'unknown benchmark' in err and err.count('\n') == 1


def test_overrides_reach_train_step_and_bad_ones_are_one_line(capsys, monkeypatch):
    """`python bench.py train_step --key=value`: the overrides go to train_step; for another benchmark, or a key
    train.py does not know, one line on stderr and exit 2."""
    seen = []
    monkeypatch.setitem(bench.BENCHES, 'train_step', lambda overrides=(): seen.append(list(overrides)))
    assert bench.main(['train_step', '--image_crop_top=0']) == 0 and seen == [['--image_crop_top=0']]
    assert bench.main(['metrics_eval', '--lr=1']) == 2
    monkeypatch.undo()
    assert bench.main(['train_step', '--no_such_key=1']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and 'alone' in err[0] and 'no_such_key' in err[1]
