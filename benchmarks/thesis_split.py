"""The protocol of the indoor visual-navigation thesis (visual markers; BoVW, transfer-learned and
pooling-free CNNs for scene recognition) for its own place classifiers (§5.1–5.4, §6.2): the frames
of recorded walks, each labelled with its place, split at random into 80 % training, 10 % validation
and 10 % test — consecutive video frames on both sides of the split — and the HSV lightness copies
added to training. The thesis: BoVW 88.5 %, Inception V3 transfer 100 %, its geometric CNN 98.7 %
test accuracy.

``--split blocks`` holds out whole runs of consecutive frames instead (every fifth block of
``--block`` frames), so that no test frame has a training frame next to it: the thesis's §5.5
"real world", which ``topocli compare`` measures as map views → flights.

    python benchmarks/thesis_split.py data/demo --envs train-000,train-001 \\
        --backends bovw,transfer,geocnn --split random [--json out.json]

Every frame of the environments' sequences with a ground-truth place is used (the simulator's
labels; ``topocli markers label`` makes the same from markers). Crops are off (``augment=0``:
video frames stand in for them), unless ``--param B.augment=N`` says otherwise.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from topocli.backends import create_backend
from topocli.cli.common import parse_params
from topocli.data.native import load_dataset


def labelled_frames(ds, env_id: str) -> tuple[list[np.ndarray], np.ndarray, list[tuple]]:
    """Every frame of the environment's sequences that has a true place: images, places and
    (sequence, index) keys, in sequence order."""
    images, labels, keys = [], [], []
    for seq in ds.environments[env_id].sequences:
        for k, r in enumerate(seq.records):
            if r.gt_macro >= 0:
                images.append(seq.frame(k, {"rgb"}).rgb)
                labels.append(r.gt_macro)
                keys.append((seq.id, k))
    return images, np.array(labels, dtype=np.int64), keys


def split(
    keys: list[tuple], how: str, block: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(train, validation, test) positions: random 80 / 10 / 10, or whole blocks of ``block``
    consecutive frames of a sequence — every fifth block to test, the next one to validation."""
    n = len(keys)
    if how == "random":
        order = rng.permutation(n)
        n_test = n_val = max(1, round(0.1 * n))
        return (
            np.sort(order[n_test + n_val :]),
            np.sort(order[n_test : n_test + n_val]),
            np.sort(order[:n_test]),
        )
    seqs = {s: j for j, s in enumerate(dict.fromkeys(s for s, _ in keys))}
    gid = np.array([seqs[s] * 100_000 + k // block for s, k in keys])  # a block of its run
    uniq = np.unique(gid)
    offset = int(rng.integers(5))
    role = {g: (j + offset) % 5 for j, g in enumerate(uniq)}
    r = np.array([role[g] for g in gid])
    pos = np.arange(n)
    return pos[r >= 2], pos[r == 1], pos[r == 0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--envs", required=True, help="environment ids, comma-separated")
    ap.add_argument("--backends", default="bovw,bovw:hsv,transfer,transfer:hsv,geocnn,geocnn:hsv")
    ap.add_argument("--split", choices=("random", "blocks"), default="random")
    ap.add_argument("--block", type=int, default=20, help="frames a block (--split blocks)")
    ap.add_argument("--param", action="append", default=[], help="TARGET.KEY=VALUE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ds = load_dataset(a.dataset)
    specs = a.backends.split(",")
    names = dict.fromkeys(spec.split(":")[0] for spec in specs)
    params = parse_params(tuple([f"{name}.augment=0" for name in names] + a.param))
    out = {"dataset": str(a.dataset), "split": a.split, "block": a.block, "rows": {}, "envs": {}}
    data = {}
    for env_id in a.envs.split(","):
        images, labels, keys = labelled_frames(ds, env_id)
        tr, va, te = split(keys, a.split, a.block, np.random.default_rng([a.seed, 7]))
        data[env_id] = images, labels, tr, va, te
        out["envs"][env_id] = {
            "places": ds.environments[env_id].graph.n_macro,
            "frames": len(labels),
            "train": len(tr),
            "validation": len(va),
            "test": len(te),
        }
        print(env_id, out["envs"][env_id], flush=True)
    for spec in specs:
        runs = []
        for env_id, (images, labels, tr, va, te) in data.items():
            loc = create_backend(spec, seed=a.seed, params=params)
            n = ds.environments[env_id].graph.n_macro
            loc.fit_images([images[i] for i in tr], labels[tr], n)
            t0 = time.perf_counter()
            acc = {
                name: float(
                    np.mean(loc.class_scores([images[i] for i in idx]).argmax(1) == labels[idx])
                )
                for name, idx in (("validation", va), ("test", te), ("train", tr))
            }
            run = {
                "env": env_id,
                **acc,
                "train_images": loc.samples,
                "fit_s": round(loc.fit_seconds, 1),
                "classify_ms": round((time.perf_counter() - t0) / len(labels) * 1e3, 2),
            }
            runs.append(run)
            print(spec, json.dumps(run), flush=True)
        sizes = {"train": 2, "validation": 3, "test": 4}  # positions in data's tuples
        out["rows"][spec] = {
            "runs": runs,
            **{
                k: float(
                    np.average([r[k] for r in runs], weights=[len(d[j]) for d in data.values()])
                )
                for k, j in sizes.items()
            },
        }
    for spec, row in out["rows"].items():
        print(
            f"{spec}: test {row['test']:.3f}, validation {row['validation']:.3f}, "
            f"train {row['train']:.3f}"
        )
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
