"""End-to-end CLI tests on tiny simulated data, through the real entry point."""

import csv
import json
import os

import numpy as np
import pytest
from helpers import clear_depth

from topocli.api import Localizer, Prediction
from topocli.backends import register, unregister
from topocli.eval.predictions import COLUMNS


def test_backends_lists_sad(cli):
    r = cli("backends")
    assert r.code == 0, r
    assert "sad" in r.out and "nonorm" in r.out and "topocli_sad" in r.out


def test_simulate_writes_a_loadable_dataset(cli, tmp_path):
    r = cli("simulate", "--preset", "tiny", "--out", tmp_path / "ds")
    assert r.code == 0, r
    doc = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert doc["counts"]["per_set"]["test"]["frames"] == 24
    r = cli("simulate", "--preset", "tiny", "--out", tmp_path / "ds")
    assert r.code == 2 and "holds an earlier `topocli simulate` output" in r.err
    assert "--overwrite" in r.err


def test_compare_prints_both_tables_and_report_reproduces_them(cli, tiny_dataset, tmp_path):
    out = tmp_path / "res"
    r = cli(
        "compare",
        tiny_dataset,
        "--backends",
        "sad,sad:nonorm",
        "--out",
        out,
        "--plot",
        "--format",
        "md",
    )
    assert r.code == 0, r
    # one environment per set: the column says n=1, and a mean has no ± beside it
    assert "| Backend | Tr-T (n=1) MNA | Tr-T (n=1) OHA |" in r.out
    assert (
        "| Backend | Test-Shift (n=1) hop R@1 | Test-Shift (n=1) hop R@5 | Test-Shift (n=1) hop "
        "R@10 | Test-Shift (n=1) place R@5 | Test-Shift (n=1) place R@10 | Test-Shift (n=1) "
        "R@1@1m |" in r.out
    )
    assert "±" not in r.out.split("**95 %")[0].split("environments**")[1]
    assert (out / "recall.png").read_bytes()[:4] == b"\x89PNG"
    results = json.loads((out / "results.json").read_text())
    assert [b["spec"] for b in results["backends"]] == ["sad", "sad:nonorm"]
    assert results["sets"] == ["tr-t", "tr-a", "test", "test-shift"]
    rep = cli("report", out / "results.json", "--format", "md")
    assert rep.code == 0 and rep.out == r.out
    # The rich table prints the same numbers.
    rich = cli("report", out / "results.json")
    mna = results["backends"][0]["sets"]["test"]["metrics"]["mna"]
    assert f"{mna['mean']:.2f}" in rich.out and f"{mna['mean']:.2f} ± " not in rich.out
    for fmt in ("csv", "latex", "json"):
        assert cli("report", out / "results.json", "--format", fmt).code == 0
    assert (out / "predictions" / "sad-nonorm.csv").is_file()


def test_report_merges_compare_runs_of_one_dataset(cli, tiny_dataset, tmp_path):
    for spec in ("sad", "sad:nonorm"):
        out = tmp_path / spec.replace(":", "-")
        assert cli("compare", tiny_dataset, "--backends", spec, "--out", out).code == 0
    both = cli("compare", tiny_dataset, "--backends", "sad,sad:nonorm", "--out", tmp_path / "b")
    a, b = tmp_path / "sad" / "results.json", tmp_path / "sad-nonorm" / "results.json"
    merged = cli("report", a, b, "--format", "md")
    assert merged.code == 0, merged
    alone = cli("report", tmp_path / "b" / "results.json", "--format", "md")
    # the accuracy rows are identical; only latency may differ between runs
    assert merged.out.split("**Recall")[0] == alone.out.split("**Recall")[0]
    assert both.code == 0
    twice = cli("report", a, a)
    assert twice.code == 2 and "backend 'sad' is also in" in twice.err
    doc = json.loads(a.read_text())
    doc["sets"] = ["test"]
    (tmp_path / "other.json").write_text(json.dumps(doc))
    other = cli("report", b, tmp_path / "other.json")
    assert other.code == 2 and "cannot merge" in other.err and "Traceback" not in other.err


def test_localize_writes_predictions_and_prints_metrics(cli, tiny_dataset, tmp_path):
    r = cli("localize", "--backend", "sad", tiny_dataset, "--set", "test", "--out", tmp_path / "p")
    assert r.code == 0, r
    assert "MNA" in r.out and "step latency" in r.out
    pred = tmp_path / "p" / "predictions.csv"
    res = json.loads((tmp_path / "p" / "results.json").read_text())
    assert res["schema"] == "topocli.results/1" and res["backends"][0]["spec"] == "sad"
    assert res["sets"] == ["test"] and res["run"]["argv"][:2] == ["topocli", "localize"]
    rows = list(csv.DictReader(pred.open()))
    assert list(rows[0]) == COLUMNS and len(rows) == 24
    assert all(r["set"] == "test" for r in rows)
    assert len({int(rows[0][f"rank{k}"]) for k in range(1, 11)}) == 10


