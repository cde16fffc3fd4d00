import torch
import torch.nn.functional as F

from slfm_cli.core.nets import ResidualMLP, add_mish, mish


def test_sampling_mish_is_mish_without_subnormals():
    x = torch.cat([torch.linspace(-1000.0, 1000.0, 20001), torch.tensor([-87.5, -80.0, -79.9, 0.0, 20.0, 20.1])])
    with torch.no_grad():
        fast = mish(x)
    reference = F.mish(x.double())
    kept = x >= -80
    torch.testing.assert_close(fast[kept].double(), reference[kept], rtol=2e-6, atol=1e-37)
    # below the clamp: |x| e^-80 (about 1.8e-35 |x|) instead of about 2 |x| e^x
    assert (fast[~kept].abs() <= 2e-35 * x[~kept].abs()).all() and (fast[~kept] <= 0).all()
    tiny = torch.finfo(torch.float32).tiny
    assert ((fast == 0) | (fast.abs() >= tiny)).all()  # nothing subnormal reaches the next layer


def test_mish_under_autograd_is_torchs_kernel():
    x = torch.linspace(-30.0, 30.0, 301, requires_grad=True)
    y = mish(x)
    torch.testing.assert_close(y, F.mish(x), rtol=0, atol=0)
    y.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_residual_mlp_trunk_after_input_layer():
    torch.manual_seed(0)
    net = ResidualMLP(5, 3, 16, 2)
    x = torch.randn(4, 5)
    with torch.no_grad():
        torch.testing.assert_close(net(x), net.trunk(net.inp(x)), rtol=0, atol=0)


def test_fused_residual_is_bit_identical():
    g = torch.Generator().manual_seed(1)
    h, y = torch.randn(64, 32, generator=g), torch.randn(64, 32, generator=g) * 50
    with torch.no_grad():
        assert torch.equal(add_mish(h, y.clone()), h + mish(y))
    net = ResidualMLP(5, 3, 16, 2)
    x = torch.randn(4, 5, generator=g)
    with torch.no_grad():
        sampled = net(x)
    torch.testing.assert_close(sampled, net(x), rtol=1e-5, atol=1e-6)  # autograd path: torch's Mish
