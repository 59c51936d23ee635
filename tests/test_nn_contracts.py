"""Small contracts of the shared neural modules, worked out by hand: a user's local network
(TorchScript or torch.export) and the segmenter's output forms."""

import numpy as np
import pytest
import torch

from topocli.errors import BackendError, InputError
from topocli.nn.local_model import LocalModel, Segmenter


class _Scores(torch.nn.Module):
    """Class scores whose argmax is the pixel's red value modulo 3."""

    def forward(self, x):
        r = (x[:, :1] * 255).round().long() % 3
        return torch.cat([(r == k).float() for k in range(3)], dim=1)


class _Ids(torch.nn.Module):
    """Class ids N × H × W (the red value modulo 5)."""

    def forward(self, x):
        return ((x[:, 0] * 255).round() % 5).long()


class _IdsChannel(torch.nn.Module):
    def forward(self, x):
        return ((x[:, :1] * 255).round() % 5).long()


class _IdsFloat(torch.nn.Module):
    def forward(self, x):
        return (x[:, 0] * 255).round() % 5 + 0.4


class _Pair(torch.nn.Module):
    def forward(self, x):
        return ((x[:, 0] * 255).round() % 5).long(), x


def _script(tmp_path, module, name="m.pt"):
    """A TorchScript file, the format users still have (deprecated in favour of torch.export)."""
    import warnings

    path = tmp_path / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(module), str(path))
    return path


def _rgb(n=2, h=3, w=4):
    return np.random.default_rng(0).integers(0, 256, (n, h, w, 3), np.uint8)


def test_a_segmenter_reads_scores_ids_with_or_without_a_channel_and_floats(tmp_path):
    rgb = _rgb()
    red = rgb[..., 0].astype(np.int64)
    got = Segmenter(_script(tmp_path, _Scores(), "scores.pt"))(rgb)
    assert got.dtype == np.int32 and np.array_equal(got, red % 3)
    for k, module in enumerate([_Ids(), _IdsChannel(), _IdsFloat()]):
        out = Segmenter(_script(tmp_path, module, f"ids{k}.pt"))(rgb)
        assert out.dtype == np.int32 and np.array_equal(out, red % 5), k


def test_a_model_returning_several_outputs_gives_its_first(tmp_path):
    m = LocalModel(_script(tmp_path, _Pair()), "depth model")
    out = m.run(_rgb())
    assert out.shape == (2, 3, 4) and torch.equal(out, torch.from_numpy(_rgb()[..., 0] % 5))


def test_the_input_is_rgb_in_0_1_channels_first(tmp_path):
    class Echo(torch.nn.Module):
        def forward(self, x):
            return x

    out = LocalModel(_script(tmp_path, Echo()), "depth model").run(_rgb(1, 2, 2))
    want = torch.from_numpy(_rgb(1, 2, 2)).permute(0, 3, 1, 2).float() / 255.0
    assert out.dtype == torch.float32 and torch.equal(out, want)


def test_an_exported_program_loads_too(tmp_path):
    prog = torch.export.export(_Scores(), (torch.rand(2, 3, 3, 4),),
                               dynamic_shapes=({0: torch.export.Dim("n", max=64)},))  # fmt: skip
    torch.export.save(prog, str(tmp_path / "scores.pt2"))
    got = Segmenter(tmp_path / "scores.pt2")(_rgb())
    assert np.array_equal(got, _rgb()[..., 0].astype(np.int64) % 3)


def test_a_wrong_output_shape_says_what_was_expected(tmp_path):
    class Flat(torch.nn.Module):
        def forward(self, x):
            return x[:, 0, 0]

    seg = Segmenter(_script(tmp_path, Flat()))
    with pytest.raises(BackendError) as err:
        seg(_rgb())
    assert str(err.value) == (
        f"{tmp_path / 'm.pt'}: the segmenter returned (2, 4) for 2 images of 3 × 4; expected "
        "class scores N × C × H × W or class ids N × H × W"
    )


def test_unreadable_or_failing_models_are_named_with_their_cause(tmp_path):
    with pytest.raises(InputError, match=r"nope\.pt: depth model file not found$"):
        LocalModel(tmp_path / "nope.pt", "depth model")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match=r"junk\.pt: not a TorchScript segmenter \(.+\)$"):
        Segmenter(tmp_path / "junk.pt")
    (tmp_path / "junk.pt2").write_bytes(b"not a program")
    with pytest.raises(InputError, match=r"junk\.pt2: not a torch\.export program \(.+\)$"):
        LocalModel(tmp_path / "junk.pt2", "depth model")

    class Boom(torch.nn.Module):
        def forward(self, x):
            raise RuntimeError("bad input\nsecond line")

    m = LocalModel(_script(tmp_path, Boom()), "depth model")
    with pytest.raises(BackendError, match=r"m\.pt: the depth model failed \(.+\)$"):
        m.run(_rgb())
    assert str(m.fail("is odd")) == f"{tmp_path / 'm.pt'}: the depth model is odd"
