"""Mutation testing of the method and metric modules with mutmut (``make mutation``; not in CI:
it takes hours on two cores). ``make mutation GROUPS=metrics,rerank`` runs some groups only.

Each group mutates some modules and runs the tests that exercise them, in a scratch copy
``.mutation/GROUP/`` where the plugin packages sit beside ``topocli`` (mutmut imports mutated
code only from the top level of its copy). The score table — killed / total mutants per module —
is printed and written to ``.mutation/scores.md``; docs/testing.md carries the latest one and
explains each surviving mutant that is equivalent to the original.
"""

from __future__ import annotations

import argparse
import json
import os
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
        ["topocli/rerank/*"],
        ["tests/test_rerank.py", "tests/test_faithful_retrieval.py", "tests/test_grnn.py", *BLOCKS],
    ),
    "temporal": (
        ["topocli/temporal/*"],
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
            *BLOCKS,
        ],
    ),
    "nn": (
        ["topocli/nn/*"],
        [
            "tests/test_nn_contracts.py",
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
            *BLOCKS,
        ],
    ),  # fmt: skip
}

STATUS = {1: "killed", 3: "killed", 0: "survived", 36: "timeout", 24: "timeout", -24: "timeout"}


def scratch(group: str, tests_from: str | None = None) -> Path:
    """A copy of the package with the plugins at its top level and mutmut's settings; with
    ``tests_from``, the tests of that git revision (the score before a change of the tests)."""
    only, tests = GROUPS[group]
    d = WORK / (group if tests_from is None else f"{group}@{tests_from}")
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", ".topocli-cache")
    shutil.copytree(ROOT / "topocli", d / "topocli", ignore=ignore)
    plugins = sorted(p.name for p in (ROOT / "plugins").iterdir() if p.is_dir())
    for name in plugins:
        shutil.copytree(ROOT / "plugins" / name, d / name, ignore=ignore)
    if tests_from is None:
        shutil.copytree(ROOT / "tests", d / "tests", ignore=ignore)
    else:
        archive = subprocess.run(
            ["git", "archive", tests_from, "tests"], cwd=ROOT, capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(d)], input=archive, check=True)
    tests = [t for t in tests if (d / t).is_file()]
    settings = {
        "source_paths": ["topocli", *plugins],
        "only_mutate": only,
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:randomly", "-q", "-x"],
        "process_isolation": "forkserver",
        "use_git_change_detection": False,
        "timeout_multiplier": 5.0,
    }
    text = (ROOT / "pyproject.toml").read_text() + "\n[tool.mutmut]\n"
    text += "".join(f"{k} = {json.dumps(v)}\n" for k, v in settings.items())
    (d / "pyproject.toml").write_text(text)
    return d


def scores(d: Path) -> dict[str, Counter]:
    out: dict[str, Counter] = {}
    for meta in sorted((d / "mutants").rglob("*.meta")):
        rel = str(meta.relative_to(d / "mutants")).removesuffix(".meta")
        module = rel if rel.startswith("topocli/") else f"plugins/{rel}"
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        c = Counter(STATUS.get(v, "other") if v is not None else "not run" for v in codes.values())
        if codes:
            out[module] = c
    return out


def table(all_scores: dict[str, Counter]) -> str:
    lines = ["| module | killed / total | survived | timeout | other |", "|---|---|---|---|---|"]
    for module, c in sorted(all_scores.items()):
        total = sum(c.values())
        lines.append(
            f"| {module} | {c['killed']} / {total} ({c['killed'] / total:.0%}) | "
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
    args = ap.parse_args()
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    all_scores: dict[str, Counter] = {}
    for group in args.groups.split(","):
        d = scratch(group, args.tests_from)
        # one thread per child: two children on two cores, no oversubscription
        env = {
            **os.environ,
            "TOPOCLI_HYPOTHESIS": "ci",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
        }
        subprocess.run([mutmut, "run", "--max-children", str(args.jobs)], cwd=d, env=env)
        all_scores.update(scores(d))
        survivors = subprocess.run([mutmut, "results"], cwd=d, capture_output=True, text=True)
        (d.parent / f"{d.name}-survivors.txt").write_text(survivors.stdout)
    text = table(all_scores)
    (WORK / f"scores{'@' + args.tests_from if args.tests_from else ''}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
