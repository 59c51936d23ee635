"""``topocli features extract|check|flipcheck``."""

from __future__ import annotations

import time
from pathlib import Path

import click
from rich.table import Table

from topocli.cli.common import join_lists, resolve_sets, split_list
from topocli.cli.console import info, out, progress_bar
from topocli.core.errors import InputError
from topocli.features.backbones import BACKBONES


@click.group("features")
def features_group() -> None:
    """Backbone features: the shared cache, and diagnostics of weights and invariance."""


def dataset_images(ds, sets: list[str] | None) -> list[Path]:
    """Every micro-node image of the environments used by ``sets``, then every frame."""
    seqs = ds.sequences(sets)
    paths: list[Path] = []
    for env_id in dict.fromkeys(s.env_id for s in seqs):
        g = ds.environments[env_id].graph
        paths += [g.view_path(i, "rgb") for i in range(g.n_micro)]
    for s in seqs:
        paths += [r.rgb for r in s.records]
    return paths


def backbone_options(fn):
    """--backbone and --weights, shared by every features command."""
    fn = click.option(
        "--weights",
        type=click.Path(path_type=Path),
        default=None,
        help="Local checkpoint (resnet / vgg16).",
    )(fn)
    return click.option(
        "--backbone",
        type=click.Choice(sorted(BACKBONES)),
        default="efficientnet-lite0",
        show_default=True,
    )(fn)


@features_group.command("extract")
@click.argument("dataset", type=click.Path(path_type=Path))
@backbone_options
@click.option(
    "--layers",
    default="mlf",
    show_default=True,
    help="'mlf' (multi-level features) or stage names, comma-separated.",
)
@click.option(
    "--image-size",
    type=click.IntRange(16, 1024),
    default=None,
    help="Square resize (default: as stored).",
)
@click.option(
    "--set", "sets", multiple=True, help="Set(s), comma-separated or repeated (default: all)."
)
@click.option("--batch-size", type=click.IntRange(1), default=32, show_default=True)
@click.option("--float32", "fp32", is_flag=True, help="Store float32 instead of float16.")
def extract_cmd(
    dataset: Path,
    backbone: str,
    weights: Path | None,
    layers: str,
    image_size: int | None,
    sets: tuple[str, ...],
    batch_size: int,
    fp32: bool,
) -> None:
    """Compute (or reuse) backbone features for every image of DATASET."""
    from topocli.data.native import load_dataset
    from topocli.features.cache import FeatureCache
    from topocli.features.extract import FeatureExtractor, FeatureSpec

    ds = load_dataset(dataset)
    spec = FeatureSpec(
        backbone=backbone,
        weights=str(weights) if weights else None,
        layers=tuple(split_list(layers) or ["mlf"]),
        image_size=image_size,
    )
    extractor = FeatureExtractor(spec, batch_size=batch_size)
    cache = FeatureCache(ds.root, extractor, dtype="float32" if fp32 else "float16")
    chosen = join_lists(sets)
    paths = dataset_images(ds, resolve_sets(ds, chosen) if chosen else None)
    t0 = time.perf_counter()
    with progress_bar(f"features {backbone}", len(paths)) as advance:
        keys = cache.ensure(paths, on_image=advance)
    dt = time.perf_counter() - t0
    rate = cache.computed / dt if cache.computed else 0.0
    info(
        f"features: {cache.computed} computed ({rate:.1f} images/s), {cache.reused} reused from the cache"
    )
    out.print(f"{len(paths)} images × {cache.dim(keys)} dims in {cache.dir}")


@features_group.command("check")
@click.argument("images", nargs=-1, type=click.Path(path_type=Path))
@backbone_options
def check_cmd(images: tuple[Path, ...], backbone: str, weights: Path | None) -> None:
    """ImageNet top-5 for photos (default: scikit-image's cat and coffee), to confirm that
    weights and preprocessing are right."""
    from topocli.core.images import read_rgb
    from topocli.features.backbones import create_backbone
    from topocli.features.diagnostics import imagenet_top5

    model = create_backbone(backbone, weights)
    if images:
        photos = [(str(p), read_rgb(p)) for p in images]
    else:
        import skimage.data

        photos = [
            ("skimage.data.chelsea", skimage.data.chelsea()),
            ("skimage.data.coffee", skimage.data.coffee()),
        ]
    for name, img in photos:
        t = Table(title=f"{backbone}: {name}", title_justify="left")
        for col in ("rank", "class", "name", "probability"):
            t.add_column(col)
        for rank, (idx, label, prob) in enumerate(imagenet_top5(model, img), start=1):
            t.add_row(str(rank), str(idx), label, f"{prob:.3f}")
        out.print(t)


@features_group.command("flipcheck")
@click.argument("images", nargs=-1, type=click.Path(path_type=Path))
@click.option(
    "--dataset",
    type=click.Path(path_type=Path),
    default=None,
    help="Use (up to --limit) images of a dataset.",
)
@click.option("--limit", type=click.IntRange(1), default=64, show_default=True)
@backbone_options
@click.option("--stage", default=None, help="Stage to test (default: the last).")
def flipcheck_cmd(images, dataset, limit, backbone, weights, stage) -> None:
    """Geometric invariance test (thesis §5.5.1): features of images vs. their mirror images."""
    import numpy as np

    from topocli.core.images import read_rgb
    from topocli.features.backbones import create_backbone
    from topocli.features.diagnostics import flip_difference

    paths = list(images)
    if dataset is not None:
        from topocli.data.native import load_dataset

        all_paths = dataset_images(load_dataset(dataset), None)
        paths += [
            all_paths[i]
            for i in np.linspace(0, len(all_paths) - 1, min(limit, len(all_paths))).astype(int)
        ]
    if not paths:
        raise InputError("give IMAGE files or --dataset DIR")
    model = create_backbone(backbone, weights)
    res = flip_difference(model, [read_rgb(p) for p in paths], stage)
    t = Table(
        title=f"{backbone} {res['stage']}: {res['images']} images, {res['dims']} dims",
        title_justify="left",
    )
    for col in ("quantity", "mean over images", "std over images"):
        t.add_column(col)
    for k in ("T1_mean", "T1_std", "T2_mean", "T2_std", "D_mean", "D_std", "D_rel_norm"):
        t.add_row(k, f"{res[k]['mean']:.6f}", f"{res[k]['std']:.6f}")
    out.print(t)


COMMANDS = [features_group]
