"""The Localizer interface, the registry, variants and checkpoints."""

import re
from dataclasses import dataclass

import numpy as np
import pytest

from topocli.api import Localizer, Prediction, check_modalities
from topocli.backends import (
    BackendSpec,
    backend_class,
    create_backend,
    installed_backends,
    register,
    unregister,
)
from topocli.core.errors import BackendError


def test_sad_is_registered_by_entry_point():
    assert installed_backends()["sad"] == "topocli_sad:SadLocalizer"
    cls = backend_class("sad")
    assert cls.name == "sad" and not cls.trainable and cls.modalities == frozenset({"rgb"})


def test_unknown_backend_lists_installed():
    with pytest.raises(BackendError, match=r"unknown backend 'nope' \(installed: .*sad"):
        backend_class("nope")


def test_spec_parsing_and_variants():
    s = BackendSpec.parse(" grnn:nogc+seq+rrf@diverse.2 ")
    assert (s.name, s.variant, s.wrappers, s.label) == ("grnn", "nogc", ("seq", "rrf"), "diverse.2")
    assert (s.base, s.body, str(s)) == (
        "grnn:nogc",
        "grnn:nogc+seq+rrf",
        "grnn:nogc+seq+rrf@diverse.2",
    )
    assert BackendSpec.parse(s) is s and BackendSpec.parse("sad") == BackendSpec("sad")
    assert str(BackendSpec.parse("patchnetvlad:5")) == "patchnetvlad:5"
    for bad, msg in [
        ("sad@", "a row label after '@' is letters, digits, '_', '.' or '-'"),
        ("sad@a b", "a row label after '@' is letters, digits"),
        ("sad+sq", r"unknown wrapper 'sq' \(known: seq, rrf\); did you mean seq\?"),
        (":x", "empty backend name"),
        ("", "empty backend name"),
    ]:
        with pytest.raises(BackendError, match=f"^backend spec {re.escape(repr(bad))}: {msg}"):
            BackendSpec.parse(bad)
    b = create_backend("sad:nonorm")
    assert b.config.patch == 0 and b.variant == "nonorm"
    with pytest.raises(
        BackendError, match=r"backend 'sad' has no variant 'x' \(variants: nonorm\)"
    ):
        create_backend("sad:x")


def test_unknown_config_field_is_refused():
    with pytest.raises(BackendError, match=r"unknown config field\(s\) \['colour'\]"):
        backend_class("sad").config_for(None, {"colour": 1})


def test_prediction_from_scores_keeps_the_top_20():
    p = Prediction.from_scores(np.arange(30, dtype=np.float32))
    assert p.ranking.tolist() == list(range(29, 9, -1)) and p.scores.dtype == np.float32
    assert Prediction.from_scores(np.array([0.1, 0.3])).ranking.tolist() == [1, 0]


def test_checkpoint_round_trip(tmp_path):
    b = create_backend("sad:nonorm", seed=3)
    b.save(tmp_path / "ck")
    assert (tmp_path / "ck" / "config.json").is_file() and (
        tmp_path / "ck" / "weights.safetensors"
    ).is_file()
    back = create_backend("sad", checkpoint=tmp_path / "ck")
    assert back.config == b.config and back.seed == 3 and back.variant == "nonorm"


def test_checkpoint_for_another_backend_is_refused(tmp_path):
    create_backend("sad").save(tmp_path / "ck")
    text = (
        (tmp_path / "ck" / "config.json")
        .read_text()
        .replace('"backend": "sad"', '"backend": "grnn"')
    )
    (tmp_path / "ck" / "config.json").write_text(text)
    with pytest.raises(BackendError, match="checkpoint is for backend 'grnn', not 'sad'"):
        create_backend("sad", checkpoint=tmp_path / "ck")


@dataclass
class _DepthConfig:
    scale: float = 1.0


class _DepthOnly(Localizer):
    name = "depth-test"
    modalities = frozenset({"rgb", "depth"})
    Config = _DepthConfig

    def prepare(self, graph):
        self.n = graph.n_micro

    def step(self, frame):
        return Prediction.from_scores(np.zeros(self.n))


def test_in_process_registration_and_modality_check():
    register(_DepthOnly)
    try:
        assert "depth-test" in installed_backends()
        with pytest.raises(BackendError, match=r"needs depth, which dataset X lacks \(has: rgb\)"):
            check_modalities(_DepthOnly, frozenset({"rgb"}), "dataset X")
    finally:
        unregister("depth-test")
    assert "depth-test" not in installed_backends()


def test_training_free_backend_refuses_fit():
    with pytest.raises(BackendError, match="training-free"):
        create_backend("sad").fit(None)


