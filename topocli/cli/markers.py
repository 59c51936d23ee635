"""``topocli markers make|detect|label``: the thesis's visual markers (topocli.markers)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import click
from rich.table import Table

from topocli.cli.console import info
from topocli.cli.console import out as console
from topocli.core.errors import InputError


def detector_options(fn):
    """The camera and marker settings every reading command shares."""
    for opt in reversed(
        [
            click.option(
                "--fov",
                "fov_deg",
                type=click.FloatRange(1, 179),
                default=90.0,
                show_default=True,
                help="The camera's horizontal field of view in degrees (for distances).",
            ),
            click.option(
                "--focal-px",
                type=click.FloatRange(min=1e-3),
                default=None,
                help="The focal length in pixels (overrides --fov).",
            ),
            click.option(
                "--size",
                "marker_size",
                type=click.FloatRange(min=1e-3),
                default=0.4,
                show_default=True,
                help="The printed marker's side in metres, white margin included.",
            ),
            click.option(
                "--max-distance",
                type=click.FloatRange(min=1e-3),
                default=5.0,
                show_default=True,
                help="Markers farther than this many metres are not read (the thesis's 5 m).",
            ),
        ]
    ):
        fn = opt(fn)
    return fn


def _config(fov_deg, focal_px, marker_size, max_distance):
    from topocli.markers.detect import DetectorConfig

    return DetectorConfig(
        fov_deg=fov_deg, focal_px=focal_px, marker_size=marker_size, max_distance=max_distance
    )


@click.group("markers")
def markers_group() -> None:
    """The thesis's ID markers: print one, read them in images, label a recorded walk."""


@markers_group.command("make")
@click.argument("marker_id", type=click.IntRange(0, 511))
@click.option("--out", type=click.Path(path_type=Path), required=True, help="PNG to write.")
@click.option(
    "--px", type=click.IntRange(16, 8192), default=512, show_default=True, help="Image side."
)
def make_cmd(marker_id: int, out: Path, px: int) -> None:
    """Write marker MARKER_ID (0–511) as a PNG: three concentric squares around a 3 × 3 id, the
    same drawing the simulator pastes with `simulate --markers`."""
    from topocli.core.images import write_rgb
    from topocli.markers import marker_image

    if out.suffix.lower() != ".png":
        raise InputError(f"{out}: --out must be a .png file")
    write_rgb(out, marker_image(marker_id, px=px))
    info(f"wrote {out} (marker {marker_id}, {px} × {px} px)")


@markers_group.command("detect")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@detector_options
@click.option("--json", "as_json", is_flag=True, help="Print JSON lines instead of a table.")
def detect_cmd(images, fov_deg, focal_px, marker_size, max_distance, as_json) -> None:
    """Print every marker found in each image: id, distance, centre and corners."""
    from topocli.core.images import read_rgb
    from topocli.markers.detect import detect_markers

    cfg = _config(fov_deg, focal_px, marker_size, max_distance)
    table = Table("image", "id", "distance [m]", "centre", "corners (tl, tr, br, bl)")
    for path in images:
        if not Path(path).is_file():
            raise InputError(f"{path}: not found")
        for det in detect_markers(read_rgb(path), cfg):
            d = det.as_dict()
            if as_json:
                click.echo(json.dumps({"image": str(path), **d}))
            else:
                table.add_row(
                    str(path),
                    str(d["id"]),
                    f"{d['distance_m']:.2f}",
                    f"({d['centre'][0]:.0f}, {d['centre'][1]:.0f})",
                    " ".join(f"({x:.0f}, {y:.0f})" for x, y in d["corners"]),
                )
    if not as_json:
        console.print(table)
        info(f"{table.row_count} markers in {len(images)} images")


@markers_group.command("label")
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@detector_options
@click.option(
    "--rescan-every",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Frames between full scans; between them only the regions of markers already found "
    "are searched. The thesis's real-time detector scans every 20 frames; offline, every "
    "frame (1) finds the markers that come into view between (labelled share 0.44 → 0.71 on "
    "a simulated walk).",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing --out.")
def label_cmd(
    source, out, fov_deg, focal_px, marker_size, max_distance, rescan_every, overwrite
) -> None:
    """Label a recorded walk (a folder of images, a topocli sequence folder or a video) with
    the last marker seen in each frame: OUT/labels.csv and one folder of frames per label."""
    from topocli.markers.label import write_labelled_walk

    cfg = dataclasses.replace(
        _config(fov_deg, focal_px, marker_size, max_distance), rescan_every=rescan_every
    )
    rows = write_labelled_walk(source, out, cfg, overwrite=overwrite)
    labelled = [r for r in rows if r.label is not None]
    counts: dict[int, int] = {}
    for r in labelled:
        counts[r.label] = counts.get(r.label, 0) + 1
    table = Table("label", "frames")
    for label, n in sorted(counts.items()):
        table.add_row(str(label), str(n))
    console.print(table)
    info(
        f"wrote {out}: {len(labelled)} of {len(rows)} frames labelled "
        f"({sum(1 for r in rows if r.seen)} with a marker in view)"
    )
