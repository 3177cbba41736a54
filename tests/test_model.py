import torch

from datagen.model import HEADS, RotationModel, correlation_volume, count_parameters, rotation_loss
from datagen.model.extractor import ResUNetEncoder

torch.set_num_threads(2)


def test_encoder_gives_32_channels_at_quarter_resolution():
    enc = ResUNetEncoder().eval()
    with torch.no_grad():
        f = enc(torch.randn(2, 3, 64, 96))
    assert f.shape == (2, 32, 16, 24)


def test_heads_output_360_logits_each():
    m = RotationModel(64).eval()
    with torch.no_grad():
        out = m(torch.randn(3, 3, 64, 64), torch.randn(3, 3, 64, 64))
    assert set(out) == set(HEADS) == {"rel_yaw", "pitch1", "pitch2"}
    for v in out.values():
        assert v.shape == (3, 360)
    # three heads without weight sharing
    ptrs = [m.heads[k].fc2.weight.data_ptr() for k in HEADS]
    assert len(set(ptrs)) == 3
    assert not torch.equal(out["rel_yaw"], out["pitch1"])


def test_parameter_count_at_128_is_about_19m():
    # Encoder 13,766,432 + 3 heads x 1,798,760 (the head's first block sees 32*32 = 1024 channels).
    m = RotationModel(128)
    n = count_parameters(m)
    assert n == 19_162_712
    assert abs(n - 19e6) / 19e6 < 0.02  # "about 19M", as in the reference
    assert count_parameters(m.encoder) == 13_766_432
    # The input size reaches only each head's first block (1x1 conv, projection, BN over h*w channels)
    # and its first FC layer (256 x (h/16)^2 inputs): at 64x64 both see 256 instead of 1024.
    assert count_parameters(RotationModel(64)) == n - 3 * (1024 - 256) * (128 + 512 + 2 + 512)


def test_correlation_volume_matches_explicit_loop():
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(2, 5, 3, 4, generator=g), torch.randn(2, 5, 3, 4, generator=g)
    corr = correlation_volume(f1, f2)
    assert corr.shape == (2, 12, 3, 4)
    expect = torch.zeros(2, 12, 3, 4)
    for b in range(2):
        for y1 in range(3):
            for x1 in range(4):
                for y2 in range(3):
                    for x2 in range(4):
                        expect[b, y1 * 4 + x1, y2, x2] = (f1[b, :, y1, x1] * f2[b, :, y2, x2]).sum() / 5 ** 0.5
    torch.testing.assert_close(corr, expect)
    torch.testing.assert_close(corr, torch.einsum("bcij,bckl->bijkl", f1, f2).reshape(2, 12, 3, 4) / 5 ** 0.5)


def test_correlation_volume_shape_in_model():
    m = RotationModel(64).eval()
    seen = {}

    def grab(mod, args):
        seen["x"] = args[0].shape

    m.heads["rel_yaw"].register_forward_pre_hook(grab)
    with torch.no_grad():
        m(torch.randn(2, 3, 64, 64), torch.randn(2, 3, 64, 64))
    assert seen["x"] == (2, 16 * 16, 16, 16)


def test_loss_is_sum_of_three_cross_entropies():
    logits = {k: torch.randn(4, 360) for k in HEADS}
    batch = {f"{k}_bin": torch.randint(0, 360, (4,)) for k in HEADS}
    total, parts = rotation_loss(logits, batch)
    expect = sum(torch.nn.functional.cross_entropy(logits[k], batch[f"{k}_bin"]) for k in HEADS)
    torch.testing.assert_close(total, expect)
    assert abs(sum(parts.values()) - total.item()) < 1e-4


def test_bad_image_size_is_refused():
    import pytest
    with pytest.raises(ValueError, match="multiple of 64"):
        RotationModel(96)


def _bn_model(encoder_pass, seed=0):
    torch.manual_seed(seed)
    return RotationModel(64, encoder_pass=encoder_pass)


def test_separate_encoder_pass_equals_two_encoder_calls_and_differs_from_joint_in_training():
    g = torch.Generator().manual_seed(1)
    img1, img2 = torch.randn(3, 3, 64, 64, generator=g), torch.randn(3, 3, 64, 64, generator=g) * 2 + 1
    sep, joint = _bn_model("separate").train(), _bn_model("joint").train()
    joint.load_state_dict(sep.state_dict())
    seen = {}
    sep.heads["rel_yaw"].register_forward_pre_hook(lambda m, a: seen.__setitem__("sep", a[0]))
    joint.heads["rel_yaw"].register_forward_pre_hook(lambda m, a: seen.__setitem__("joint", a[0]))
    # The oracle: the reference trainer's two calls on a copy of the encoder, volume by einsum.
    ref = _bn_model("separate").train()
    ref.load_state_dict(sep.state_dict())
    with torch.no_grad():
        sep(img1, img2)
        joint(img1, img2)
        f1, f2 = ref.encoder(img1), ref.encoder(img2)
    expect = torch.einsum("bcij,bckl->bijkl", f1, f2).reshape(3, 16 * 16, 16, 16) / 32 ** 0.5
    torch.testing.assert_close(seen["sep"], expect)
    assert (seen["joint"] - expect).abs().max() > 1e-2  # shared batch statistics change the features
    # Two encoder calls update the BatchNorm running statistics twice, as the reference does.
    for a, b in ((sep, ref), (sep, joint)):
        same = torch.equal(a.encoder.stem[1].running_mean, b.encoder.stem[1].running_mean)
        assert same == (b is ref)
    # In eval mode (running statistics) both passes give the same logits.
    sep.eval(), joint.eval()
    joint.load_state_dict(sep.state_dict())
    with torch.no_grad():
        a, b = sep(img1, img2), joint(img1, img2)
    for k in HEADS:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-4)


def test_default_encoder_pass_is_the_reference_and_bad_values_are_refused():
    import pytest
    assert RotationModel(64).config["encoder_pass"] == "separate"
    with pytest.raises(ValueError, match="encoder_pass"):
        RotationModel(64, encoder_pass="both")
