"""The training-free rows on real images: the rtabmap indoor loop (44 query frames with a
loop-closure ground truth, 40 map frames), imported from ``../shared/data`` as its README says.
Skipped, with the reason shown, only where that folder is absent (TOPOCLI_SHARED_DATA names
another).

The numbers are pinned as counts of the 44 queries. Each row is deterministic for a seed; the
tolerance of one query either way (2.3 points) covers a tie between two equal scores broken
otherwise by another BLAS build or faiss version, and is smaller than any gap between two rows
that the assertions order. CI re-ranks Patch-NetVLAD's top 5 (the retrieval's R@5 is 43/44)
instead of all 40 map images, a minute and a half; the full re-ranking of both scorers, as
docs/results.md reports it, is a slow test (``pytest -m slow``, eight minutes on two cores)."""

import json
import os
from pathlib import Path

import pytest

LOOP = (
    Path(
        os.environ.get(
            "TOPOCLI_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"
        )
    )
    / "rtabmap-loop"
)
QUERIES = 44
# counts of the 44 queries: VPR R@1, R@5 (a true match among the top N map images)
PINNED = {
    "sad": (19, 34),
    "hog": (23, 36),
    "netvlad:kmeans": (42, 44),
    "netvlad:kmeans-pca512": (41, 43),
}
PINNED_TOP5 = {"patchnetvlad:5": (42, 43)}  # re-ranking the retrieval's top 5
PINNED_RERANK = {"patchnetvlad:5": (42, 43), "patchnetvlad:s": (42, 42)}  # all 40


@pytest.fixture(scope="module")
def loop_dataset(tmp_path_factory):
    if not (LOOP / "samples_GT.bmp").is_file():
        pytest.skip(f"the real loop is not at {LOOP} (set TOPOCLI_SHARED_DATA to its folder)")
    from topocli.cli.main import main

    out = tmp_path_factory.mktemp("real") / "loop"
    args = ["import", "loops", "--frames", str(LOOP / "samples"), "--matrix",
            str(LOOP / "samples_GT.bmp"), "--min-gap", "20", "--out", str(out)]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code in (0, None)
    return out


def _counts(cli, dataset, out, specs, *extra) -> dict[str, tuple[int, int]]:
    r = cli("compare", dataset, "--backends", ",".join(specs), "--out", out, *extra)
    assert r.code == 0, r.err
    rows = json.loads((out / "results.json").read_text())["backends"]
    got = {}
    for b in rows:
        test = b["sets"]["test"]
        assert test["n_frames"] == QUERIES
        m = test["metrics"]
        got[b["spec"]] = tuple(round(m[k]["mean"] * QUERIES) for k in ("vpr@1", "vpr@5"))
    return got


def _within_one_query(got, pinned) -> list[str]:
    return [
        f"{spec}: R@1, R@5 = {got[spec]} of {QUERIES}, pinned {want}"
        for spec, want in pinned.items()
        if any(abs(a - b) > 1 for a, b in zip(got[spec], want, strict=True))
    ]


def test_real_loop_retrieval_gives_its_pinned_numbers(loop_dataset, tmp_path, cli):
    got = _counts(cli, loop_dataset, tmp_path / "res", PINNED)
    assert not _within_one_query(got, PINNED)
    # learned aggregation beats raw pixels and gradients by far more than the tolerance
    assert min(got["netvlad:kmeans"][0], got["netvlad:kmeans-pca512"][0]) > got["hog"][0] + 10
    assert got["hog"][0] > got["sad"][0]


def test_real_loop_patch_reranking_of_the_top_5_gives_its_pinned_numbers(
    loop_dataset, tmp_path, cli
):
    got = _counts(cli, loop_dataset, tmp_path / "res", PINNED_TOP5,
                  "--param", "patchnetvlad.rerank_top=5")  # fmt: skip
    assert not _within_one_query(got, PINNED_TOP5)
    # re-ranking does not lose to the retrieval it re-ranks (the paper's ordering), within the
    # tolerance
    assert got["patchnetvlad:5"][0] >= PINNED["netvlad:kmeans-pca512"][0] - 1


