"""Widening a trained network (training/widen.py): the wider network computes what the narrow one
did, its copied channels train apart, and the trainer widens narrower initial weights."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from icvp_infer.config import MEDIUM, PAPER, SMALL, TINY  # noqa: E402
from icvp_infer.export import build_model, count_parameters, infer_config  # noqa: E402
from training.widen import channel_maps, check_widenable, widen  # noqa: E402

from .test_training import _train  # noqa: E402

MAX_DISP = 48


def _narrow(seed: int = 0, cfg=TINY):
    """A network (tiny by default) with random weights and random BatchNorm statistics and affine parameters,
    so that copying all four is checked, not only the default ones."""
    torch.manual_seed(seed)
    model = build_model(cfg, max_disp=MAX_DISP)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    return model


def _pair() -> tuple:
    torch.manual_seed(1)
    left = torch.rand(1, 3, 96, 192) * 255
    return left, torch.roll(left, -4, dims=3)


@pytest.mark.parametrize("narrow_cfg, wide_cfg", [(TINY, SMALL), (SMALL, MEDIUM)], ids=["tiny-small", "small-medium"])
def test_widened_network_computes_what_the_narrow_one_did(narrow_cfg, wide_cfg):
    narrow = _narrow(cfg=narrow_cfg)
    wide = widen(narrow, wide_cfg, seed=3)
    assert wide.cfg == wide_cfg and infer_config(wide.state_dict()) == wide_cfg
    assert count_parameters(wide) == count_parameters(build_model(wide_cfg, max_disp=MAX_DISP))
    costs = {}
    for name, model in (("narrow", narrow), ("wide", wide)):
        model.propagation_3d.register_forward_hook(lambda m, args, out, name=name: costs.__setitem__(name, out))
    left, right = _pair()
    with torch.no_grad():
        expected, got = narrow(left, right), wide(left, right)
    spread = float(costs["narrow"].std())
    assert spread > 1e-3  # the costs vary, so the comparison below means something
    assert float((costs["wide"] - costs["narrow"]).abs().max()) < 1e-4 * spread
    assert float((got - expected).abs().max()) < 1e-3  # px


def test_copied_channels_get_different_gradients():
    """A copy carries the same values as its original, but its readers weigh the two differently,
    so training moves them apart (with equal shares they would stay copies forever)."""
    seed = 3
    wide = widen(_narrow(), SMALL, seed=seed)
    maps = channel_maps(TINY, SMALL, torch.Generator().manual_seed(seed))
    copy = TINY.channels_3d[0]  # the first added channel of level 0 ...
    original = int(maps["L0"][copy])  # ... copies this one
    layer = wide.propagation_3d.encoder3d_completes[0][1]
    seen = {}
    layer.register_forward_hook(lambda m, args, out: seen.__setitem__("out", out))
    wide(*_pair()).mean().backward()
    out, grad = seen["out"], layer.conv.weight.grad
    assert torch.allclose(out[:, copy], out[:, original], atol=1e-5)
    assert float(grad[original].abs().max()) > 0
    assert not torch.allclose(grad[copy], grad[original], rtol=1e-2, atol=0)


def test_widening_refuses_another_family_or_a_narrower_preset():
    with pytest.raises(ValueError, match="differ in more than the propagation widths"):
        check_widenable(PAPER, SMALL)
    with pytest.raises(ValueError, match="narrower"):
        check_widenable(SMALL, TINY)


def test_trainer_widens_narrower_initial_weights(monkeypatch, tmp_path, capsys):
    _train(monkeypatch, "--out", str(tmp_path / "tiny"))
    ck = _train(monkeypatch, "--out", str(tmp_path / "small"), "--preset", "small",
                "--init", str(tmp_path / "tiny" / "last.pt"))
    assert "widened tiny" in capsys.readouterr().err
    assert infer_config(ck["model_state_dict"]) == SMALL and ck["step"] >= 1
    with pytest.raises(SystemExit) as exit_info:  # small weights cannot be narrowed to tiny
        _train(monkeypatch, "--out", str(tmp_path / "back"), "--preset", "tiny",
               "--init", str(tmp_path / "small" / "last.pt"))
    assert exit_info.value.code == 2 and "narrower" in capsys.readouterr().err
    # Without --preset a run takes its initial weights' preset.
    ck = _train(monkeypatch, "--out", str(tmp_path / "again"), "--init", str(tmp_path / "small" / "last.pt"))
    assert infer_config(ck["model_state_dict"]) == SMALL and ck["train_args"]["preset"] == "small"
