"""``topocli simulate``: generate a dataset offline."""

from __future__ import annotations

import time
from pathlib import Path

import click

from topocli.cli.console import info, out, progress_bar
from topocli.core.errors import InputError
from topocli.core.storage import atomic_directory
from topocli.sim.indoor import INDOOR_PRESETS
from topocli.sim.toy_dataset import TOY_PRESETS

PRESETS = sorted(INDOOR_PRESETS) + sorted(TOY_PRESETS)


@click.command("simulate")
@click.option(
    "--world",
    type=click.Choice(["indoor", "aerial"]),
    default="indoor",
    show_default=True,
    help="indoor: rooms and corridors flown by a MAV (the MAV paper); aerial: a town and its "
    "country seen from above — top-down reference tiles as the map, oblique drone views as "
    "queries (the CSMG paper); presets demo and default.",
)
@click.option(
    "--preset",
    type=click.Choice(PRESETS),
    default="demo",
    show_default=True,
    help="demo/default/paper: pybullet indoor scenes (about a minute / tens of minutes / the paper's "
    "scale); diverse: default with domain-randomised training scenes and the same test scenes; "
    "toy/tiny: ray-cast corridor mazes for tests (seconds).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Dataset directory to create (default: data/<preset>).",
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--image-size", type=click.IntRange(16, 512), default=None, help="Square image side in pixels."
)
@click.option(
    "--scenes",
    type=click.IntRange(1),
    default=None,
    help="Training scenes (tr-a and test get a quarter each); pybullet presets only.",
)
@click.option(
    "--frames-per-scene",
    type=click.IntRange(1),
    default=None,
    help="Training frames per scene (toy: frames per flight).",
)
@click.option(
    "--markers", is_flag=True, help="Paste the thesis's ID markers on walls (pybullet presets)."
)
@click.option(
    "--workers", type=click.IntRange(1), default=None, help="Processes (default: one per CPU)."
)
@click.option(
    "--preview",
    is_flag=True,
    help="Also write preview-<style>.png contact sheets into the dataset.",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset directory.")
def simulate_cmd(
    world: str,
    preset: str,
    out_dir: Path | None,
    seed: int,
    image_size: int | None,
    scenes: int | None,
    frames_per_scene: int | None,
    markers: bool,
    workers: int | None,
    preview: bool,
    overwrite: bool,
) -> None:
    """Generate worlds, graphs and flights in the native dataset format."""
    out_dir = out_dir or Path("data") / (preset if world == "indoor" else f"aerial-{preset}")
    t0 = time.perf_counter()
    if world == "aerial":
        from topocli.sim.aerial import AERIAL_PRESETS, generate_aerial_dataset, plan_worlds

        if preset not in AERIAL_PRESETS:
            raise InputError(
                f"--world aerial has presets {', '.join(sorted(AERIAL_PRESETS))}, not {preset!r}"
            )
        if markers or frames_per_scene is not None:
            raise InputError("--markers and --frames-per-scene are options of the indoor world")
        p = AERIAL_PRESETS[preset]
        if scenes is not None:
            from dataclasses import replace

            p = replace(p, train_worlds=scenes, test_worlds=max(1, scenes // 4))
        with (
            atomic_directory(out_dir, overwrite=overwrite, command="simulate") as tmp,
            progress_bar(f"simulate aerial {preset}", len(plan_worlds(p, seed))) as advance,
        ):
            generate_aerial_dataset(
                tmp, p, seed, image_size, workers, lambda done, total: advance(), name=preset
            )
    elif preset in TOY_PRESETS:
        if scenes is not None or markers:
            raise InputError(
                f"--scenes and --markers need a pybullet preset ({', '.join(sorted(INDOOR_PRESETS))})"
            )
        p = TOY_PRESETS[preset]
        total = p.train_worlds + p.tra_worlds + p.test_worlds + 1
        with (
            atomic_directory(out_dir, overwrite=overwrite, command="simulate") as tmp,
            progress_bar(f"simulate {preset}", total) as advance,
        ):
            from topocli.sim.toy_dataset import generate_toy_dataset

            generate_toy_dataset(
                tmp, preset, seed, image_size, frames_per_scene, progress=lambda done, n: advance()
            )
            if preview:
                _previews(tmp)
    else:
        from topocli.sim.indoor import generate_indoor_dataset, plan_environments, resolve_preset

        with atomic_directory(out_dir, overwrite=overwrite, command="simulate") as tmp:
            n = len(plan_environments(resolve_preset(preset, scenes, frames_per_scene), seed))
            with progress_bar(f"simulate {preset}", n) as advance:
                generate_indoor_dataset(
                    tmp,
                    preset,
                    seed,
                    image_size,
                    scenes,
                    frames_per_scene,
                    markers,
                    workers,
                    progress=lambda done, total: advance(),
                )
            if preview:
                _previews(tmp)
    from topocli.data.native import load_dataset

    ds = load_dataset(out_dir)
    counts = ", ".join(
        f"{k}: {len(v)} seq / {sum(len(s) for s in v)} frames" for k, v in ds.sets.items()
    )
    info(
        f"simulated {len(ds.environments)} environments in {time.perf_counter() - t0:.1f} s ({counts})"
    )
    out.print(f"wrote {out_dir}")


def _previews(root: Path) -> None:
    import json

    from topocli.sim.indoor import contact_sheet

    doc = json.loads((root / "dataset.json").read_text())
    for style in sorted({e.get("style", "A") for e in doc["environments"]}):
        contact_sheet(root, root / f"preview-{style}.png", style)


COMMANDS = [simulate_cmd]