@pytest.mark.slow
def test_real_loop_full_patch_reranking_gives_the_reported_numbers(loop_dataset, tmp_path, cli):
    got = _counts(cli, loop_dataset, tmp_path / "res", PINNED_RERANK)
    assert not _within_one_query(got, PINNED_RERANK)
    assert min(v[0] for v in got.values()) >= PINNED["netvlad:kmeans-pca512"][0] - 1


# sequence matching on the loop's revisits (a route driven twice): +seq's defaults (no contrast
# enhancement, 10 frames: a quarter of the 40 map images) against OpenSeqSLAM's enhancement
PINNED_SEQ = {"netvlad:kmeans+seq": (44, 44), "hog+seq": (34, 43)}


def test_real_loop_sequence_matching_helps_with_its_defaults(loop_dataset, tmp_path, cli):
    got = _counts(cli, loop_dataset, tmp_path / "seq", PINNED_SEQ)
    assert not _within_one_query(got, PINNED_SEQ)
    assert got["netvlad:kmeans+seq"][0] > PINNED["netvlad:kmeans"][0]  # 44 against 42
    assert got["hog+seq"][0] > PINNED["hog"][0] + 5
    # OpenSeqSLAM's contrast enhancement over 10 references gives the gain back on this map
    ce = _counts(cli, loop_dataset, tmp_path / "ce", ["netvlad:kmeans+seq"], "--param",
                 "seq.window=10")  # fmt: skip
    assert ce["netvlad:kmeans+seq"][0] <= got["netvlad:kmeans+seq"][0] - 2


def test_real_loop_at_160_by_120_keeps_the_retrieval_order_of_every_re_ranker(tmp_path, cli):
    """The loop downsampled to 160 × 120 (VPR-Bench's size: 16 × 20-cell maps) is below
    Patch-NetVLAD's ``min_map_side``: every variant's row is its retrieval's, query for query,
    and its results row says why. (Re-ranked anyway, each was one or two queries below it.)"""
    if not (LOOP / "samples_GT.bmp").is_file():
        pytest.skip(f"the real loop is not at {LOOP} (set TOPOCLI_SHARED_DATA to its folder)")
    import cv2

    small = tmp_path / "frames"  # PNG: no second JPEG loss
    small.mkdir()
    for f in sorted((LOOP / "samples").glob("*.jpg")):
        img = cv2.imread(str(f))
        cv2.imwrite(
            str(small / f"{f.stem}.png"), cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
        )
    r = cli("import", "loops", "--frames", small, "--matrix", LOOP / "samples_GT.bmp",
            "--min-gap", "20", "--out", tmp_path / "loop")  # fmt: skip
    assert r.code == 0, r.err
    specs = ["netvlad:kmeans-pca512", "patchnetvlad:5", "patchnetvlad:s"]
    got = _counts(cli, tmp_path / "loop", tmp_path / "res", specs,
                  "--param", "patchnetvlad.train=false")  # fmt: skip
    assert got["patchnetvlad:5"] == got["patchnetvlad:s"] == got["netvlad:kmeans-pca512"]
    assert got["netvlad:kmeans-pca512"][0] >= 41  # 42 of 44 measured
    rows = json.loads((tmp_path / "res" / "results.json").read_text())["backends"]
    for b in rows:
        if b["spec"].startswith("patchnetvlad"):
            (search,) = b["search"].values()
            assert search["rerank"] == "off: 16 × 20 cells, below min_map_side 24"

    def ranks(spec):
        import csv

        path = tmp_path / "res" / "predictions" / f"{spec.replace(':', '-')}.csv"
        with path.open() as fh:
            return [
                [v for k, v in row.items() if k.startswith("rank")] for row in csv.DictReader(fh)
            ]

    assert ranks("patchnetvlad:5") == ranks("netvlad:kmeans-pca512") == ranks("patchnetvlad:s")
