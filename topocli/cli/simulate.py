"""``topocli simulate``: generate a dataset offline."""

from __future__ import annotations

from pathlib import Path

import click

from topocli.cli.console import info, out, progress_bar
from topocli.sim.toy_dataset import TOY_PRESETS, generate_toy_dataset
from topocli.storage import atomic_directory


@click.command("simulate")
@click.option(
    "--preset",
    type=click.Choice(sorted(TOY_PRESETS)),
    default="toy",
    show_default=True,
    help="toy: ray-cast corridor mazes (seconds); tiny: the smallest, for tests.",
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
@click.option("--frames-per-scene", type=click.IntRange(1), default=None, help="Frames per flight.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset directory.")
def simulate_cmd(
    preset: str,
    out_dir: Path | None,
    seed: int,
    image_size: int | None,
    frames_per_scene: int | None,
    overwrite: bool,
) -> None:
    """Generate worlds, graphs and flights in the native dataset format."""
    out_dir = out_dir or Path("data") / preset
    p = TOY_PRESETS[preset]
    total = p.train_worlds + p.tra_worlds + p.test_worlds + 1
    with (
        atomic_directory(out_dir, overwrite=overwrite) as tmp,
        progress_bar(f"simulate {preset}", total) as advance,
    ):
        generate_toy_dataset(
            tmp, preset, seed, image_size, frames_per_scene, progress=lambda done, n: advance()
        )
    from topocli.data.native import load_dataset

    ds = load_dataset(out_dir)
    counts = ", ".join(
        f"{k}: {len(v)} seq / {sum(len(s) for s in v)} frames" for k, v in ds.sets.items()
    )
    info(f"simulated {len(ds.environments)} environments ({counts})")
    out.print(f"wrote {out_dir}")


COMMANDS = [simulate_cmd]
