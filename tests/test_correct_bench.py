"""`liplab bench correct`: the overlapped stream equals the sequential loop bitwise; the quick suite runs.

(The figures are measured by the bench, not here.)"""

import threading

import numpy as np

from liplab.bench.suite_correct import correct_stream


def test_correct_stream_is_the_sequential_loop_bitwise():
    rng = np.random.default_rng(0)
    W = rng.normal(size=(7, 50)).astype(np.float32)
    batches = [rng.normal(size=(4 + k, 5)) for k in range(5)]
    threads = set()

    def features(C):
        return np.tanh(C @ np.arange(1.0, 36.0).reshape(5, 7))

    def predict(X):
        threads.add(threading.current_thread().name)
        return X.astype(np.float32) @ W

    def reconstruct(C, layer):
        return C.sum(axis=1, keepdims=True) + layer.astype(np.float64)

    seq = [reconstruct(C, predict(features(C))) for C in batches]
    out = correct_stream(batches, features, predict, reconstruct)
    assert len(out) == len(seq)
    for a, b in zip(out, seq):
        np.testing.assert_array_equal(a, b)
    assert any(name.startswith("liplab-rbf") for name in threads)   # the RBF ran on the worker thread
    assert correct_stream([], features, predict, reconstruct) == []


def test_bench_correct_quick(cli, tmp_path):
    report = tmp_path / "performance.md"
    code, out, err = cli("bench", "correct", "--quick", "--report", report)
    assert code == 0, err
    text = report.read_text()
    assert "<!-- bench:correct -->" in text
    for what in ("stream of", "one frame", "split: RBF", "decode", "triangular solves", "FLOP limit"):
        assert what in text, what
    assert "bitwise identical to the sequential loop: yes" in text
    assert "contour search (compiled)" in text and "`search_contours_reference` here: yes" in text
