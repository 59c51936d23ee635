"""Prediction grids and timelines."""

import numpy as np

from topocli.backends import create_backend
from topocli.core.images import read_rgb
from topocli.data.native import load_dataset
from topocli.eval.pictures import GREEN, RED, is_correct, prediction_grid, timeline_plot
from topocli.eval.runner import run_backend


def test_grid_frames_each_answer_green_or_red_by_the_ground_truth(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    seqs = ds.sequences(["test"])
    run = run_backend(create_backend("sad"), ds, seqs, spec="sad")
    out = prediction_grid(ds, run, tmp_path / "g.png", n_queries=3, k=4, height=48)
    grid = read_rgb(out)
    s = run.sequences[0]
    g = ds.environments[s.env_id].graph
    h, w = g.load_view(0).shape[:2]
    qw = round(w * 48 / h)
    assert grid.shape[0] == 3 * (48 + 2 * 14 + 4 + 6)  # image, two caption lines, gap
    picks = [(q, i) for q in run.sequences for i in range(len(q.frame)) if q.gt_macro[i] >= 0]
    sel = [picks[j] for j in np.linspace(0, len(picks) - 1, 3).astype(int)]
    greens = 0
    for row, (q, i) in enumerate(sel):
        for c, m in enumerate(q.ranking[i][:4]):
            x = qw + 48 // 6 + c * (qw + 4)
            pixel = tuple(int(v) for v in grid[row * 86, x + 1])  # rows 48 + 32 + 6 px
            want = GREEN if is_correct(q, i, int(m), g.macro_of) else RED
            assert pixel == want, (row, c, pixel, want)
            greens += want == GREEN
    assert 0 < greens < 12  # both colours occur: the check can fail either way


def test_timeline_writes_one_panel_per_sequence(tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    run = run_backend(create_backend("sad"), ds, ds.sequences(["test"]), spec="sad")
    out = timeline_plot(run, ds, tmp_path / "t.png")
    img = read_rgb(out)
    assert img.shape[0] > 200 and not (tmp_path / "t.png.tmp.png").exists()
