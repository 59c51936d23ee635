"""A picture of a compare report's first screen (its title, command line and first table), taken
with headless Chromium (Debian's ``chromium`` package): the README's picture of the demo table.

    python benchmarks/report_picture.py demo/results/report.html docs/images/demo-table.png
    python benchmarks/report_picture.py REPORT OUT.png --size 1600x4000   # more of the page

The screenshot is re-saved as a 64-colour palette PNG (text and table lines survive; a tenth of
the bytes), so that it can live in the repository.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def screenshot(report: Path, out: Path, width: int, height: int) -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit(
            "report_picture: headless Chromium is not installed (Debian: apt install chromium)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "shot.png"
        subprocess.run(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--hide-scrollbars",
                f"--user-data-dir={tmp}/profile",
                f"--window-size={width},{height}",
                f"--screenshot={raw}",
                report.resolve().as_uri(),
            ],
            check=True,
            capture_output=True,
            timeout=120,
        )
        from PIL import Image

        with Image.open(raw) as im:
            small = im.convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
            part = out.with_name(out.name + ".part")
            small.save(part, format="PNG", optimize=True)
            part.replace(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--size", default="1500x1150", help="window WIDTHxHEIGHT in pixels")
    args = ap.parse_args()
    if not args.report.is_file():
        sys.exit(f"{args.report}: no such report")
    w, h = (int(v) for v in args.size.lower().split("x"))
    screenshot(args.report, args.out, w, h)
    print(f"{args.out}: {args.out.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
