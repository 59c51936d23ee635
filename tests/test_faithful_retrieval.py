"""Feature maps at their designed size, per-map fitting, re-ranking that can flip a
wrong NetVLAD top-1, rank fusion, and --param overrides."""

import numpy as np
import pytest
import torch

from topocli.backends import create_backend, effective_config
from topocli.core.errors import BackendError
from topocli.data.native import load_dataset
from topocli.eval.runner import run_backend
from topocli.features.input_size import InputSize
from topocli.methods.rerank.fusion import fuse_orders, reciprocal_rank_fusion


def test_input_size_keeps_the_aspect_ratio_and_caps_upsampling():
    long = InputSize.parse("long:640")
    assert long.resolve((384, 512)) == (480, 640)  # 4:3 photo → 30 × 40 at stride 16
    assert long.resolve((128, 128)) == (256, 256)  # render: at most 2× upsampling
    assert long.resolve((1080, 1920)) == (352, 640)  # 16:9 photo, rounded to 32
    assert InputSize.parse("480x640").resolve((10, 10)) == (480, 640)
    assert InputSize.parse(256).resolve((384, 512)) == (256, 256)
    for bad in ("long:8", "big", "4x4", True):
        with pytest.raises(ValueError):
            InputSize.parse(bad)


def test_default_netvlad_map_is_30_by_40_on_a_4_by_3_photo(tmp_path):
    import cv2
    from topocli_netvlad import NetVLADLocalizer

    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), np.zeros((384, 512, 3), np.uint8))
    b = NetVLADLocalizer()
    b.use_images_of(img)
    assert b.input_hw == (480, 640) and b.map_shape == (112, 30, 40) and b.cell_px == 16.0


def _shifted(fmap: torch.Tensor, dx: int) -> torch.Tensor:
    out = torch.roll(fmap, shifts=dx, dims=2)
    out[:, :, :dx] = torch.randn_like(out[:, :, :dx])  # new content enters at the border
    return out


def test_geometry_flips_a_wrong_netvlad_top1():
    """A candidate whose cells are the query's, shuffled, has the query's NetVLAD descriptor
    (pooling ignores where descriptors are); the true match is the query seen 3 cells to the
    side. NetVLAD ranks the shuffled impostor first; geometric consistency (GC and s-GC) puts
    the translated view first, and the replacing re-ranked order follows it."""
    from topocli.methods.layers.netvlad import NetVLAD
    from topocli.methods.rerank.verifier import GeometricVerifier, RerankConfig

    torch.manual_seed(0)
    d, h, w = 16, 12, 16
    layer = NetVLAD(num_clusters=8, dim=d, alpha=10.0)
    q = torch.randn(d, h, w)
    layer.init_from_centroids(q.flatten(1).T[torch.randperm(h * w)[:8]].numpy())
    true = _shifted(q, 3)
    perm = torch.randperm(h * w, generator=torch.Generator().manual_seed(1))
    impostor = q.flatten(1)[:, perm].reshape(d, h, w)
    maps = torch.stack([true, impostor])
    with torch.no_grad():
        glob = layer(torch.cat([q[None], maps]))
    sims = (glob[1:] @ glob[0]).numpy()
    assert sims[1] > sims[0]  # NetVLAD: the impostor wins
    netvlad_order = np.argsort(-sims, kind="stable")
    assert netvlad_order[0] == 1
    for scorer in ("ransac", "rapid"):
        v = GeometricVerifier(layer, (d, h, w), 16.0, RerankConfig((2, 3), (0.5, 0.5), 1, scorer))
        v.prepare(maps.numpy())
        per = v.per_scale(v.describe(q.numpy()), np.array([0, 1]))
        assert (per[0] > per[1]).all(), (scorer, per)  # every scale prefers the true view
        gc = v.score(v.describe(q.numpy()), netvlad_order)
        reranked = netvlad_order[np.argsort(-gc, kind="stable")]
        assert fuse_orders(netvlad_order, reranked, "replace")[0] == 0


def test_reciprocal_rank_fusion_by_hand():
    # ranks: a (1, 3), b (2, 1), c (3, 2); k = 1: a 1/2+1/4 = .75, b 1/3+1/2 = .833, c 1/4+1/3
    assert list(reciprocal_rank_fusion([np.array([7, 8, 9]), np.array([8, 9, 7])], k=1)) == [
        8,
        7,
        9,
    ]
    # a tie (a and c both 1/2 + 1/3 with k = 1... ) goes to the first order
    assert list(reciprocal_rank_fusion([np.array([1, 2]), np.array([2, 1])], k=1)) == [1, 2]
    with pytest.raises(ValueError):
        fuse_orders(np.array([1]), np.array([1]), "vote")


SMALL = {"image_size": 64, "clusters": 8}


@pytest.mark.parametrize("spec", ["netvlad:kmeans", "patchnetvlad:5"])
def test_training_free_results_do_not_depend_on_environment_order(tiny_dataset, spec):
    """One backend instance run over the environments in two orders gives every environment
    the same predictions (k-means and WPCA come from each environment's own map)."""
    from topocli.methods import retrieval

    ds = load_dataset(tiny_dataset)
    envs = sorted({s.env_id for s in ds.sequences(["test", "tr-a"])})
    assert len(envs) >= 2
    params = {spec: {**SMALL, "train": False, "pca_dim": 16}}
    if spec.startswith("patchnetvlad"):
        params[spec]["min_map_side"] = 0  # re-rank the tiny maps too
    seqs = ds.sequences(["test", "tr-a"])
    runs = {}

    for order in (envs, envs[::-1]):
        retrieval._MAP_FITS.clear()  # each order fits its maps itself
        b = create_backend(spec, params=params)
        ordered = sorted(seqs, key=lambda s: order.index(s.env_id))
        run = run_backend(b, ds, ordered, spec=spec)
        runs[tuple(order)] = {(r.env_id, r.seq_id): r.ranking for r in run.sequences}
    a, b_ = runs.values()
    assert a.keys() == b_.keys()
    for k in a:
        assert np.array_equal(a[k], b_[k]), k


