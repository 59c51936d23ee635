"""``compare --html``: one self-contained report.html — every table row, every picture the run
wrote (embedded), each row's config, the command line — and what headless Chromium renders."""

import json
import shutil
import subprocess
from html.parser import HTMLParser

import pytest


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.rows, self.images, self.links, self.summaries, self.text = [], [], [], [], []
        self._in_summary = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "data-row" in a:
            self.rows.append(a["data-row"])
        if tag == "img":
            self.images.append(a["src"])
        if tag in ("link", "script") or (tag == "a" and "href" in a):
            self.links.append((tag, a))
        self._in_summary = tag == "summary"

    def handle_data(self, data):
        self.text.append(data)
        if self._in_summary:
            self.summaries.append(data)
            self._in_summary = False


@pytest.fixture
def report(cli, tiny_dataset, tmp_path):
    out = tmp_path / "r"
    r = cli("compare", tiny_dataset, "--backends", "sad,hog,netvlad:kmeans", "--param",
            "netvlad.image_size=64", "--plot", "--grids", "2", "--html", "--out", out)  # fmt: skip
    assert r.code == 0, r
    return out


def test_the_report_holds_every_row_and_picture_and_needs_nothing_else(report):
    page = _Page()
    page.feed((report / "report.html").read_text())
    doc = json.loads((report / "results.json").read_text())
    specs = [b["spec"] for b in doc["backends"]]
    # every table lists every row (accuracy, recall, intervals ...)
    assert len(page.rows) >= 3 * len(specs) and set(page.rows) == set(specs)
    pngs = sorted(p.relative_to(report) for p in report.rglob("*.png"))
    assert len(pngs) == 1 + 2 * len(specs)  # recall.png, a grid and a timeline a row
    assert len(page.images) == len(pngs)
    assert all(src.startswith("data:image/png;base64,") for src in page.images)
    assert page.links == []  # no stylesheet, script or link to fetch: it reads offline
    assert page.summaries.count("config") == len(specs)
    assert "--html" in "".join(page.text)  # the command line


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_headless_chromium_renders_every_row_and_picture(report, tmp_path):
    url = (report / "report.html").resolve().as_uri()
    args = ["chromium", "--headless", "--no-sandbox", "--disable-gpu"]
    dom = subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    page = _Page()
    page.feed(dom.stdout)
    doc = json.loads((report / "results.json").read_text())
    assert set(page.rows) == {b["spec"] for b in doc["backends"]}
    assert len(page.images) == len(list(report.rglob("*.png")))
    shot = tmp_path / "report.png"
    subprocess.run([*args, f"--screenshot={shot}", "--window-size=1200,2400", url],
                   capture_output=True, timeout=120)  # fmt: skip
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("L"))
    assert img.shape == (2400, 1200) and img.std() > 10  # drawn, not blank
