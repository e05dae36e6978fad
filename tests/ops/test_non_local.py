import math

import pytest
import torch
from torch import nn
from torch.autograd import gradcheck

from torchvision_pose.ops import NonLocalBlock2d
from torchvision_pose.ops.non_local import _floor_affinities, _softmax_attention

MODES = ["embedded_gaussian", "dot_product", "gaussian"]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def perturb_W(block, seed=0):
    """Give the output projection W non-zero weights (it starts at zero)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in block.W.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return block


def reference_forward(block, x):
    """Per-position loop of Wang et al., Eq. 1: y_i = 1 / C(x) sum_j f(x_i, x_j) g(x_j)."""
    b, c, h, w = x.shape
    g_x = block.pool(block.g(x)).flatten(2)
    if block.mode == "gaussian":
        theta_x, phi_x = x.flatten(2), block.pool(x).flatten(2)
    else:
        theta_x, phi_x = block.theta(x).flatten(2), block.pool(block.phi(x)).flatten(2)
    n_i, n_j = theta_x.shape[-1], phi_x.shape[-1]
    y = torch.zeros(b, block.inter_channels, n_i, dtype=x.dtype)
    for n in range(b):
        for i in range(n_i):
            f = torch.stack([theta_x[n, :, i] @ phi_x[n, :, j] for j in range(n_j)])
            if block.mode == "dot_product":
                weights = f / n_j
            else:
                if block.use_scale:
                    f = f / theta_x.shape[1] ** 0.5
                weights = torch.exp(f) / torch.exp(f).sum()
            y[n, :, i] = sum(weights[j] * g_x[n, :, j] for j in range(n_j))
    return block.W(y.reshape(b, block.inter_channels, h, w)) + x


class TestNonLocalBlock2d:
    def test_smoke(self):
        block = NonLocalBlock2d(8)
        assert block(torch.randn(2, 8, 7, 7)).shape == (2, 8, 7, 7)
        assert block.inter_channels == 4
        assert "embedded_gaussian" in repr(block)

    @pytest.mark.parametrize("shape", [(1, 4, 2, 3), (2, 4, 7, 7), (3, 4, 14, 10)])
    @pytest.mark.parametrize("mode", MODES)
    @pytest.mark.parametrize("sub_sample", [False, True])
    def test_shape(self, shape, mode, sub_sample):
        block = perturb_W(NonLocalBlock2d(4, inter_channels=3, mode=mode, sub_sample=sub_sample, bn_layer=False))
        assert block(torch.randn(shape)).shape == shape

    @pytest.mark.parametrize("mode", MODES)
    @pytest.mark.parametrize("bn_layer", [True, False])
    @pytest.mark.parametrize("sub_sample", [False, True])
    def test_identity_at_init(self, mode, bn_layer, sub_sample):
        block = NonLocalBlock2d(6, mode=mode, sub_sample=sub_sample, bn_layer=bn_layer)
        x = torch.randn(3, 6, 7, 7)
        assert torch.equal(block(x), x)
        block.eval()
        assert torch.equal(block(x), x)

    @pytest.mark.parametrize("mode", MODES)
    @pytest.mark.parametrize("device", DEVICES)
    def test_matches_reference(self, mode, device):
        torch.manual_seed(0)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=2, mode=mode, bn_layer=False)).double()
        x = torch.randn(2, 4, 3, 4, dtype=torch.float64)
        expected = reference_forward(block, x)
        torch.testing.assert_close(block.to(device)(x.to(device)).cpu(), expected)

    def test_sharp_attention_keeps_the_float64_output(self):
        # Large features make a plain softmax with subnormal float32 weights (0 < a < 1.2e-38); the
        # block's floor lifts them (they slow CPU matmuls), which must leave the output as the
        # float64 loop's.
        torch.manual_seed(2)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=4, bn_layer=False))
        x = 10.0 * torch.randn(1, 4, 5, 5)
        with torch.no_grad():
            q, k = block.theta(x).flatten(2), block.phi(x).flatten(2)
            a = torch.softmax(q.transpose(1, 2) @ k, dim=-1)
            tiny = torch.finfo(torch.float32).tiny
            assert bool(((a > 0) & (a < tiny)).any()), "the input does not make subnormal weights"
            expected = reference_forward(block.double(), x.double())
            out = block.float()(x)
        torch.testing.assert_close(out.double(), expected, rtol=1e-4, atol=1e-4)

    @pytest.mark.parametrize("mode, scale", [("embedded_gaussian", 10.0), ("gaussian", 4.0)])
    def test_sharp_attention_backward_has_no_subnormals_and_the_reference_gradient(self, mode, scale):
        # The softmax's backward multiplies each weight by a gradient: weights near the smallest
        # normal float give subnormal products (a 5x slower CPU step). The block floors the
        # affinities at row max - ln(N) + 2 ln(eps), so no tensor kept for the backward holds a
        # subnormal, while the gradient stays the float64 loop's.
        torch.manual_seed(2)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=4, mode=mode, bn_layer=False))
        x = scale * torch.randn(1, 4, 5, 5)  # the float64 loop's unshifted exp must not overflow
        tiny = torch.finfo(torch.float32).tiny
        with torch.no_grad():
            q = x.flatten(2) if mode == "gaussian" else block.theta(x).flatten(2)
            k = x.flatten(2) if mode == "gaussian" else block.phi(x).flatten(2)
            a = torch.softmax(q.transpose(1, 2) @ k, dim=-1)
            assert bool(((a > 0) & (a < 1e-20)).any()), "the input does not make near-subnormal weights"
        saved = []

        def pack(t):
            saved.append(t.detach().clone())
            return t

        x32 = x.clone().requires_grad_()
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = block(x32)
        out.square().sum().backward()
        for t in saved:
            if t.is_floating_point():
                assert not bool(((t != 0) & (t.abs() < tiny)).any()), f"subnormal in a saved {list(t.shape)} tensor"
                assert not bool(((t != 0) & (t.abs() < 1e-20)).any()), f"near-subnormal in {list(t.shape)}"
        x64 = x.double().requires_grad_()
        reference_forward(block.double(), x64).square().sum().backward()
        torch.testing.assert_close(x32.grad.double(), x64.grad, rtol=1e-4, atol=1e-3)

    def test_floor_leaves_a_flat_softmax_unchanged(self):
        # Affinities within the margin of their row max are not touched: float64, ordinary
        # features, bit-equal to a plain softmax.
        torch.manual_seed(4)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=2, bn_layer=False)).double()
        x = torch.randn(2, 4, 3, 4, dtype=torch.float64)
        affinity = block.theta(x).flatten(2).transpose(1, 2) @ block.phi(x).flatten(2)
        assert torch.equal(_floor_affinities(affinity), affinity)
        torch.testing.assert_close(block.affinity(x), affinity)
        for dtype in (torch.float64, torch.float32, torch.float16, torch.bfloat16):
            sharp = torch.tensor([[[0.0, -10.0, -1000.0]]], dtype=dtype)
            margin = math.log(3) - 2 * math.log(torch.finfo(dtype).eps)
            expected = torch.tensor([[[0.0, -10.0, -margin]]], dtype=dtype)
            torch.testing.assert_close(_floor_affinities(sharp), expected, msg=str(dtype))

    @pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
    def test_half_precision_affinities_keep_a_sharp_attention(self, dtype):
        # Near 4096 bfloat16's spacing is 32: a floor of max - 12.4 rounds onto the max there, and
        # flooring in bfloat16 would raise every entry to it (a uniform attention).
        row = torch.tensor([[[4160.0, 4128.0, 0.0]]], dtype=dtype)
        if dtype == torch.bfloat16:
            assert torch.equal(_floor_affinities(row), torch.full_like(row, 4160.0))  # why it is not done so
        weights = _softmax_attention(row, floor=True)
        assert weights.dtype == dtype
        expected = torch.softmax(torch.tensor([4160.0, 4128.0, 0.0], dtype=torch.float64), 0)
        torch.testing.assert_close(weights[0, 0].double(), expected, atol=1e-3, rtol=0)
        if dtype != torch.bfloat16:
            return
        # A bfloat16 block with affinities near 4e5 (spacing 2048): the attention of its float32
        # copy (flooring in bfloat16 was off by 0.94 here).
        torch.manual_seed(3)
        block = NonLocalBlock2d(8, inter_channels=8, bn_layer=False)
        x = 300.0 * torch.randn(2, 8, 4, 4)
        with torch.no_grad():
            reference = block.attention(x)
            half = block.to(dtype).attention(x.to(dtype))
        assert reference.amax(-1).min() > 0.99  # sharp rows
        torch.testing.assert_close(half.float(), reference, atol=1e-3, rtol=0)

    @pytest.mark.parametrize("mode", MODES)
    def test_attention_is_the_weights_of_the_output(self, mode):
        # attention(x) is what forward applies: rows of the softmax modes sum to 1, and the output
        # is W(g(x) @ attention^T) + x, checked against the float64 loop.
        torch.manual_seed(6)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=3, mode=mode, bn_layer=False)).double()
        x = torch.randn(2, 4, 3, 5, dtype=torch.float64)
        a = block.attention(x)
        assert a.shape == (2, 15, 15)
        if mode != "dot_product":
            torch.testing.assert_close(a.sum(-1), torch.ones(2, 15, dtype=torch.float64))
        y = (block.g(x).flatten(2) @ a.transpose(1, 2)).reshape(2, 3, 3, 5)
        torch.testing.assert_close(block.W(y) + x, reference_forward(block, x))

    def test_floor_affinities_off_is_the_plain_softmax(self):
        torch.manual_seed(2)
        block = NonLocalBlock2d(4, inter_channels=4, bn_layer=False)
        x = 10.0 * torch.randn(1, 4, 5, 5)
        plain = NonLocalBlock2d(4, inter_channels=4, bn_layer=False, floor_affinities=False)
        plain.load_state_dict(block.state_dict())
        with torch.no_grad():
            expected = torch.softmax(block.affinity(x), dim=-1)
            assert torch.equal(plain.attention(x), expected)
            assert bool((expected < 1e-30).any()) and not bool((block.attention(x) < 1e-30).any())
        assert "floor_affinities=False" in repr(plain) and "floor_affinities" not in repr(block)

    @pytest.mark.parametrize("mode", ["embedded_gaussian", "gaussian"])
    def test_use_scale_matches_reference(self, mode):
        torch.manual_seed(5)
        block = perturb_W(NonLocalBlock2d(4, inter_channels=3, mode=mode, bn_layer=False, use_scale=True)).double()
        x = 3.0 * torch.randn(2, 4, 3, 4, dtype=torch.float64)
        torch.testing.assert_close(block(x), reference_forward(block, x))
        unscaled = NonLocalBlock2d(4, inter_channels=3, mode=mode, bn_layer=False).double()
        unscaled.load_state_dict(block.state_dict())  # no parameter of its own: the same weights
        assert not torch.allclose(unscaled(x), block(x))
        assert "use_scale=True" in repr(block) and "use_scale" not in repr(unscaled)

    def test_matches_reference_sub_sampled(self):
        torch.manual_seed(1)
        block = perturb_W(NonLocalBlock2d(4, mode="embedded_gaussian", sub_sample=True, bn_layer=False)).double()
        x = torch.randn(1, 4, 4, 5, dtype=torch.float64)
        torch.testing.assert_close(block(x), reference_forward(block, x))

    @pytest.mark.parametrize("mode", MODES)
    @pytest.mark.parametrize("bn_layer", [True, False])
    def test_output_depends_on_all_positions(self, mode, bn_layer):
        torch.manual_seed(2)
        block = perturb_W(NonLocalBlock2d(4, mode=mode, bn_layer=bn_layer)).eval()
        x = torch.randn(1, 4, 5, 6, requires_grad=True)
        block(x)[0, :, 1, 2].sum().backward()
        assert (x.grad[0].abs().sum(dim=0) > 0).all()

    def test_fresh_block_is_local(self):
        # Counter-example for the test above: at initialisation (W = 0) the block is the identity,
        # so an output depends on its own position only.
        x = torch.randn(1, 4, 5, 6, requires_grad=True)
        NonLocalBlock2d(4).eval()(x)[0, :, 1, 2].sum().backward()
        footprint = x.grad[0].abs().sum(dim=0) > 0
        assert footprint.sum() == 1 and footprint[1, 2]

    def test_trainable_at_init(self):
        # W starts at zero but still receives a gradient, so the block can learn; with batch norm
        # the zero is in gamma (not also in W's convolution, which would freeze both).
        for bn_layer in (True, False):
            block = NonLocalBlock2d(4, bn_layer=bn_layer)
            block(torch.randn(2, 4, 5, 5)).pow(2).sum().backward()
            last = block.W[1] if bn_layer else block.W
            assert last.weight.grad.abs().sum() > 0

    @pytest.mark.parametrize("mode", MODES)
    def test_gradcheck(self, mode):
        torch.manual_seed(3)
        block = perturb_W(NonLocalBlock2d(3, inter_channels=2, mode=mode)).double().eval()
        x = torch.randn(1, 3, 2, 3, dtype=torch.float64, requires_grad=True)
        assert gradcheck(block, (x,))

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="mode must be one of"):
            NonLocalBlock2d(4, mode="concatenation")
        with pytest.raises(ValueError, match="in_channels must be a positive int"):
            NonLocalBlock2d(0)
        with pytest.raises(ValueError, match="inter_channels must be a positive int"):
            NonLocalBlock2d(4, inter_channels=2.5)
        block = NonLocalBlock2d(4)
        with pytest.raises(ValueError, match=r"x must have shape \(B, 4, H, W\)"):
            block(torch.randn(1, 3, 5, 5))
        with pytest.raises(ValueError, match=r"x must have shape \(B, 4, H, W\)"):
            block(torch.randn(4, 5, 5))
        with pytest.raises(TypeError, match="use_scale must be a bool, instead got 1"):
            NonLocalBlock2d(4, use_scale=1)
        with pytest.raises(ValueError, match="use_scale applies to the softmax modes"):
            NonLocalBlock2d(4, mode="dot_product", use_scale=True)
        with pytest.raises(ValueError, match="sub_sample needs at least 2x2 positions"):
            NonLocalBlock2d(4, sub_sample=True)(torch.randn(1, 4, 1, 5))

    def test_is_module(self):
        block = NonLocalBlock2d(4, mode="gaussian")
        assert isinstance(block, nn.Module)
        assert block.theta is None and block.phi is None