def test_the_demo_lists_every_installed_backend():
    """README's main job (`make demo`) prints one table with every backend: none silently
    missing when a plugin is added."""
    import re
    from importlib.metadata import entry_points
    from pathlib import Path

    from topocli.backends import ENTRY_POINT_GROUP

    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    listed = re.search(r"^DEMO_BACKENDS := (\S+)$", makefile, re.M).group(1).split(",")
    from topocli.backends import BackendSpec

    names = {BackendSpec.parse(spec).name for spec in listed}
    plugins = {ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert names == plugins, plugins ^ names


def test_every_installed_backend_card_matches_its_class():
    """``topocli backends`` reads the cards, everything else the classes: they must agree."""
    from topocli.api import BackendCard
    from topocli.backends import backend_card, installed_backends

    names = installed_backends()
    assert {"grnn", "netvlad", "patchnetvlad", "sad"} <= set(names)
    for name in names:
        card = backend_card(name)
        assert card.name == name
        assert card == BackendCard.of(backend_class(name)), name


def test_a_backend_without_a_card_is_described_from_its_class():
    from topocli.api import BackendCard, Localizer
    from topocli.backends import backend_card, register, unregister

    class Plain(Localizer):
        name = "plain-test"
        trainable = True
        variants = {"x": {}}

        def prepare(self, graph):
            pass

        def step(self, frame):
            raise NotImplementedError

    register(Plain)
    try:
        assert backend_card("plain-test") == BackendCard(
            "plain-test", {"x": {}}, frozenset({"rgb"}), True, False
        )
    finally:
        unregister("plain-test")


def test_no_plugin_imports_another_plugin():
    """docs/architecture.md, 'Plugins': a plugin imports topocli's public API only; blocks two
    backends share live in topocli/ (the GRNN network that goln's paper row reuses is
    topocli.methods.layers.grnn)."""
    import ast
    from pathlib import Path

    plugins = Path(__file__).resolve().parents[1] / "plugins"
    names = {p.name for p in plugins.iterdir() if (p / "__init__.py").is_file()}
    assert {"topocli_grnn", "topocli_goln"} <= names
    for pkg in sorted(names):
        for f in sorted((plugins / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text())):
                mods = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom)
                    else []
                )
                for m in mods:
                    top = m.split(".")[0]
                    assert top not in names - {pkg}, f"{f}: imports {m}"


def test_backends_say_which_image_features_they_read_through_any_wrappers(tiny_dataset):
    """A parallel compare extracts ahead what ``feature_providers`` names: the CNN backends'
    providers (stage maps at the input size the map's first view resolves to), none for the
    others, and a wrapper's are its backend's, through every wrapper."""
    from topocli.data.native import load_dataset

    view = next(iter(load_dataset(tiny_dataset).environments.values())).graph.view_path(0)

    def layers(spec):
        return [p.extractor.spec.layers for p in create_backend(spec).feature_providers(view)]

    assert layers("sad") == [] and layers("sad+seq+rrf") == [] and layers("bovw") == []
    assert layers("mlf") == [("mlf",)] and layers("grnn") == [("mlf",)]
    assert layers("stgln") == [("last",)]
    assert layers("netvlad:kmeans") == layers("netvlad:kmeans+seq+rrf") != []
    nv = create_backend("netvlad:kmeans")
    (p,) = nv.feature_providers(view)
    assert p is nv.provider and p.extractor.spec.image_size == nv.input_hw


def test_a_rows_recorded_settings_are_its_backends_then_each_wrappers_under_its_name():
    from dataclasses import asdict

    from topocli.backends import effective_config

    b = create_backend("sad:nonorm+seq+rrf")
    doc = effective_config(b)
    inner = b.inner.inner
    assert doc == {**asdict(inner.config), "seq": asdict(b.inner.config), "rrf": asdict(b.config)}
    assert doc["patch"] == 0 and effective_config(inner) == asdict(inner.config)


def test_the_demo_takes_its_trained_rows_from_models_in_the_collection():
    """Every ``--checkpoint ROW=models:NAME`` of `make demo` names a model of the bundled
    collection whose card fits the installed backend and whose weights' sha256 is the card's."""
    import re
    from pathlib import Path

    from topocli.api.collection import BUNDLED, check_card
    from topocli.backends import BackendSpec, backend_class

    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    refs = re.findall(r"--checkpoint (\S+)=(models:[a-z0-9._-]+)", makefile)
    listed = re.search(r"^DEMO_BACKENDS := (\S+)$", makefile, re.M).group(1).split(",")
    assert refs and {row for row, _ in refs} <= set(listed)
    for row, ref in refs:
        assert (BUNDLED / ref.split(":", 1)[1] / "card.json").is_file(), ref
        card = check_card(ref, backend_class(BackendSpec.parse(row).name))
        assert card["spec"] == BackendSpec.parse(row).base, (row, card["spec"])
    # a checkpoint given for a backend's bare name reaches every row of that backend: only
    # where the demo has no other row of it
    names = [BackendSpec.parse(spec).name for spec in listed]
    for row, _ in refs:
        spec = BackendSpec.parse(row)
        assert spec.label or spec.variant or names.count(spec.name) == 1, row


@pytest.mark.parametrize("name", sorted(installed_backends()))
def test_every_backend_keeps_the_seed_it_is_built_with(name):
    """The seed a backend is built with is the one its fits and initialisations read (a
    backend that dropped it fell back to 0 whatever ``--seed`` said)."""
    assert create_backend(name, seed=7).seed == 7


@pytest.mark.parametrize(
    "spec, params, message",
    [
        ("mlf", {"pca_on": "test"}, "pca_on must be 'train' or 'map'"),
        ("patchnetvlad", {"patch_sizes": [2, 5], "patch_weights": [1.0]},
         "one patch weight per patch size"),
    ],
)  # fmt: skip
def test_a_bad_setting_is_one_line_naming_it(spec, params, message):
    with pytest.raises(BackendError, match=message):
        create_backend(spec, params={spec: params})
