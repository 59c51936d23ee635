"""compare's executors: the same metrics whether jobs run in this process, in worker
processes or on a local Ray instance; streamed predictions; bad executor settings refused."""

import importlib.util
import json

import numpy as np
import pytest

from topocli.core.errors import InputError
from topocli.data.native import load_dataset
from topocli.eval.compare import compare
from topocli.eval.executors import make_executor

# training-free (sad, hog), a backbone read through the shared feature cache (mlf, trained
# here: its PCA), and a trained graph network (goln) whose weights travel to the workers
SPECS = ["sad", "hog", "mlf", "goln"]
PARAMS = {
    "hog": {"width": 32, "height": 32},
    "mlf": {"feature_dim": 8},
    "goln": {"feature_dim": 8, "hidden": 16, "epochs": 1},
}


def _metrics(doc: dict) -> str:
    """Everything results.json says about accuracy (not timings, not where it ran)."""
    rows = [
        {
            k: e[k]
            for k in ("spec", "status", "error", "sets", "config", "trained", "search")
            if k in e
        }
        for e in doc["backends"]
    ]
    for r in rows:
        if r.get("trained"):
            r["trained"] = {k: v for k, v in r["trained"].items() if k != "seconds"}
    return json.dumps(rows, sort_keys=True)


@pytest.fixture(scope="module")
def local_result(tiny_copy, tmp_path_factory):
    ds = load_dataset(tiny_copy(tmp_path_factory.mktemp("local")))
    return compare(ds, SPECS, ["test", "test-shift"], params=PARAMS)


def _fresh(tiny_dataset_master, tmp_path):
    """A copy without the feature cache: the workers extract the features themselves."""
    import shutil

    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset_master, dst, ignore=shutil.ignore_patterns(".topocli-cache"))
    return load_dataset(dst)


NO_RAY = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="Ray is not installed (pip install 'topocli[ray]'): the Ray executor is not tested",
)


@pytest.mark.parametrize("kind", ["process", pytest.param("ray", marks=NO_RAY)])
def test_two_workers_give_byte_identical_metrics(kind, local_result, tiny_dataset_master, tmp_path):
    """Worker processes, and a local Ray instance with 2 workers, against this process."""
    assert all(e["status"] == "ok" for e in local_result["backends"]), local_result["backends"]
    ex = make_executor(kind, jobs=2)
    try:
        par = compare(
            _fresh(tiny_dataset_master, tmp_path),
            SPECS,
            ["test", "test-shift"],
            params=PARAMS,
            executor=ex,
        )
    finally:
        ex.close()
    assert par["run"]["executor"] == kind and par["run"]["workers"] == 2
    assert _metrics(par) == _metrics(local_result)
    assert local_result["run"]["executor"] == "local" and local_result["run"]["peak_rss_mb"] > 0


def test_a_failing_row_stays_a_row_on_workers(tiny_dataset_master, tmp_path):
    ex = make_executor("process", jobs=2)
    try:
        doc = compare(
            _fresh(tiny_dataset_master, tmp_path),
            ["sad", "grnn"],
            ["test"],
            executor=ex,
            checkpoints={"grnn": str(tmp_path / "missing")},
        )
    finally:
        ex.close()
    rows = {e["spec"]: e for e in doc["backends"]}
    assert rows["sad"]["status"] == "ok"
    assert rows["grnn"]["status"] == "error" and "missing" in rows["grnn"]["error"]


def test_cli_streams_predictions_and_refuses_bad_executor_settings(cli, tiny_dataset, tmp_path):
    out = tmp_path / "cmp"
    res = cli(
        "compare",
        str(tiny_dataset),
        "--backends",
        "sad",
        "--set",
        "test,test-shift",
        "--executor",
        "process",
        "--jobs",
        "2",
        "--out",
        str(out),
    )
    assert res.code == 0, res.err
    doc = json.loads((out / "results.json").read_text())
    lines = (out / "predictions" / "sad.csv").read_text().splitlines()
    n = sum(doc["backends"][0]["sets"][s]["n_frames"] for s in ("test", "test-shift"))
    assert len(lines) == n + 1 and lines[0].startswith("env,sequence,set")
    for args, msg in [
        (["--executor", "local", "--jobs", "2"], "--jobs is for"),
        (["--address", "1.2.3.4:6379"], "--address is for --executor ray"),
    ]:
        bad = cli(
            "compare", str(tiny_dataset), "--backends", "sad", *args, "--out", str(tmp_path / "x")
        )
        assert bad.code != 0 and msg in bad.err and "Traceback" not in bad.err
    with pytest.raises(InputError):
        make_executor("slurm")


def test_a_training_that_changes_its_config_is_still_shared_with_its_twin(tiny_dataset):
    # more PCA dimensions than the training maps have images: GRNN's fit shrinks feature_dim,
    # which changes its training key after the fit (it once raised KeyError here)
    ds = load_dataset(tiny_dataset)
    params = {
        "grnn": {"feature_dim": 2_000, "hidden": 16, "phi_v_out": 8, "epochs": 1},
        "grnn:nogc": {"gc_train": False},
    }
    doc = compare(ds, ["grnn:nogc", "grnn:nogc@twin"], ["test"], params=params)
    rows = {e["spec"]: e for e in doc["backends"]}
    assert [rows[s]["status"] for s in rows] == ["ok", "ok"], rows
    assert rows["grnn:nogc@twin"]["trained"]["shared_with"] == "grnn:nogc"
    assert rows["grnn:nogc"]["config"]["feature_dim"] < 2_000
    assert rows["grnn:nogc"]["sets"] == rows["grnn:nogc@twin"]["sets"]


def test_this_process_steps_a_sequence_only_when_compare_asks_for_it(tiny_dataset_master):
    """The local executor's runs are made one sequence at a time, as compare consumes them
    (scored, written, let go): nothing is stepped before it is asked for, a failure while
    stepping ends the environment with the row's error, and the runs are those of a whole
    run_environment."""
    from topocli.backends import create_backend
    from topocli.eval.executors import RunJob, do_run
    from topocli.eval.runner import run_environment

    ds = load_dataset(tiny_dataset_master)
    sets = tuple(ds.sets)  # every set: an environment with several sequences
    per_env: dict = {}
    for s in ds.sequences(list(sets)):
        per_env[s.env_id] = per_env.get(s.env_id, 0) + 1
    env = max(per_env, key=per_env.get)
    assert per_env[env] >= 2
    job = RunJob(str(ds.root), None, env, sets)
    b = create_backend("sad", seed=0)
    calls = []
    step = b.step
    b.step = lambda frame: calls.append(1) or step(frame)
    res = do_run(job, backend=b, data=ds, stream=True)
    assert calls == [] and res.error is None and res.prepare_s >= 0
    first = next(res.sequences)
    assert len(calls) == len(first.frame)  # one sequence stepped, no more
    rest = list(res.sequences)
    assert rest and res.error is None
    seqs = [s for s in ds.sequences(list(sets)) if s.env_id == env]
    whole, _, _ = run_environment(create_backend("sad", seed=0), ds.environments[env].graph, seqs)
    streamed = [first, *rest]
    assert [r.seq_id for r in streamed] == [r.seq_id for r in whole]
    assert all(np.array_equal(a.ranking, w.ranking) for a, w in zip(streamed, whole, strict=True))

    def broken(frame):
        raise RuntimeError("sensor unplugged")

    b.step = broken
    res = do_run(job, backend=b, data=ds, stream=True)
    assert list(res.sequences) == [] and "sensor unplugged" in res.error