def test_localize_one_sequence(cli, tiny_dataset, tmp_path):
    seq = next(tiny_dataset.glob("envs/shift-*/sequences/seq-000"))
    r = cli(
        "localize", "--backend", "sad", tiny_dataset, "--sequence", seq, "--out", tmp_path / "p"
    )
    assert r.code == 0, r
    assert len(list(csv.DictReader((tmp_path / "p" / "predictions.csv").open()))) == 48


def test_train_training_free_backend_is_a_clear_error(cli, tiny_dataset, tmp_path):
    r = cli("train", "--backend", "sad", tiny_dataset, "--out", tmp_path / "ck")
    assert r.code == 2
    assert r.err.startswith("error: backend 'sad' is training-free") and "Traceback" not in r.err
    assert not (tmp_path / "ck").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["compare", "{ds}", "--backends", "nope"], "error: unknown backend 'nope' (installed: "),
        (["localize", "--backend", "sad", "{ds}", "--set", "nope"], "error: "),
        (["localize", "--backend", "sad", "{missing}"], "dataset.json not found"),
        (["graph", "validate", "{missing}"], "graph.json not found"),
        (["report", "{missing}/results.json"], "results file not found"),
        (["bench", "--backend", "sad", "--nodes", "a,b"], "expected comma-separated integers"),
    ],
)
def test_bad_input_is_one_line_exit_2(cli, tiny_dataset, tmp_path, args, message):
    args = [a.format(ds=tiny_dataset, missing=tmp_path / "missing") for a in args]
    r = cli(*args)
    assert r.code == 2, r
    assert message in r.err and "Traceback" not in r.err
    assert r.err.splitlines()[0].startswith("error: ")


def test_graph_commands(cli, tiny_dataset, tmp_path):
    gdir = next(tiny_dataset.glob("envs/test-*/graph"))
    assert "ok:" in cli("graph", "validate", gdir).out
    show = cli("graph", "show", gdir, "--nodes")
    assert show.code == 0 and "connected components" in show.out and "neighbours" in show.out
    assert cli("graph", "plot", gdir, "--out", tmp_path / "g.png").code == 0
    assert (tmp_path / "g.png").stat().st_size > 5000
    assert (
        cli("graph", "export", gdir, "--format", "node-link", "--out", tmp_path / "g.json").code
        == 0
    )
    assert json.loads((tmp_path / "g.json").read_text())["nodes"]


class _NeedsDepth(Localizer):
    name = "needs-depth"
    modalities = frozenset({"rgb", "depth"})

    def prepare(self, graph):
        raise AssertionError("must be refused before prepare")

    def step(self, frame):
        raise AssertionError("must be refused before step")


def test_missing_modality_is_refused_before_work(cli, tiny_dataset, tmp_path):
    # Remove depth from one test sequence: the dataset then lacks depth for the test set.
    clear_depth(next(tiny_dataset.glob("envs/test-*/sequences/*/frames.csv")))
    register(_NeedsDepth)
    try:
        r = cli(
            "localize",
            "--backend",
            "needs-depth",
            tiny_dataset,
            "--set",
            "test",
            "--out",
            tmp_path / "p",
        )
        assert r.code == 2, r
        assert "backend 'needs-depth' needs depth, which dataset" in r.err
        # In compare, the row says why instead of vanishing.
        r = cli(
            "compare",
            tiny_dataset,
            "--backends",
            "sad,needs-depth",
            "--set",
            "test",
            "--out",
            tmp_path / "res",
            "--format",
            "md",
        )
        # the row stays in the table and the outputs are written, but the exit status says a
        # requested row failed, and so does the last line
        assert r.code == 1, r
        assert "| needs-depth | not run: backend 'needs-depth' needs depth" in r.out
        assert r.err.splitlines()[-1].startswith("error: 1 of 2 rows failed: needs-depth")
        assert (tmp_path / "res" / "results.json").is_file()
    finally:
        unregister("needs-depth")


class _Interrupts(Localizer):
    name = "interrupts"

    def prepare(self, graph):
        self.n, self.k = graph.n_micro, 0

    def step(self, frame):
        self.k += 1
        if self.k == 5:
            raise KeyboardInterrupt
        return Prediction.from_scores(np.zeros(self.n))


def test_ctrl_c_during_compare_leaves_no_results(cli, tiny_dataset, tmp_path):
    register(_Interrupts)
    out = tmp_path / "res"
    try:
        r = cli("compare", tiny_dataset, "--backends", "sad,interrupts", "--out", out)
    finally:
        unregister("interrupts")
    assert r.code == 130 and "interrupted" in r.err
    assert not out.exists()
    assert not list(tmp_path.glob(".res*")), "temporary output left behind"
    # An earlier complete run survives a later interrupted one.
    assert cli("compare", tiny_dataset, "--backends", "sad", "--out", out).code == 0
    before = (out / "results.json").read_bytes()
    register(_Interrupts)
    try:
        r = cli("compare", tiny_dataset, "--backends", "interrupts", "--out", out, "--overwrite")
        assert r.code == 130
    finally:
        unregister("interrupts")
    assert (out / "results.json").read_bytes() == before