def test_wpca_falls_back_to_no_pca_with_too_few_samples(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    g = ds.environments["test-000"].graph
    b = create_backend(
        "netvlad:kmeans", params={"netvlad": {**SMALL, "pca_dim": 4096, "pca_samples": 500}}
    )
    b.prepare(g)
    assert b.pca_proj is None and b.pca_info["dim"] == 0 and "no PCA" in b.pca_info["fallback"]
    b = create_backend(
        "netvlad:kmeans", params={"netvlad": {**SMALL, "pca_dim": 32, "pca_patch": 2}}
    )
    b.prepare(g)
    assert b.pca_proj.shape[1] == 32 and b.pca_info["samples"] > g.n_micro  # patches counted


def test_params_reach_the_row_and_its_wrapper():
    b = create_backend(
        "patchnetvlad:5+seq",
        params={
            "patchnetvlad": {"fusion": "rrf", "rerank_top": 3},
            "patchnetvlad:5": {"rerank_top": 7},
            "seq": {"length": 4},
            "netvlad": {"clusters": 4},  # another backend's: ignored here
        },
    )
    cfg = effective_config(b)
    assert cfg["fusion"] == "rrf" and cfg["rerank_top"] == 7 and cfg["clusters"] == 64
    assert cfg["seq"]["length"] == 4 and b.name == "patchnetvlad+seq"
    with pytest.raises(BackendError, match="unknown config field"):
        create_backend("sad", params={"sad": {"nope": 1}})
    with pytest.raises(BackendError, match="unknown wrapper"):
        create_backend("sad+foo")


def test_compare_cli_param_and_results_config(tiny_dataset, cli, tmp_path):
    import json

    r = cli(
        "compare",
        str(tiny_dataset),
        "--backends",
        "sad,sad+seq",
        "--set",
        "test",
        "--param",
        "sad.width=16",
        "--param",
        "seq.length=3",
        "--out",
        str(tmp_path / "out"),
    )
    assert r.code == 0, r.err
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {e["spec"]: e for e in res["backends"]}
    assert rows["sad"]["config"]["width"] == 16 and "seq" not in rows["sad"]["config"]
    assert rows["sad+seq"]["config"]["seq"]["length"] == 3
    bad = cli("compare", str(tiny_dataset), "--backends", "sad", "--param", "width=3")
    assert bad.code == 2 and "BACKEND.KEY=VALUE" in bad.err and "Traceback" not in bad.err


def test_config_values_are_type_checked(cli, tiny_dataset, tmp_path):
    for params, msg in [
        ({"sad": {"width": "abc"}}, "width: expected int, got 'abc'"),
        ({"patchnetvlad": {"patch_sizes": [2, "x"]}}, "patch_sizes: expected tuple[int, ...]"),
        ({"grnn": {"epochs": True}}, "epochs: expected int, got True"),
        ({"netvlad": {"fit_on": 3}}, "fit_on: expected str"),
    ]:
        with pytest.raises(BackendError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            create_backend(next(iter(params)), params=params)
    b = create_backend("netvlad", params={"netvlad": {"lr": 1}})
    assert isinstance(b.config.lr, float)
    out = tmp_path / "x"
    r = cli(
        "train", "--backend", "netvlad", tiny_dataset, "--out", out, "--param", "netvlad.epochs=abc"
    )
    assert not out.exists()
    assert r.code == 2 and "epochs: expected int" in r.err and "Traceback" not in r.err


def test_a_labelled_row_compares_one_backend_twice(tiny_dataset, cli, tmp_path):
    """``SPEC@LABEL`` is a second row of the same backend with its own ``--param`` (and
    ``--checkpoint``) keys; the label is not part of the backend; a spec given twice without
    a label is refused before any work."""
    import json

    from topocli.eval.compare import checkpoint_for

    r = cli(
        "compare",
        str(tiny_dataset),
        "--backends",
        "sad,sad@small",
        "--set",
        "test",
        "--param",
        "sad.width=16",
        "--param",
        "sad@small.width=8",
        "--out",
        str(tmp_path / "out"),
    )
    assert r.code == 0, r.err
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {e["spec"]: e for e in res["backends"]}
    assert rows["sad"]["config"]["width"] == 16 and rows["sad@small"]["config"]["width"] == 8
    assert rows["sad@small"]["name"] == "sad" and rows["sad@small"]["variant"] is None
    assert (tmp_path / "out/predictions/sad@small.csv").is_file()
    twice = cli("compare", str(tiny_dataset), "--backends", "sad,hog,sad", "--out", "x")
    assert twice.code == 2 and "sad given twice" in twice.err and "sad@b" in twice.err
    assert not (tmp_path / "x").exists()
    bad = cli("compare", str(tiny_dataset), "--backends", "sad@a b", "--out", "y")
    assert bad.code != 0 and "row label" in bad.err and "Traceback" not in bad.err
    ckpts = {"grnn": "A", "grnn@d": "B", "grnn:nogc@e": "C"}
    assert [checkpoint_for(s, ckpts) for s in ("grnn:nogc", "grnn:nogc@d", "grnn:nogc@e")] == [
        "A",
        "B",
        "C",
    ]
    assert checkpoint_for("sad@x", ckpts) is None
