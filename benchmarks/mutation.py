"""Mutation testing of the method and metric modules with mutmut (``make mutation``; not in CI:
it takes hours on two cores). ``make mutation GROUPS=metrics,rerank`` runs some groups only.

Each group mutates some modules and runs the tests that exercise them, in a scratch copy
``.mutation/GROUP/`` where the plugin packages sit beside ``topocli`` (mutmut imports mutated
code only from the top level of its copy). The score table — killed / total mutants per module —
is printed and written to ``.mutation/scores.md``; docs/testing.md carries the latest one and
explains each surviving mutant that is equivalent to the original.

``--sample N`` runs a seeded uniform sample of N mutants of each group instead of all of them
(kept in the copy as ``sample.txt``, so a resumed run goes on with the same sample), and the
table gives killed / sampled with a 95 % Wilson interval of the module's score: an estimate in
a fraction of the time, for scores of code whose full run would take days.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / ".mutation"
BLOCKS = ["tests/test_paper_blocks.py", "tests/test_paper_blocks_grnn.py",
          "tests/test_paper_blocks_graphs.py", "tests/test_paper_blocks_retrieval.py"]  # fmt: skip

# group: (modules to mutate, as globs over the scratch copy; tests that exercise them)
GROUPS: dict[str, tuple[list[str], list[str]]] = {
    # the property tests of test_fuzz.py are left out: a surviving mutant would run their
    # 1,140 examples (minutes each)
    "metrics": (
        ["topocli/eval/metrics.py"],
        ["tests/test_metrics.py", "tests/test_intervals.py", "tests/test_place_recognition.py"],
    ),
    "rerank": (
        ["topocli/methods/rerank/*"],
        ["tests/test_rerank.py", "tests/test_faithful_retrieval.py", "tests/test_grnn.py", *BLOCKS],
    ),
    "temporal": (
        ["topocli/methods/temporal/*"],
        [
            "tests/test_temporal_contracts.py",
            "tests/test_seqslam.py",
            "tests/test_s2g.py",
            "tests/test_faithful_retrieval.py",
            *BLOCKS,
        ],
    ),
    "features": (
        ["topocli/features/*"],
        [
            "tests/test_backbone_references.py",
            "tests/test_features.py",
            "tests/test_features_contracts.py",
            "tests/test_feature_cache_contracts.py",
            "tests/test_mlf.py",
            "tests/test_netvlad.py",
            "tests/test_faithful_retrieval.py",
            "tests/test_s2g.py",
            "tests/test_published_weights.py",
            *BLOCKS,
        ],
    ),
    "methods": (
        [
            "topocli/methods/layers/*",
            "topocli/methods/graph_localizer.py",
            "topocli/methods/place_classifier.py",
            "topocli/methods/retrieval.py",
            "topocli/methods/subgraph.py",
        ],
        [
            "tests/test_nn_contracts.py",
            "tests/test_place_classifiers.py",
            "tests/test_training_loop.py",
            "tests/test_grnn.py",
            "tests/test_graph_baselines.py",
            "tests/test_csmg.py",
            "tests/test_tcgat.py",
            "tests/test_netvlad.py",
            "tests/test_netvlad_backend.py",
            "tests/test_faithful_retrieval.py",
            "tests/test_training_schedule.py",
            "tests/test_scale.py",
            "tests/test_s2g.py",
            "tests/test_rerank.py",  # the patch grid and descriptors live in methods.layers
            "tests/test_device.py",
            "tests/test_precision.py",
            "tests/test_bench_train.py",
            "tests/test_published_weights.py",  # the published model's layer and WPCA
            "tests/test_subgraph_stepper.py",  # the k-hop window stepper (methods.subgraph)
            "tests/test_pinned_numbers.py",  # every deterministic row's numbers (run last: slow)
            *BLOCKS,
        ],
    ),  # fmt: skip
    "plugins": (
        ["topocli_*/*"],
        [
            "tests/test_sad.py",
            "tests/test_hog.py",
            "tests/test_mlf.py",
            "tests/test_s2g.py",
            "tests/test_place_classifiers.py",
            "tests/test_netvlad_backend.py",
            "tests/test_faithful_retrieval.py",
            "tests/test_graph_baselines.py",
            "tests/test_grnn.py",
            "tests/test_csmg.py",
            "tests/test_tcgat.py",
            "tests/test_rerank.py",
            "tests/test_training_loop.py",
            "tests/test_nn_contracts.py",
            "tests/test_backend.py",  # every backend's seed and its settings' messages
            "tests/test_pinned_numbers.py",
            *BLOCKS,
        ],
    ),  # fmt: skip
}

TIMEOUT_CONSTANT = 60.0  # seconds; see scratch()
STATUS = {1: "killed", 3: "killed", 0: "survived", 36: "timeout", 24: "timeout", -24: "timeout"}


def _extract(rev: str, paths: list[str], into: Path) -> None:
    archive = subprocess.run(
        ["git", "archive", rev, *paths], cwd=ROOT, capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)


def scratch(
    group: str,
    tests_from: str | None = None,
    resume: bool = False,
    code_from: str | None = None,
    timeout_multiplier: float = 5.0,
    copy: str | None = None,
    modules: list[str] | None = None,
) -> Path:
    """A copy of the package with the plugins at its top level and mutmut's settings; with
    ``tests_from``, the tests of that git revision (the score before a change of the tests);
    with ``code_from``, code and tests of that revision (the score of the suite of that day on
    the code of that day, for modules whose interfaces have changed since).
    With ``resume``, an existing copy is kept as it is, and mutmut goes on with the mutants
    it has not run yet (a run of a large group can span several sittings). ``copy`` names the
    copy's folder (default: the group, with ``@REV``); ``modules`` (globs over the copy)
    mutates only those of the group's modules (a module added after the group's run)."""
    rev = code_from or tests_from
    d = WORK / (copy or (group if rev is None else f"{group}@{rev}"))
    if resume and (d / "pyproject.toml").is_file():
        _set_multiplier(d / "pyproject.toml", timeout_multiplier)
        return d
    only, tests = GROUPS[group]
    if modules:
        only = modules
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", ".topocli-cache")
    src = ROOT
    if code_from is not None:  # the whole tree of that revision: its code under its tests
        src = d / ".tree"
        src.mkdir()
        _extract(code_from, ["topocli", "plugins", "tests", "benchmarks", "Makefile"], src)
    shutil.copytree(src / "topocli", d / "topocli", ignore=ignore)
    # some tests load a benchmark script (the thesis split); mutmut runs them from mutants/
    shutil.copytree(src / "benchmarks", d / "benchmarks", ignore=ignore)
    plugins = sorted(p.name for p in (src / "plugins").iterdir() if p.is_dir())
    for name in plugins:
        shutil.copytree(src / "plugins" / name, d / name, ignore=ignore)
    # tests/test_backend.py reads the Makefile's demo list and the plugins' sources as text (the
    # mutated plugins are the top-level copies above; this tree is only read)
    shutil.copytree(src / "plugins", d / "plugins", ignore=ignore)
    shutil.copy2(src / "Makefile", d / "Makefile")
    if tests_from is None:
        shutil.copytree(src / "tests", d / "tests", ignore=ignore)
    else:
        _extract(tests_from, ["tests"], d)
    if code_from is not None:
        shutil.rmtree(src)
    tests = [t for t in tests if (d / t).is_file()]
    settings = {
        "source_paths": ["topocli", *plugins],
        "only_mutate": only,
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:randomly", "-q", "-x"],
        "process_isolation": "forkserver",
        "use_git_change_detection": False,
        "also_copy": ["benchmarks", "plugins", "Makefile"],
        "timeout_multiplier": timeout_multiplier,
        # seconds added to a mutant's estimated test time: mutmut times each test's call, not
        # the module fixtures it sets up (a trained network, the pinned numbers' compare), so
        # without it a mutant reaching such a test ran out of CPU time and counted as a timeout
        "timeout_constant": TIMEOUT_CONSTANT,
    }
    text = (ROOT / "pyproject.toml").read_text() + "\n[tool.mutmut]\n"
    text += "".join(f"{k} = {json.dumps(v)}\n" for k, v in settings.items())
    (d / "pyproject.toml").write_text(text)
    return d


def _set_multiplier(path: Path, value: float) -> None:
    """A resumed run takes the multiplier given now (a busy machine needs a larger one)."""
    lines = [
        f"timeout_multiplier = {json.dumps(value)}" if ln.startswith("timeout_multiplier =") else ln
        for ln in path.read_text().splitlines()
    ]
    path.write_text("\n".join(lines) + "\n")


NO_MUTANT = "topocli-no-such-mutant"


def mutant_names(d: Path) -> list[str]:
    """Every mutant of a copy whose mutants mutmut has generated."""
    return sorted(
        k
        for meta in (d / "mutants").rglob("*.meta")
        for k in json.loads(meta.read_text())["exit_code_by_key"]
    )


def draw_sample(d: Path, n: int, seed: int = 0) -> list[str]:
    """A seeded uniform sample of ``n`` of the copy's mutants, drawn once and kept in
    ``sample.txt`` (a resumed run goes on with the same one)."""
    path = d / "sample.txt"
    if path.is_file():
        return path.read_text().split()
    names = mutant_names(d)
    picked = sorted(random.Random(seed).sample(names, min(n, len(names))))
    path.write_text("\n".join(picked) + "\n")
    return picked


def share_sample(d: Path, other: Path) -> list[str]:
    """Give copy ``d`` the sample of copy ``other``: the mutants of it that ``d`` also has (the
    score of the same mutants under other code or tests; a changed function's may differ)."""
    ours = set(mutant_names(d))
    picked = [n for n in (other / "sample.txt").read_text().split() if n in ours]
    (d / "sample.txt").write_text("".join(f"{n}\n" for n in picked))
    return picked


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def scores(d: Path, only: set[str] | None = None) -> dict[str, Counter]:
    """Per module: its mutants' outcomes (``only``: of those mutants only)."""
    out: dict[str, Counter] = {}
    for meta in sorted((d / "mutants").rglob("*.meta")):
        rel = str(meta.relative_to(d / "mutants")).removesuffix(".meta")
        module = rel if rel.startswith("topocli/") else f"plugins/{rel}"
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        if only is not None:
            codes = {k: v for k, v in codes.items() if k in only}
        c = Counter(STATUS.get(v, "other") if v is not None else "not run" for v in codes.values())
        if codes:
            out[module] = c
    return out


def table(all_scores: dict[str, Counter], sampled: bool = False) -> str:
    head = "killed / sampled (95 % interval)" if sampled else "killed / total"
    lines = [f"| module | {head} | survived | timeout | other |", "|---|---|---|---|---|"]
    for module, c in sorted(all_scores.items()):
        total = sum(c.values())
        score = f"{c['killed']} / {total} ({c['killed'] / total:.0%}"
        if sampled:
            lo, hi = wilson(c["killed"], total)
            score += f", {lo:.0%}–{hi:.0%}"
        lines.append(
            f"| {module} | {score}) | "
            f"{c['survived']} | {c['timeout']} | {total - c['killed'] - c['survived'] - c['timeout']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--groups", default=",".join(GROUPS), help="comma-separated: " + ", ".join(GROUPS)
    )
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--tests-from", help="score the tests of this git revision instead")
    ap.add_argument("--at", help="score the code and the tests of this git revision")
    ap.add_argument(
        "--resume", action="store_true", help="go on with an interrupted run's copy and results"
    )
    ap.add_argument(
        "--timeout-multiplier",
        type=float,
        default=5.0,
        help="a mutant times out after this many times its tests' own time (CPU; half of it "
        "in wall time): raise it where other work shares the machine",
    )
    ap.add_argument(
        "--sample",
        type=int,
        default=0,
        help="run a seeded uniform sample of this many mutants of each group (0: all)",
    )
    ap.add_argument("--sample-seed", type=int, default=0)
    ap.add_argument(
        "--same-sample-as",
        help="with --sample: the sample of this other copy (its mutants that this copy has)",
    )
    ap.add_argument(
        "--copy", help="the scratch copy's folder under .mutation (one group; default: its name)"
    )
    ap.add_argument(
        "--modules",
        help="comma-separated globs: mutate only these of the group's modules (one group)",
    )
    args = ap.parse_args()
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    all_scores: dict[str, Counter] = {}
    groups = args.groups.split(",")
    if (args.copy or args.modules) and len(groups) != 1:
        sys.exit("mutation: --copy and --modules take one group")
    modules = args.modules.split(",") if args.modules else None
    for group in groups:
        d = scratch(
            group, args.tests_from, args.resume, args.at, args.timeout_multiplier,
            args.copy, modules,
        )  # fmt: skip
        # one thread per child: two children on two cores, no oversubscription
        env = {
            **os.environ,
            "TOPOCLI_HYPOTHESIS": "ci",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
        }
        names: list[str] = []
        if args.sample:
            if not mutant_names(d):
                # a run generates the mutants and maps the tests to them before it runs any: a
                # run of a name that matches no mutant does only that (print-time-estimates
                # expects the mutants to exist)
                subprocess.run([mutmut, "run", "--max-children", str(args.jobs), NO_MUTANT],
                               cwd=d, env=env, stdout=subprocess.DEVNULL, check=False)  # fmt: skip
                if not mutant_names(d):
                    sys.exit(f"mutation: mutmut generated no mutants in {d}")
            if args.same_sample_as and not (d / "sample.txt").is_file():
                share_sample(d, WORK / args.same_sample_as)
            names = draw_sample(d, args.sample, args.sample_seed)
        subprocess.run([mutmut, "run", "--max-children", str(args.jobs), *names], cwd=d, env=env)
        all_scores.update(scores(d, set(names) if args.sample else None))
        survivors = subprocess.run([mutmut, "results"], cwd=d, capture_output=True, text=True)
        (d.parent / f"{d.name}-survivors.txt").write_text(survivors.stdout)
    text = table(all_scores, sampled=bool(args.sample))
    rev = args.at or args.tests_from
    tag = ("@" + rev if rev else "") + (f"-sample{args.sample}" if args.sample else "")
    tag = f"-{args.copy}" if args.copy else tag
    (WORK / f"scores{tag}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
