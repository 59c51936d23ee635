"""`topocli import vpr|loops`: two-traversal and loop-closure layouts, their ground truth
(VPR-Bench .npy through the restricted unpickler, pairs CSV, positions + radius), the
place-recognition Recall@N with both denominators, and malformed inputs."""

import shutil

import numpy as np
import pytest
from helpers import tree_digest as _digest
from helpers import write_image as _image

from topocli.core.errors import InputError
from topocli.data.native import load_dataset
from topocli.data.place_recognition import load_npy, split_loop_closures
from topocli.eval import metrics as M
from topocli.eval.runner import env_metrics
from topocli.graph.io import load_graph


def _vpr_folder(tiny, root):
    """Reference = the test environment's view images (micro order), query = its test
    sequence's frames; positions as CSVs; truth = references within RADIUS of the query (just
    over the farthest on-route query's nearest place)."""
    ds = load_dataset(tiny)
    env = ds.environments["test-000"]
    g, seq = env.graph, env.sequences[0]
    (root / "ref").mkdir(parents=True)
    (root / "query").mkdir()
    ref_pos = []
    for k in range(g.n_micro):
        shutil.copyfile(g.view_path(k), root / "ref" / f"img{k}.png")  # natural order matters
        ref_pos.append(g.positions[g.macro_of[k]])
    q_pos = []
    for k, r in enumerate(seq.records):
        shutil.copyfile(r.rgb, root / "query" / f"q{k}.png")
        q_pos.append(r.pose[:3])
    q_pos.append((50.0, 50.0, 1.0))  # a query far from every reference: no true match
    shutil.copyfile(seq.records[0].rgb, root / "query" / f"q{len(seq.records)}.png")
    for name, pos, prefix in (("ref.csv", ref_pos, "img"), ("query.csv", q_pos, "q")):
        lines = ["image,x,y,z"] + [
            f"{prefix}{k}.png,{p[0]},{p[1]},{p[2]}" for k, p in enumerate(pos)
        ]
        (root / name).write_text("\n".join(lines) + "\n")
    ref_pos, q_pos = np.array(ref_pos), np.array(q_pos)
    d = np.linalg.norm(q_pos[:, None, :2] - ref_pos[None, :, :2], axis=2)
    radius = float(d[:-1].min(axis=1).max()) + 0.05
    truth = [set(np.flatnonzero(row <= radius).tolist()) for row in d]
    return truth, radius


def _vpr_bench_npy(path, truth):
    rows = np.empty((len(truth), 2), dtype=object)
    for q, m in enumerate(truth):
        rows[q] = [q, sorted(m)]
    np.save(path, rows, allow_pickle=True)


