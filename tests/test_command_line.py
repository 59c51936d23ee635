"""The command line a researcher meets: usage errors before work with a suggestion, one
vocabulary (--set, --param, --config FILE.toml, global options anywhere, old spellings for one
release), what a run says and records, and the place-recognition outputs of the field."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _nothing_written(path: Path) -> bool:
    return not path.exists() and not list(path.parent.glob(f".{path.name}.*"))


# -- usage errors before work, with the closest valid name ------------------------------------
@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["compare", "{ds}", "--backends", "sad,netvlad:kmean"],
            "backend 'netvlad' has no variant 'kmean' (variants: kmeans, kmeans-pca512, pca128, "
            "pca512); did you mean netvlad:kmeans?",
        ),
        (["compare", "{ds}", "--backends", "sda"], "unknown backend 'sda'"),
        (["compare", "{ds}", "--backends", "sad+sqe"], "unknown wrapper 'sqe'"),
        (
            ["compare", "{ds}", "--backends", "sad", "--param", "sad.widht=8"],
            "--param sad.widht: sad has no setting 'widht'; did you mean width?",
        ),
        (
            ["compare", "{ds}", "--backends", "sad", "--param", "sda.width=8"],
            "'sda' is not a backend or wrapper of this run",
        ),
        (
            ["compare", "{ds}", "--backends", "sad", "--param", "seq.length=3"],
            "'seq' is not a backend or wrapper of this run",
        ),
        (["compare", "{ds}", "--backends", "sad", "--set", "tset"], "(did you mean test?)"),
        (
            ["compare", "{ds}", "--backends", "sad", "--checkpoint", "sda={ds}"],
            "--checkpoint sda=…: 'sda' is not a row of this run (did you mean sad?)",
        ),
        (["localize", "--backend", "netvlad:kmean", "{ds}"], "did you mean netvlad:kmeans?"),
        (["localize", "--backend", "sad", "{ds}", "--param", "sad.eps=x"], "eps: expected float"),
        (
            ["train", "--backend", "netvlad:kmean", "{ds}"],
            "did you mean netvlad:kmeans?",
        ),
        (
            ["train", "--backend", "netvlad:kmeans", "{ds}", "--param", "netvlad.clustrs=4"],
            "did you mean clusters?",
        ),
        (
            ["active", "train", "{ds}", "--backend", "sad", "--param", "active.stpe=1"],
            "did you mean step?",
        ),
    ],
)
def test_a_misspelt_name_is_exit_2_before_work_with_a_suggestion(
    cli, tiny_dataset, tmp_path, args, message
):
    out = tmp_path / "out"
    r = cli(*[a.format(ds=tiny_dataset) for a in args], "--out", out)
    assert r.code == 2, r
    assert r.err.startswith("error: ") and message in r.err.splitlines()[0], r.err
    assert "Traceback" not in r.err and "compare: running" not in r.err
    assert _nothing_written(out)


def test_set_names_match_case_insensitively(cli, tiny_dataset, tmp_path):
    r = cli(
        "compare", tiny_dataset, "--backends", "sad", "--set", "Test-Shift", "--out", tmp_path / "o"
    )
    assert r.code == 0, r.err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["sets"] == ["test-shift"]
    r = cli("report", tmp_path / "o" / "results.json", "--recall-set", "TEST-SHIFT")
    assert r.code == 0, r.err


# -- one vocabulary -----------------------------------------------------------------------------
def test_param_on_train_is_what_the_old_set_did(cli, tiny_dataset, tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    r = cli("train", "--backend", "netvlad:kmeans", tiny_dataset, "--out", new,
            "--param", "netvlad.clusters=4")  # fmt: skip
    assert r.code == 0, r.err
    r = cli("train", "--backend", "netvlad:kmeans", tiny_dataset, "--out", old,
            "--set", "clusters=4")  # fmt: skip
    assert r.code == 0, r.err
    assert "deprecated: train --set KEY=VALUE is now --param netvlad.KEY=VALUE" in r.err
    a, b = (json.loads((d / "config.json").read_text()) for d in (new, old))
    assert a["config"] == b["config"] and a["config"]["clusters"] == 4
    assert a["train"]["params"] == {"netvlad": {"clusters": 4}}
    assert (new / "weights.safetensors").read_bytes() == (old / "weights.safetensors").read_bytes()


def test_a_config_file_gives_the_same_run_as_the_same_params(cli, tiny_dataset, tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('[sad]\nwidth = 12\n\n["sad:nonorm"]\nheight = 10\n\n[seq]\nlength = 3\n')
    specs = "sad,sad:nonorm+seq"
    by_param = cli("compare", tiny_dataset, "--backends", specs, "--set", "test",
                   "--param", "sad.width=12", "--param", "sad:nonorm.height=10",
                   "--param", "seq.length=3", "--out", tmp_path / "a")  # fmt: skip
    by_file = cli("compare", tiny_dataset, "--backends", specs, "--set", "test",
                  "--config", toml, "--out", tmp_path / "b")  # fmt: skip
    assert by_param.code == 0 and by_file.code == 0, (by_param.err, by_file.err)
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in "ab")
    assert (
        a["params"]
        == b["params"]
        == {
            "sad": {"width": 12},
            "sad:nonorm": {"height": 10},
            "seq": {"length": 3},
        }
    )
    assert b["config_file"] == str(toml) and "config_file" not in a
    for ra, rb in zip(a["backends"], b["backends"], strict=True):
        assert ra["config"] == rb["config"]
        assert ra["sets"]["test"]["metrics"] == rb["sets"]["test"]["metrics"]
    assert b["backends"][1]["config"]["height"] == 10 and b["backends"][1]["config"]["width"] == 12
    # --param wins over the file
    r = cli("compare", tiny_dataset, "--backends", "sad", "--set", "test", "--config", toml,
            "--param", "sad.width=8", "--out", tmp_path / "c")  # fmt: skip
    assert json.loads((tmp_path / "c" / "results.json").read_text())["params"]["sad"]["width"] == 8
    bad = tmp_path / "bad.toml"
    bad.write_text("width = 3\n")
    r = cli("compare", tiny_dataset, "--backends", "sad", "--config", bad, "--out", tmp_path / "d")
    assert r.code == 2 and f"{bad}: width = 3 at the top level" in r.err
    bad.write_text("[sad\n")
    r = cli("compare", tiny_dataset, "--backends", "sad", "--config", bad, "--out", tmp_path / "d")
    assert r.code == 2 and "not valid TOML" in r.err and _nothing_written(tmp_path / "d")


def test_global_options_work_before_or_after_the_command(cli, tiny_dataset, tmp_path):
    args = ["compare", tiny_dataset, "--backends", "sad", "--set", "test"]
    loud = cli(*args, "--out", tmp_path / "a")
    quiet = cli(*args, "--out", tmp_path / "b", "--quiet")
    assert loud.code == quiet.code == 0
    assert "compare: running sad" in loud.err and "wrote 3 files" in loud.err
    assert quiet.err == "" and "MNA" in quiet.out
    assert cli("--quiet", *args, "--out", tmp_path / "c").err == ""
    r = cli("localize", "--backend", "sad", tiny_dataset, "--param", "sad.width=0", "--debug",
            "--out", tmp_path / "d")  # fmt: skip
    assert "Traceback" in r.err


def test_old_spellings_still_work_for_one_release(cli, tiny_dataset, tmp_path):
    r = cli("compare", tiny_dataset, "--backends", "sad", "--sets", "test", "--radius", "2",
            "--out", tmp_path / "a")  # fmt: skip
    assert r.code == 0, r.err
    assert "deprecated: topocli compare --sets is now --set" in r.err
    assert "deprecated: topocli compare --radius is now --recall-radius" in r.err
    res = json.loads((tmp_path / "a" / "results.json").read_text())
    assert res["sets"] == ["test"] and res["dataset"]["recall_radius_m"] == 2.0
    r = cli("report", tmp_path / "a" / "results.json", "--plot", tmp_path / "old.png")
    assert r.code == 0 and "deprecated: report --plot" in r.err
    assert (tmp_path / "old.png").read_bytes()[:4] == b"\x89PNG"
    r = cli("report", tmp_path / "a" / "results.json", "--plot")  # the flag: into the folder
    assert r.code == 0 and (tmp_path / "a" / "recall.png").is_file()
    manifest = json.loads((tmp_path / "a" / ".topocli-manifest.json").read_text())
    assert "recall.png" in manifest["files"]


# -- what a run says and records ---------------------------------------------------------------
def test_progress_is_plain_lines_without_a_terminal(cli, tiny_dataset, tmp_path):
    r = cli("compare", tiny_dataset, "--backends", "sad", "--set", "test,test-shift",
            "--out", tmp_path / "o")  # fmt: skip
    assert r.code == 0, r.err
    lines = r.err.splitlines()
    # 72 frames and 2 map preparations, a line at the start, at each quarter and at the end
    assert any(line.endswith("compare: 74 steps") and line.startswith("[") for line in lines)
    assert any(line.endswith("compare: 74/74 steps done") for line in lines)
    assert sum("/74 steps" in line and "done" not in line for line in lines) == 3
    assert all("\x1b" not in line for line in lines)  # no terminal control codes in a log
    summary = lines[lines.index(next(x for x in lines if x.startswith("wrote 3 files"))) :]
    assert sorted(s.strip().rsplit("/", 1)[-1] for s in summary[1:]) == [
        "results.json",
        "sad.csv",
        "tables.md",
    ]


def test_results_record_the_command_line_versions_and_times(cli, tiny_dataset, tmp_path):
    from topocli import __version__

    r = cli("compare", tiny_dataset, "--backends", "sad", "--set", "test", "--out", tmp_path / "o")
    assert r.code == 0, r.err
    run = json.loads((tmp_path / "o" / "results.json").read_text())["run"]
    assert run["argv"] == [
        "topocli", "compare", str(tiny_dataset), "--backends", "sad", "--set", "test",
        "--out", str(tmp_path / "o"),
    ]  # fmt: skip
    assert run["topocli_version"] == __version__ and run["cpu_count"] == os.cpu_count()
    assert set(run["libraries"]) >= {"torch", "faiss-cpu", "numpy", "opencv-python-headless"}
    assert run["libraries"]["numpy"] == np.__version__
    assert run["started"] <= run["ended"] and run["started"][:2] == "20"
    if (Path(__file__).resolve().parent.parent / ".git").exists():
        assert len(run["git_commit"].split("+")[0]) == 40


def test_library_noise_goes_to_the_runs_log_file(tiny_dataset, tmp_path):
    """faiss prints its clustering warnings to the process's stderr from C++; they land in the
    output folder's log.txt, not on the terminal (a subprocess: a real file descriptor 2)."""
    out = tmp_path / "o"
    r = subprocess.run(
        [sys.executable, "-m", "topocli.cli.main", "compare", str(tiny_dataset),
         "--backends", "netvlad:kmeans", "--set", "test", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    log = (out / "log.txt").read_text()
    assert "WARNING clustering" in log  # the tiny maps have fewer points than faiss asks for
    assert "WARNING clustering" not in r.stderr and "compare: running" in r.stderr
    assert "log.txt" in json.loads((out / ".topocli-manifest.json").read_text())["files"]


# -- results a reader cannot misread -------------------------------------------------------------
def test_metric_names_say_which_recall_and_single_environments_show_no_spread(
    cli, tiny_dataset, tmp_path
):
    r = cli("compare", tiny_dataset, "--backends", "sad", "--format", "md", "--out", tmp_path / "o")
    assert r.code == 0, r.err
    assert "Test-Shift (n=1) hop R@1" in r.out and "Test-Shift (n=1) place R@5" in r.out
    assert "| R@1 |" not in r.out and "P@5" not in r.out
    assert "± 0.00" not in r.out


def test_prediction_grids_are_labelled(cli, tiny_dataset, tmp_path):
    from topocli.core.images import read_rgb

    r = cli("compare", tiny_dataset, "--backends", "sad", "--set", "test", "--grids", "3",
            "--out", tmp_path / "o")  # fmt: skip
    assert r.code == 0, r.err
    grid = read_rgb(tmp_path / "o" / "grids" / "sad.png")
    # three rows: a 120-px image over two 14-px caption lines each, 6 px apart
    assert grid.shape[0] == 3 * (120 + 2 * 14 + 4 + 6)
    strip = grid[120 : 120 + 32]  # the first row's captions hold dark (query) and coloured text
    assert (strip.min(axis=2) < 128).any()


# -- the place-recognition outputs of the field --------------------------------------------------
def test_recall_at_up_to_100_keeps_as_many_candidates(cli, tiny_dataset, tmp_path):
    r = cli("compare", tiny_dataset, "--backends", "sad", "--set", "test",
            "--recall-at", "1,5,10,20,50,100", "--format", "md", "--out", tmp_path / "o")  # fmt: skip
    assert r.code == 0, r.err
    header = (tmp_path / "o" / "predictions" / "sad.csv").read_text().splitlines()[0].split(",")
    assert "rank100" in header and "score100" in header and "rank101" not in header
    st = json.loads((tmp_path / "o" / "results.json").read_text())["backends"][0]["sets"]["test"]
    assert len(st["hop_recall_curve"]) == 100 and st["hop_recall_curve"][-1] == 1.0
    assert "hop R@100" in r.out and "hop R@50" in r.out
    m = st["metrics"]
    assert 0.0 <= m["pr_r100p"]["mean"] <= 1.0 and 0.0 < m["pr_auc"]["mean"] <= 1.0
    assert st["pr_curve"]["over"] == "mna" and st["pr_curve"]["frames"] == st["n_frames_with_gt"]
    # the default run keeps 20: the same first 20 ranks and the same metrics
    r20 = cli(
        "compare", tiny_dataset, "--backends", "sad", "--set", "test", "--out", tmp_path / "d"
    )
    st20 = json.loads((tmp_path / "d" / "results.json").read_text())["backends"][0]["sets"]["test"]
    assert st20["hop_recall_curve"] == st["hop_recall_curve"][:20]
    assert st20["metrics"]["mna"] == m["mna"] and st20["metrics"]["pr_auc"] == m["pr_auc"]
    assert r20.code == 0
    r = cli("compare", tiny_dataset, "--backends", "sad", "--recall-at", "1,101")
    assert r.code == 2 and "1..100" in r.err


def _loop_fixture(root: Path, n: int = 60, gap: int = 30) -> tuple[Path, Path]:
    """A walk of ``n`` frames whose second half revisits the first (frame i + gap = frame i)."""
    import cv2

    frames = root / "frames"
    frames.mkdir(parents=True)
    rng = np.random.default_rng(0)
    places = rng.integers(0, 255, (gap, 24, 32, 3), dtype=np.uint8)
    for i in range(n):
        img = places[i % gap].astype(np.int16) + rng.integers(-10, 10, (24, 32, 3))
        cv2.imwrite(str(frames / f"{i:03d}.png"), np.clip(img, 0, 255).astype(np.uint8))
    same = np.eye(n, dtype=bool)
    for i in range(n):
        for j in range(n):
            same[i, j] |= i % gap == j % gap
    np.save(root / "same.npy", same)
    return frames, root / "same.npy"


def test_loops_without_positions_have_no_metric_radius_and_warn_on_few_queries(cli, tmp_path):
    from PIL import Image

    frames, matrix = _loop_fixture(tmp_path / "src")
    r = cli("import", "loops", "--frames", frames, "--matrix", matrix, "--min-gap", "20",
            "--out", tmp_path / "ds")  # fmt: skip
    assert r.code == 0, r.err
    assert "warning:" not in r.err  # 30 revisit queries are enough
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["recall_radius_m"] is None
    frames, matrix = _loop_fixture(tmp_path / "src2", n=36)
    r = cli("import", "loops", "--frames", frames, "--matrix", matrix, "--min-gap", "20",
            "--out", tmp_path / "few")  # fmt: skip
    assert r.code == 0 and "warning: " in r.err and "leaves 6 revisit queries of 36" in r.err
    r = cli("compare", tmp_path / "ds", "--backends", "sad", "--format", "md", "--plot",
            "--recall-at", "1,5,10,20", "--out", tmp_path / "res")  # fmt: skip
    assert r.code == 0, r.err
    assert "R@1@" not in r.out and "VPR R@20" in r.out and "PR AUC" in r.out
    assert "R@100%P" in r.out
    # three panels (hop R@N, VPR R@N, precision-recall): no empty metric-radius panel
    from topocli.eval.plots import recall_panels

    res = json.loads((tmp_path / "res" / "results.json").read_text())
    _, panels = recall_panels(res, res["recall_set"])
    assert [k for k, _ in panels] == ["hop_recall_curve", "vpr_recall_curve", "pr_curve"]
    assert Image.open(tmp_path / "res" / "recall.png").size[0] > 3 * 4 * 100
