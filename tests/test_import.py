"""`topocli import posed|tum` and `topocli export posed`: fixture folders made here, malformed
ones included, and the round trip of a simulator environment."""

import numpy as np
import pytest
from helpers import corridor, posed_folder, tree_digest, tum_folder

from topocli.core.occupancy import Occupancy
from topocli.data.labels import label_pose
from topocli.data.native import load_dataset
from topocli.eval.runner import evaluate, run_backend
from topocli.graph.io import load_graph


def test_posed_import_builds_the_graph_and_labels_queries(cli, tmp_path):
    src = tmp_path / "src"
    map_csv = posed_folder(src, "map", corridor(), depth=True)
    query = [(0.1 + 0.5 * k, 0.2, 0.05) for k in range(12)] + [(30.0, 0.0, 0.0)]  # last one far
    q_csv = posed_folder(src, "q1", query)
    before = tree_digest(src)
    r = cli(
        "import", "posed", "--map", map_csv, "--query", q_csv, "--out", tmp_path / "ds",
        "--max-distance", "2.0",
    )  # fmt: skip
    assert r.code == 0, r
    assert "13 frames (1 without ground truth)" in r.err
    assert tree_digest(src) == before  # the source folder is never modified
    ds = load_dataset(tmp_path / "ds")
    env = ds.environments["env-000"]
    g = env.graph
    assert g.n_macro == 8  # a place every metre of the 7.25 m walk
    assert [len(m.views) for m in g.macro_nodes][1:-1] == [4] * 6  # four heading bins
    assert g.micro_nodes[0].depth is not None
    seq = ds.sequences(["test"])[0]
    assert len(seq) == 13 and seq.records[-1].gt_macro < 0  # 30 m away: no ground truth
    for rec in seq.records[:-1]:
        micro, macro, _ = label_pose(g, None, rec.pose)
        assert (rec.gt_micro, rec.gt_macro) == (micro, macro)
        assert abs(g.positions[rec.gt_macro][0] - rec.pose[0]) <= 0.5 + 1e-6  # nearest place
        assert abs(g.micro_yaw[rec.gt_micro]) < 0.1  # the view looking the same way (yaw 0)
    assert ds.ground_truth == {
        "policy": "nearest-node",
        "unmatched": "both",
        "max_distance_m": 2.0,
    }
    assert seq.matches[-1] == () and set(seq.matches[:-1]) == {None}
    meta = ds.meta["import"]
    assert meta["layout"] == "posed" and meta["unmatched_frames"] == {"seq-000": 1}
    assert meta["map"] == str(map_csv) and meta["params"]["spacing"] == 1.0
    # every backend and the metric suite work on it unchanged
    r = cli(
        "compare", tmp_path / "ds", "--backends", "sad", "--set", "test", "--out", tmp_path / "r"
    )
    assert r.code == 0, r
    assert "| sad |" in cli("report", tmp_path / "r" / "results.json", "--format", "md").out
    import json

    res = json.loads((tmp_path / "r" / "results.json").read_text())["backends"][0]["sets"]["test"]
    m = res["metrics"]
    assert res["n_frames_no_match"] == 1 and res["n_frames_with_gt"] == 12
    assert m["mna/all"]["mean"] == pytest.approx(m["mna"]["mean"] * 12 / 13)


def test_occupancy_makes_labels_need_a_line_of_sight():
    from helpers import make_graph

    g = make_graph(2, [(0, 1)], views=1, positions=[(0.0, 0.0, 1.0), (2.0, 0.0, 1.0)])
    occ = np.zeros((20, 20, 40), bool)  # z, y, x in 0.1 m voxels from (-1, -1, 0)
    occ[:, :, 14:16] = True  # a wall at x = 0.4 … 0.6
    o = Occupancy(occ, 0.1, np.array([-1.0, -1.0, 0.0]))
    camera = (0.9, 0.0, 1.0, 0.0)  # 0.9 m from place 0 (behind the wall), 1.1 m from place 1
    assert label_pose(g, None, camera)[:2] == (0, 0)
    assert label_pose(g, o, camera)[:2] == (1, 1)
    assert label_pose(g, o, camera)[2] == pytest.approx(1.1)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda d: (d / "map" / "poses.csv").write_text("t,x,y\n0,0,0\n"),
            "pose CSV lacks column(s) z",
        ),
        (lambda d: (d / "map" / "img" / "003.png").unlink(), "image 'img/003.png' does not exist"),
        (
            lambda d: (d / "q1" / "poses.csv").write_text(
                (d / "q1" / "poses.csv").read_text().replace("0.2,1.0", "0.2,nan", 1)
            ),
            "q1/poses.csv:2: column 'z'",
        ),
    ],
)
def test_malformed_posed_folders_are_one_line_errors(cli, tmp_path, edit, message):
    src = tmp_path / "src"
    map_csv = posed_folder(src, "map", corridor())
    q_csv = posed_folder(src, "q1", [(0.1, 0.2, 0.0), (0.6, 0.2, 0.0)])
    edit(src)
    r = cli("import", "posed", "--map", map_csv, "--query", q_csv, "--out", tmp_path / "ds")
    assert r.code == 2, r
    assert message in r.err and "Traceback" not in r.err
    assert not (tmp_path / "ds").exists()  # nothing half-written