def test_vpr_import_three_ground_truth_forms_agree(cli, tiny_dataset, tmp_path):
    src = tmp_path / "src"
    truth, radius = _vpr_folder(tiny_dataset, src)
    assert not truth[-1] and all(truth[:-1])
    _vpr_bench_npy(src / "ground_truth_new.npy", truth)
    pairs = ["query,ref"] + [f"q{q}.png,{r}" for q, m in enumerate(truth) for r in sorted(m)]
    (src / "pairs.csv").write_text("\n".join(pairs) + "\n")
    before = _digest(src)
    outs = {}
    for key, extra in {
        "npy": ["--gt", str(src / "ground_truth_new.npy")],
        "pairs": ["--pairs", str(src / "pairs.csv")],
        "pos": ["--map-positions", str(src / "ref.csv"), "--query-positions",
                str(src / "query.csv"), "--radius-m", str(radius)],
    }.items():  # fmt: skip
        out = tmp_path / key
        r = cli("import", "vpr", "--map", str(src / "ref"), "--query", str(src / "query"),
                "--out", str(out), "--group", "4", *extra)  # fmt: skip
        assert r.code == 0, r.err
        assert "1 without a true match" in r.err
        outs[key] = load_dataset(out)
    assert _digest(src) == before  # the source folder is never modified
    seqs = {k: ds.environments["env-000"].sequences[0] for k, ds in outs.items()}
    for k, s in seqs.items():
        assert [set(m) for m in s.matches] == truth, k
        assert s.records[-1].gt_macro == -1 and s.matches[-1] == ()
    g = outs["pos"].environments["env-000"].graph
    n_ref = len(list((src / "ref").iterdir()))
    assert g.n_micro == n_ref and g.n_macro == -(-n_ref // 4)
    assert [(e.source, e.target) for e in g.edges] == [(i, i + 1) for i in range(g.n_macro - 1)]
    # Micro node k is reference image k in natural order (img2 before img10).
    ref0 = load_graph(tmp_path / "pos" / "envs" / "env-000" / "graph")
    assert np.array_equal(
        np.asarray(__import__("cv2").imread(str(ref0.view_path(10)))),
        np.asarray(__import__("cv2").imread(str(src / "ref" / "img10.png"))),
    )
    # With positions, gt_micro is the nearest true match; metres recorded, policy both.
    doc = outs["pos"]
    assert doc.ground_truth["unmatched"] == "both"
    assert doc.ground_truth["tolerance"] == {"metres": radius}
    assert doc.meta["import"]["no_match_queries"] == 1
    rec = seqs["pos"].records[0]
    assert rec.gt_micro in rec.matches


def test_vpr_compare_prints_place_recognition_recall_both_denominators(cli, tiny_dataset, tmp_path):
    src = tmp_path / "src"
    _, radius = _vpr_folder(tiny_dataset, src)
    out = tmp_path / "vpr"
    r = cli("import", "vpr", "--map", str(src / "ref"), "--query", str(src / "query"),
            "--map-positions", str(src / "ref.csv"), "--query-positions", str(src / "query.csv"),
            "--radius-m", str(radius), "--group", "4", "--out", str(out))  # fmt: skip
    assert r.code == 0, r.err
    res = tmp_path / "res"
    r = cli("compare", str(out), "--backends", "sad,netvlad:kmeans", "--out", str(res),
            "--format", "md", "--plot")  # fmt: skip
    assert r.code == 0, r.err
    assert "Place recognition: VPR R@N" in r.out and "all queries" in r.out
    import json

    doc = json.loads((res / "results.json").read_text())
    for b in doc["backends"]:
        m = b["sets"]["test"]["metrics"]
        n, extra = b["sets"]["test"]["n_frames_with_gt"], b["sets"]["test"]["n_frames_no_match"]
        assert extra == 1
        for k in ("vpr@1", "vpr@5", "mna", "r@1"):
            assert m[f"{k}/all"]["mean"] == pytest.approx(m[k]["mean"] * n / (n + 1))
        curve = [m[f"vpr@{k}"]["mean"] for k in range(1, 21)]
        assert curve == sorted(curve) and b["sets"]["test"]["vpr_recall_curve"] == curve
    kmeans = next(b for b in doc["backends"] if b["spec"] == "netvlad:kmeans")
    assert kmeans["sets"]["test"]["metrics"]["vpr@5"]["mean"] > 0.5  # far above chance (5/N)


def test_match_recall_by_hand():
    ranking = np.array([[3, 1, 2], [0, 4, 5], [7, 8, 9]])
    matches = [(1,), (5, 6), (9,)]
    assert M.match_recall_at_n(ranking, matches, (1, 2, 3)) == {1: 0.0, 2: 1 / 3, 3: 1.0}
    assert M.over_all_queries(0.5, 3, 1) == pytest.approx(0.375)


def test_env_metrics_all_queries_counts_no_match_frames_as_failures():
    from helpers import make_graph

    from topocli.eval.runner import SequenceRun

    g = make_graph(3, edges=[(0, 1), (1, 2)], views=2)
    k = 4
    run = SequenceRun(
        env_id="e", seq_id="s", split="test", frame=np.arange(k), t=np.arange(k, dtype=float),
        ranking=np.array([[0, 1], [2, 0], [4, 0], [0, 1]]), scores=np.zeros((k, 2)),
        gt_micro=np.array([0, 0, 4, -1]), gt_macro=np.array([0, 0, 2, -1]),
        positions=np.full((k, 3), np.nan), matches=[(0, 1), (0,), (4,), ()],
    )  # fmt: skip
    m = env_metrics(g, [run], 1.0)
    assert m["vpr@1"] == pytest.approx(2 / 3) and m["vpr@2"] == 1.0
    assert m["vpr@1/all"] == pytest.approx(2 / 4) and m["mna/all"] == pytest.approx(
        m["mna"] * 3 / 4
    )
    assert m["no_match_frames"] == 1 and m["frames"] == 3


def test_loop_closure_split_and_import(cli, tmp_path):
    # 0..9 go out, 10..14 come back over 5..1 (a revisit), 15..19 are new ground.
    n = 20
    same = np.eye(n, dtype=bool)
    for q, ref in zip(range(10, 15), range(5, 0, -1), strict=True):
        same[q, ref] = same[ref, q] = True
    is_map, matches = split_loop_closures(same, min_gap=3)
    assert np.flatnonzero(~is_map).tolist() == list(range(10, 15))
    assert matches[10] == {5} and matches[14] == {1}
    frames = tmp_path / "frames"
    for k in range(n):
        _image(frames / f"f{k}.png")
    np.save(tmp_path / "same.npy", same)
    before = _digest(tmp_path / "frames")
    out = tmp_path / "loops"
    r = cli("import", "loops", "--frames", str(frames), "--matrix", str(tmp_path / "same.npy"),
            "--min-gap", "3", "--out", str(out))  # fmt: skip
    assert r.code == 0, r.err
    assert _digest(frames) == before
    ds = load_dataset(out)
    env = ds.environments["env-000"]
    g, seq = env.graph, env.sequences[0]
    assert g.n_micro == 15 and len(seq) == 5
    # Map micro ids: frames 0..9 → 0..9, frames 15..19 → 10..14; queries keep their match.
    assert [m for m in seq.matches] == [(5,), (4,), (3,), (2,), (1,)]
    edges = {(e.source, e.target) for e in g.edges}
    assert (9, 10) not in edges  # frame 9 and frame 15 are not adjacent in space ...
    assert (9, 5) in edges or (5, 9) in edges  # ... 9 led to the revisit of 5
    assert (1, 10) in edges  # and the revisit of 1 led to frame 15
    # The same matrix as an image
    import cv2

    cv2.imwrite(str(tmp_path / "same.png"), same.astype(np.uint8) * 255)
    r = cli("import", "loops", "--frames", str(frames), "--matrix", str(tmp_path / "same.png"),
            "--min-gap", "3", "--out", str(tmp_path / "loops2"))  # fmt: skip
    assert r.code == 0, r.err
    assert (
        load_dataset(tmp_path / "loops2").environments["env-000"].sequences[0].matches
        == seq.matches
    )


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_npy_loader_refuses_anything_but_numpy(tmp_path, capsys):
    """np.save pickles object arrays, so an .npy ground truth can carry code: the loader must
    refuse it before the payload runs (nothing printed), while numpy's own loader with
    ``allow_pickle=True`` would run it (the file really is dangerous)."""
    rows = np.empty((1, 2), dtype=object)
    rows[0] = [0, [1, 2]]
    np.save(tmp_path / "ok.npy", rows, allow_pickle=True)
    assert load_npy(tmp_path / "ok.npy")[0, 1] == [1, 2]
    bad = np.empty((1, 2), dtype=object)
    bad[0] = [0, _Evil()]
    np.save(tmp_path / "evil.npy", bad, allow_pickle=True)
    capsys.readouterr()
    np.load(tmp_path / "evil.npy", allow_pickle=True)  # the unrestricted loader runs it
    assert capsys.readouterr().out == "pwned\n"
    with pytest.raises(InputError, match="refusing to load builtins.print"):
        load_npy(tmp_path / "evil.npy")
    assert "pwned" not in capsys.readouterr().out  # refused before the payload ran
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY junk")
    with pytest.raises(InputError, match="junk.npy: not a readable .npy"):
        load_npy(tmp_path / "junk.npy")


@pytest.mark.parametrize(
    "case, message",
    [
        ("past-end", "reference index 99 is past the end"),
        ("query-past-end", "query index 7 is past the end"),
        ("pairs-header", "needs a header with columns 'query' and 'ref'"),
        ("two-truths", "give the ground truth one way"),
        ("no-radius", "need --radius-m"),
        ("no-ref", "reference folder not found"),
        ("missing-position", "no position for img2.png"),
        ("matrix-shape", "a 2 × 3 matrix, but there are 3 queries and 4 references"),
    ],
)
def test_vpr_import_malformed(cli, tmp_path, case, message):
    src = tmp_path / "src"
    for k in range(4):
        _image(src / "ref" / f"img{k}.png")
    for k in range(3):
        _image(src / "query" / f"q{k}.png")
    args = ["import", "vpr", "--map", str(src / "ref"), "--query", str(src / "query"),
            "--out", str(tmp_path / "out")]  # fmt: skip
    gt = src / "gt.npy"
    if case == "past-end":
        _vpr_bench_npy(gt, [{0}, {99}, {1}])
        args += ["--gt", str(gt)]
    elif case == "query-past-end":
        rows = np.empty((1, 2), dtype=object)
        rows[0] = [7, [1]]
        np.save(gt, rows, allow_pickle=True)
        args += ["--gt", str(gt)]
    elif case == "pairs-header":
        (src / "p.csv").write_text("a,b\n0,1\n")
        args += ["--pairs", str(src / "p.csv")]
    elif case == "two-truths":
        _vpr_bench_npy(gt, [{0}, {1}, {2}])
        (src / "p.csv").write_text("query,ref\n0,1\n")
        args += ["--gt", str(gt), "--pairs", str(src / "p.csv")]
    elif case == "no-radius":
        args += ["--utm-from-names"]
    elif case == "no-ref":
        shutil.rmtree(src / "ref")
        (src / "p.csv").write_text("query,ref\n0,1\n")
        args += ["--pairs", str(src / "p.csv")]
    elif case == "missing-position":
        (src / "r.csv").write_text("image,x,y\nimg0.png,0,0\nimg1.png,1,0\nimg3.png,3,0\n")
        (src / "q.csv").write_text("image,x,y\n0,0,0\n1,1,0\n2,2,0\n")
        args += ["--map-positions", str(src / "r.csv"), "--query-positions", str(src / "q.csv"),
                 "--radius-m", "1"]  # fmt: skip
    elif case == "matrix-shape":
        np.save(gt, np.ones((2, 3)))
        args += ["--gt", str(gt)]
    r = cli(*args)
    assert r.code != 0
    assert message in r.err, r.err
    assert "Traceback" not in r.err and len(r.err.strip().splitlines()) <= 2
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_loop_import_malformed(cli, tmp_path):
    for k in range(6):
        _image(tmp_path / "f" / f"f{k}.png")
    np.save(tmp_path / "m.npy", np.eye(5))
    r = cli("import", "loops", "--frames", str(tmp_path / "f"), "--matrix", str(tmp_path / "m.npy"),
            "--out", str(tmp_path / "o"))  # fmt: skip
    assert r.code != 0 and "a 5 × 5 matrix for 6 frames" in r.err
    np.save(tmp_path / "m.npy", np.eye(6))
    r = cli("import", "loops", "--frames", str(tmp_path / "f"), "--matrix", str(tmp_path / "m.npy"),
            "--out", str(tmp_path / "o"))  # fmt: skip
    assert r.code != 0 and "no frame revisits an earlier place" in r.err
    assert not (tmp_path / "o").exists()


def test_frames_csv_rejects_match_past_the_graph(tiny_dataset):
    from topocli.core.errors import DatasetError

    f = tiny_dataset / "envs" / "test-000" / "sequences" / "seq-000" / "frames.csv"
    lines = f.read_text().splitlines()
    lines[0] += ",gt_matches"
    lines[1] += ",9999"
    lines[2:] = [ln + "," for ln in lines[2:]]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="gt_matches names micro node 9999, past the end"):
        load_dataset(tiny_dataset)
