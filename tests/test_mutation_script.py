"""benchmarks/mutation.py's sampling and score table (the run itself is `make mutation`)."""

import importlib.util
import json
from collections import Counter
from pathlib import Path

import pytest


def _script():
    path = Path(__file__).parents[1] / "benchmarks" / "mutation.py"
    spec = importlib.util.spec_from_file_location("mutation_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _copy(tmp_path, results):
    """A mutmut copy with one module's mutants and their exit codes (None: not run)."""
    meta = tmp_path / "g" / "mutants" / "topocli" / "m.py.meta"
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps({"exit_code_by_key": results}))
    return tmp_path / "g"


def test_the_wilson_interval_by_hand():
    m = _script()
    lo, hi = m.wilson(5, 10)  # p = 0.5, z = 1.96: 0.5 ± 1.96·√(0.025 + 0.0096)/1.384
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert m.wilson(10, 10)[1] == 1.0 and m.wilson(0, 10)[0] == 0.0
    assert m.wilson(0, 0) == (0.0, 1.0)


def test_a_sample_is_seeded_kept_for_a_resumed_run_and_scored_alone(tmp_path):
    m = _script()
    names = {f"topocli.m.x_f__mutmut_{i}": (1 if i % 4 else 0) for i in range(1, 41)}
    d = _copy(tmp_path, names)
    picked = m.draw_sample(d, 10, seed=3)
    assert len(picked) == len(set(picked)) == 10 and set(picked) <= set(names)
    assert picked == sorted(picked) and (d / "sample.txt").read_text().split() == picked
    (d / "sample.txt").write_text("\n".join(picked[:4]))  # a resumed run reads the file
    assert m.draw_sample(d, 10, seed=99) == picked[:4]
    other = m.draw_sample(_copy(tmp_path / "b", names), 10, seed=4)
    assert other != picked  # another seed, another sample
    assert m.draw_sample(_copy(tmp_path / "c", names), 100, seed=3) == sorted(names)
    c = m.scores(d, set(picked))["topocli/m.py"]
    want = Counter("killed" if names[k] else "survived" for k in picked)
    assert c == want and sum(c.values()) == 10
    assert sum(m.scores(d)["topocli/m.py"].values()) == 40


def test_the_table_gives_the_interval_for_a_sample():
    m = _script()
    c = {"topocli/m.py": Counter(killed=8, survived=1, timeout=1)}
    full = m.table(c)
    assert "| topocli/m.py | 8 / 10 (80%) | 1 | 1 | 0 |" in full
    sampled = m.table(c, sampled=True)
    assert "killed / sampled (95 % interval)" in sampled
    lo, hi = m.wilson(8, 10)
    assert f"| topocli/m.py | 8 / 10 (80%, {lo:.0%}–{hi:.0%}) | 1 | 1 | 0 |" in sampled


def test_a_named_copy_mutates_only_the_modules_asked_for(tmp_path, monkeypatch):
    m = _script()
    monkeypatch.setattr(m, "WORK", tmp_path)
    d = m.scratch("features", copy="features-one", modules=["topocli/features/published.py"])
    assert (
        d == tmp_path / "features-one" and (d / "topocli" / "features" / "published.py").is_file()
    )
    settings = (d / "pyproject.toml").read_text().split("[tool.mutmut]")[1]
    assert 'only_mutate = ["topocli/features/published.py"]' in settings
    assert "tests/test_published_weights.py" in settings  # the group's tests stay
    assert "timeout_constant = 60.0" in settings  # module fixtures are not in test durations
    # what tests/test_backend.py reads as text: the demo's backend list, the plugins' sources
    assert (d / "Makefile").read_text() == (Path(m.ROOT) / "Makefile").read_text()
    assert (d / "plugins" / "topocli_grnn" / "__init__.py").is_file()
    assert '"plugins", "Makefile"]' in settings  # and mutmut copies them into mutants/
    default = m.scratch("features")
    assert default == tmp_path / "features"
    assert 'only_mutate = ["topocli/features/*"]' in (default / "pyproject.toml").read_text()


def test_a_copy_can_take_the_mutants_of_another_copys_sample(tmp_path):
    m = _script()
    names = {f"topocli.m.x_f__mutmut_{i}": None for i in range(1, 11)}
    old = _copy(tmp_path / "old", names)
    picked = m.draw_sample(old, 4, seed=1)
    new = _copy(tmp_path / "new", {k: None for k in list(names)[:7]})  # a function changed
    shared = m.share_sample(new, old)
    assert shared == [n for n in picked if n in list(names)[:7]] and 0 < len(shared) < 4
    assert m.draw_sample(new, 4, seed=99) == shared  # kept for the run and its resumption