def test_bench_reports_every_size(cli, tmp_path):
    r = cli(
        "bench",
        "--backend",
        "sad",
        "--nodes",
        "4,9",
        "--repeats",
        "2",
        "--frames",
        "3",
        "--image-size",
        "32",
        "--format",
        "json",
        "--out",
        tmp_path / "b",
        "--plot",
    )
    assert r.code == 0, r
    doc = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert [s["macro_nodes"] for s in doc["sizes"]] == [4, 9]
    assert [s["micro_nodes"] for s in doc["sizes"]] == [16, 36]
    for s in doc["sizes"]:
        assert set(s["step_ms"]) == {"extract", "localize", "total"}
        t = s["step_ms"]["total"]
        assert 0 < t["min"] <= t["median"] <= t["max"]
    assert (tmp_path / "b" / "latency.png").stat().st_size > 5000
    manifest = json.loads((tmp_path / "b" / ".topocli-manifest.json").read_text())
    assert manifest["command"] == "bench" and manifest["files"] == ["bench.json", "latency.png"]


def test_internal_error_is_one_line_exit_1(cli, tiny_dataset, tmp_path):
    class _Broken(Localizer):
        name = "broken"

        def prepare(self, graph):
            raise RuntimeError("boom")

        def step(self, frame):
            return None

    register(_Broken)
    try:
        r = cli("localize", "--backend", "broken", tiny_dataset, "--out", tmp_path / "p")
        assert r.code == 1 and "\nerror: internal error: RuntimeError: boom\n" in r.err
        assert "Traceback" not in r.err and not (tmp_path / "p").exists()
        r = cli("--debug", "localize", "--backend", "broken", tiny_dataset, "--out", tmp_path / "p")
        assert "Traceback" in r.err
    finally:
        unregister("broken")


def test_truncated_frame_image_is_named_and_nothing_is_written(cli, tiny_dataset, tmp_path):
    img = next(tiny_dataset.glob("envs/test-*/sequences/seq-000/images/00003.png"))
    data = img.read_bytes()
    img.write_bytes(data[: len(data) // 3])
    r = cli("localize", "--backend", "sad", tiny_dataset, "--set", "test", "--out", tmp_path / "p")
    assert r.code == 2, r
    assert f"error: {img}: " in r.err and "truncated image" in r.err
    assert not (tmp_path / "p").exists()


def test_report_ablation_table_and_row_selection(cli, tiny_dataset, tmp_path):
    r = cli("compare", tiny_dataset, "--backends", "sad,sad:nonorm", "--out", tmp_path / "r")
    assert r.code == 0, r
    res = tmp_path / "r" / "results.json"
    r = cli("report", res, "--backends", "sad:nonorm,sad", "--format", "md")
    assert r.code == 0, r
    rows = [ln.split(" | ")[0] for ln in r.out.splitlines() if ln.startswith("| sad")]
    assert rows[:2] == ["| sad:nonorm", "| sad"]  # the order asked for
    r = cli("report", res, "--switches", "Norm=patch!=0", "--format", "md")
    assert r.code == 0, r
    lines = [ln for ln in r.out.splitlines() if ln.startswith("| sad")]
    assert lines[0].startswith("| sad | ✓ |") and lines[1].startswith("| sad:nonorm | ✗ |")
    assert "Ablation" in r.out and "Recall" not in r.out
    r = cli("report", res, "--switches", "Norm=patch!=0", "--format", "latex")
    assert r"$\checkmark$" in r.out and r"$\times$" in r.out
    r = cli("report", res, "--backends", "grnn", "--format", "md")
    assert r.code != 0 and "no backend 'grnn' (has: sad, sad:nonorm)" in r.err
    r = cli("report", res, "--switches", "Norm", "--format", "md")
    assert r.code != 0 and "expected LABEL=FIELD" in r.err


@pytest.mark.parametrize(
    "argv, shows",
    [
        (["--help"], "Compare backends"),
        (["--version"], "version"),
        # every installed backend with its variants, from the plugins' cards
        (["backends"], "kmeans-pca512"),
    ],
)
def test_every_lazy_command_resolves_and_startup_imports_no_torch(argv, shows):
    import subprocess
    import sys

    from topocli.cli.main import COMMANDS, cli

    for name in COMMANDS:
        cmd = cli.get_command(None, name)
        assert cmd is not None and cmd.name == name, name
    code = (
        "import sys; from topocli.cli.main import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        "heavy = {'torch', 'faiss'} & set(sys.modules)\n"
        "assert not heavy, f'heavy import: {heavy}'\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert r.returncode == 0, r.stderr
    assert shows in r.stdout
    if argv == ["backends"]:
        for name in ("grnn", "goln", "stgln", "netvlad", "patchnetvlad", "mlf", "sad", "hog"):
            assert name in r.stdout
