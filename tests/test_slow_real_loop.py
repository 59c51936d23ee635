"""Slow (``pytest -m slow``, not in CI): the retrieval baselines on the real indoor loop keep
the ordering and the numbers docs/results.md reports (issue 14), imported from ``../shared``
as its README says; skipped where the shared data is not there."""

import json
import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

LOOP = (
    Path(
        os.environ.get(
            "TOPOCLI_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"
        )
    )
    / "rtabmap-loop"
)


@pytest.fixture(scope="module")
def loop_dataset(tmp_path_factory):
    if not (LOOP / "samples_GT.bmp").is_file():
        pytest.skip(f"real loop not found at {LOOP} (set TOPOCLI_SHARED_DATA)")
    from topocli.cli.main import main

    out = tmp_path_factory.mktemp("real") / "loop"
    args = ["import", "loops", "--frames", str(LOOP / "samples"), "--matrix",
            str(LOOP / "samples_GT.bmp"), "--min-gap", "20", "--out", str(out)]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code in (0, None)
    return out


def test_real_loop_retrieval_matches_the_reported_table(loop_dataset, tmp_path, cli):
    specs = "sad,netvlad:kmeans,netvlad:kmeans-pca512,patchnetvlad:5"
    r = cli("compare", loop_dataset, "--backends", specs, "--out", tmp_path / "res")
    assert r.code == 0, r.err
    rows = json.loads((tmp_path / "res" / "results.json").read_text())["backends"]
    vpr1 = {b["spec"]: b["sets"]["test"]["metrics"]["vpr@1"]["mean"] for b in rows}
    assert sum(b["sets"]["test"]["n_frames"] for b in rows[:1]) == 44
    # docs/results.md, "Real images: the rtabmap loop": 0.43, 0.95, 0.93, 0.95 (44 queries)
    assert vpr1["sad"] == pytest.approx(19 / 44, abs=1.5 / 44)
    assert vpr1["netvlad:kmeans"] >= 41 / 44
    assert vpr1["netvlad:kmeans-pca512"] >= 40 / 44
    # re-ranking never loses to the identical retrieval it re-ranks (the papers' ordering)
    assert vpr1["patchnetvlad:5"] >= vpr1["netvlad:kmeans-pca512"]
    assert min(vpr1[s] for s in specs.split(",")[1:]) > vpr1["sad"] + 0.3