def test_map_and_graph_are_exclusive_and_given_labels_need_a_graph(cli, tmp_path):
    src = tmp_path / "src"
    map_csv = posed_folder(src, "map", corridor())
    q_csv = posed_folder(src, "q1", [(0.1, 0.2, 0.0)])
    r = cli("import", "posed", "--query", q_csv, "--out", tmp_path / "ds")
    assert r.code == 2 and "either a map walk (--map) or an existing graph (--graph)" in r.err
    q_csv.write_text("t,x,y,z,yaw,image,gt_micro,gt_macro\n0,0.1,0.2,1,0,img/000.png,0,0\n")
    r = cli("import", "posed", "--map", map_csv, "--query", q_csv, "--out", tmp_path / "ds")
    assert r.code == 2 and "give it with --graph" in r.err


def test_tum_import_associates_timestamps_and_converts_depth(cli, tmp_path):
    m = tum_folder(tmp_path / "map", n=24)
    q = tum_folder(tmp_path / "q", n=20, offset=0.1, drop_gt_after=100.5)
    r = cli("import", "tum", "--map", m, "--query", q, "--out", tmp_path / "ds", "--views", "1")
    assert r.code == 0, r
    assert "4 dropped" in r.err
    ds = load_dataset(tmp_path / "ds")
    seq = ds.sequences(["test"])[0]
    assert len(seq) == 16  # images after t = 100.5 s have no pose within 20 ms
    assert ds.meta["import"]["dropped_frames"] == {"seq-000": 4}
    frame = seq.frame(0, {"rgb", "depth"})
    assert np.allclose(frame.depth, 1.0)  # 5000 units per metre → 1 m
    assert abs(seq.records[0].pose[3]) < 1e-6  # optical axis along +x: yaw 0
    g = ds.environments["env-000"].graph
    assert g.n_macro >= 6 and all(abs(y) < 1e-6 for y in g.micro_yaw)


def test_tum_without_any_matching_pose_is_refused(cli, tmp_path):
    q = tum_folder(tmp_path / "q", n=5)
    (q / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    r = cli("import", "tum", "--graph", tmp_path / "nope", "--query", q, "--out", tmp_path / "ds")
    assert r.code == 2 and "no rgb.txt image has a groundtruth.txt pose within 0.02 s" in r.err
    (q / "rgb.txt").unlink()
    r = cli("import", "tum", "--graph", tmp_path / "nope", "--query", q, "--out", tmp_path / "ds")
    assert r.code == 2 and "rgb.txt: not found" in r.err


def test_simulator_environment_round_trips_through_a_posed_folder(cli, tiny_dataset, tmp_path):
    ds = load_dataset(tiny_dataset)
    env = next(e for e in ds.environments if e.startswith("test-"))
    r = cli("export", "posed", tiny_dataset, "--env", env, "--out", tmp_path / "posed")
    assert r.code == 0, r
    seqs = sorted((tmp_path / "posed").glob("*/poses.csv"))
    args = ["import", "posed", "--graph", tmp_path / "posed" / "graph", "--out", tmp_path / "re"]
    for q in seqs:
        args += ["--query", q]
    r = cli(*args)
    assert r.code == 0, r
    back = load_dataset(tmp_path / "re")
    assert back.ground_truth["policy"] == "given"
    assert load_graph(tmp_path / "re" / "envs" / "env-000" / "graph").n_micro == (
        ds.environments[env].graph.n_micro
    )
    from topocli_sad import SadLocalizer

    orig = [s for s in ds.sequences(["test"]) if s.env_id == env]
    res_a = evaluate(ds, run_backend(SadLocalizer(), ds, orig), ["test"])
    res_b = evaluate(back, run_backend(SadLocalizer(), back, back.sequences(["test"])), ["test"])
    for key in ("mna", "oha"):
        assert res_a["test"]["metrics"][key]["mean"] == res_b["test"]["metrics"][key]["mean"]
