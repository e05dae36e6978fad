"""The non-local block of Wang et al., "Non-local Neural Networks" (CVPR 2018), for 2D feature maps.

The paper this package implements places one such block after RoI pooling as spatial
self-attention over each RoI's feature map.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchvision_pose._checks import check_positive_int as _check_positive_int

__all__ = ["NonLocalBlock2d"]

_MODES = ("embedded_gaussian", "dot_product", "gaussian")


def _floor_affinities(affinity: Tensor) -> Tensor:
    """Each row of ``affinity`` raised to at least ``max + 2 ln(eps) - ln(N_j)`` (see
    :class:`NonLocalBlock2d`); the raised entries get no gradient."""
    # eps = 2 ** -bits, bits the mantissa's (torch.finfo is not scriptable).
    bits = 23
    if affinity.dtype == torch.float64:
        bits = 52
    elif affinity.dtype == torch.float16:
        bits = 10
    elif affinity.dtype == torch.bfloat16:
        bits = 7
    margin = math.log(affinity.shape[-1]) + 2.0 * bits * math.log(2.0)
    floor = affinity.detach().amax(dim=-1, keepdim=True) - margin
    if affinity.requires_grad:
        # where's backward keeps a boolean mask (maximum's and clamp's keep the affinities) and
        # runs faster; without autograd, clamp is the faster forward.
        return torch.where(affinity < floor, floor, affinity)
    return affinity.clamp(min=floor)


def _softmax_attention(affinity: Tensor, floor: bool) -> Tensor:
    """The softmax over ``j`` of ``affinity`` ``(B, N_i, N_j)``, floored first if ``floor``, in the
    affinity's dtype. Half-precision affinities are floored and normalized in float32: their
    spacing (32 near 4096 in bfloat16) is coarser than the floor's margin (about 14), which would
    round the floor onto the row's maximum and make the attention uniform."""
    dtype = affinity.dtype
    if dtype == torch.float16 or dtype == torch.bfloat16:
        affinity = affinity.float()
    if floor:
        affinity = _floor_affinities(affinity)
    return torch.softmax(affinity, dim=-1).to(dtype)


def _positions(x: Tensor) -> Tensor:
    """``(B, C, H, W) -> (B, C, H * W)``, the batch size the inferred one: ``flatten(2)`` exports to
    ONNX as a reshape to ``(B, C, -1)``, which onnxruntime cannot resolve for ``B = 0`` (an image
    without detections); ``(-1, C, H * W)`` resolves to 0 rows."""
    _, c, h, w = x.shape
    return x.reshape(-1, c, h * w)


class NonLocalBlock2d(nn.Module):
    r"""Non-local block with a residual connection, ``z = W y + x`` (Wang et al., 2018, Eq. 1 and 6).

    .. math::
        y_i = \frac{1}{C(x)} \sum_j f(x_i, x_j)\, g(x_j)

    over all positions ``j`` of the feature map, with ``g`` a 1x1 convolution to
    ``inter_channels`` and

    * ``"embedded_gaussian"``: ``f = exp(theta(x_i)^T phi(x_j))``, ``C = sum_j f`` (a softmax);
    * ``"gaussian"``: ``f = exp(x_i^T x_j)`` on the input itself, ``C = sum_j f`` (a softmax);
    * ``"dot_product"``: ``f = theta(x_i)^T phi(x_j)``, ``C = N_j``, the number of positions.

    ``theta`` and ``phi`` are 1x1 convolutions to ``inter_channels``. ``W`` is a 1x1 convolution back
    to ``in_channels``, followed by batch norm if ``bn_layer``. The last layer of ``W`` (the batch
    norm's ``gamma`` and ``beta`` with ``bn_layer``, else the convolution's weight and bias) starts
    at zero, so a fresh block is the identity and can be inserted into a pretrained network.
    (With batch norm the convolution keeps its default initialisation: zeroing both it and
    ``gamma`` would leave every gradient of ``W`` at zero forever.)

    With ``floor_affinities`` (the default) the softmax modes raise each row of affinities to at
    least ``max + 2 ln(eps) - ln(N_j)`` before the softmax (``eps`` float32's or float64's machine
    epsilon: half-precision affinities are floored and normalized in float32, as their spacing can
    exceed the margin, and the weights rounded back; 37 below the row's maximum in float32 for 196
    positions). A raised entry's weight is at most
    ``eps^2 / N_j`` before and after, and the other weights move by a relative ``eps^2`` through
    the normalization, so the output is the formula's to the dtype's precision; raised entries
    get no gradient. In exchange no weight falls below ``eps^2 / N_j^2`` (4e-19 in float32), so
    neither the weights nor the products of the softmax's backward (for upstream gradients above
    about 1e-19) reach the subnormal range, which sharp attention otherwise fills and x86 CPUs
    process several times slower (``benchmarks/speed.py`` measures it). Rounded back to float16,
    weights below about 6e-8 become 0 (GPUs do not slow down on subnormals anyway).

    Args:
        in_channels: channels ``C`` of the input.
        inter_channels: channels of the embeddings; default ``max(in_channels // 2, 1)``.
        mode: ``"embedded_gaussian"`` | ``"dot_product"`` | ``"gaussian"``.
        sub_sample: 2x2 max-pool the ``phi`` and ``g`` branches (the keys and values), which
            quarters the cost of the attention.
        bn_layer: add batch norm after ``W``.
        use_scale: divide the affinities of the softmax modes by ``sqrt(d)``, ``d`` the channels of
            ``theta`` (``inter_channels``; ``in_channels`` in ``"gaussian"`` mode), as Transformer
            attention and several non-local implementations do. The paper's formula, and the
            default, has no scale; without it, large features make the attention nearly one-hot.
        floor_affinities: the floor above (default ``True``); ``False`` runs the formula's plain
            softmax, for comparison.

    Shape:
        - input: ``(B, C, H, W)``
        - output: ``(B, C, H, W)``

    Example:
        >>> block = NonLocalBlock2d(16)
        >>> x = torch.randn(2, 16, 7, 7)
        >>> torch.equal(block(x), x)  # the identity at initialisation
        True
    """

    def __init__(
        self,
        in_channels: int,
        inter_channels: int | None = None,
        mode: str = "embedded_gaussian",
        sub_sample: bool = False,
        bn_layer: bool = True,
        use_scale: bool = False,
        floor_affinities: bool = True,
    ) -> None:
        super().__init__()
        in_channels = _check_positive_int(in_channels, "in_channels")
        if inter_channels is None:
            inter_channels = max(in_channels // 2, 1)
        inter_channels = _check_positive_int(inter_channels, "inter_channels")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, instead got {mode!r}")
        self.in_channels = in_channels
        self.inter_channels = inter_channels
        self.mode = mode
        self.sub_sample = bool(sub_sample)
        for name, flag in (("use_scale", use_scale), ("floor_affinities", floor_affinities)):
            if not isinstance(flag, bool):
                raise TypeError(f"{name} must be a bool, instead got {flag!r}")
        if use_scale and mode == "dot_product":
            raise ValueError("use_scale applies to the softmax modes ('embedded_gaussian', 'gaussian'), "
                             "instead got mode='dot_product'")
        self.use_scale = use_scale
        self.floor_affinities = floor_affinities

        self.g = nn.Conv2d(in_channels, inter_channels, kernel_size=1)
        if mode == "gaussian":
            self.theta = None
            self.phi = None
        else:
            self.theta = nn.Conv2d(in_channels, inter_channels, kernel_size=1)
            self.phi = nn.Conv2d(in_channels, inter_channels, kernel_size=1)
        self.pool = nn.MaxPool2d(kernel_size=2) if sub_sample else nn.Identity()

        conv_w = nn.Conv2d(inter_channels, in_channels, kernel_size=1)
        if bn_layer:
            bn = nn.BatchNorm2d(in_channels)
            nn.init.zeros_(bn.weight)
            nn.init.zeros_(bn.bias)
            self.W: nn.Module = nn.Sequential(conv_w, bn)
        else:
            nn.init.zeros_(conv_w.weight)
            nn.init.zeros_(conv_w.bias)
            self.W = conv_w

    def _check_input(self, x: Tensor) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a torch.Tensor, instead got {type(x).__name__}")
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x must have shape (B, {self.in_channels}, H, W), instead got {list(x.shape)}")
        if self.sub_sample and (x.shape[2] < 2 or x.shape[3] < 2):
            raise ValueError(f"sub_sample needs at least 2x2 positions, instead got x of shape {list(x.shape)}")

    def affinity(self, x: Tensor) -> Tensor:
        """The pairwise affinities ``theta(x_i)^T phi(x_j)`` (``x_i^T x_j`` in ``"gaussian"``
        mode), scaled if ``use_scale``: ``(B, N_i, N_j)`` with ``N_i = H * W`` and ``N_j`` the
        positions of the (sub-sampled) keys."""
        self._check_input(x)
        if self.theta is None or self.phi is None:  # gaussian: the affinity of the raw features
            query = _positions(x)  # (B, C, Ni)
            key = _positions(self.pool(x))  # (B, C, Nj)
        else:
            query = _positions(self.theta(x))
            key = _positions(self.pool(self.phi(x)))
        affinity = query.transpose(1, 2) @ key  # (B, Ni, Nj)
        if self.use_scale:
            affinity = affinity * (query.shape[1] ** -0.5)
        return affinity

    def attention(self, x: Tensor) -> Tensor:
        """The weights ``f(x_i, x_j) / C(x)`` the block applies, ``(B, N_i, N_j)``: a softmax over
        ``j`` (each row sums to 1; floored if ``floor_affinities``), or the affinity over ``N_j``
        in ``"dot_product"`` mode. E.g. ``attention(x)[b, i].reshape(H, W)`` (without
        ``sub_sample``) is where output position ``i`` looks."""
        affinity = self.affinity(x)
        if self.mode == "dot_product":
            return affinity / affinity.shape[-1]
        return _softmax_attention(affinity, self.floor_affinities)

    def forward(self, x: Tensor) -> Tensor:
        attention = self.attention(x)  # checks x
        b, _, h, w = x.shape
        value = _positions(self.pool(self.g(x)))  # (B, Ci, Nj)
        y = (value @ attention.transpose(1, 2)).reshape(b, self.inter_channels, h, w)  # (B, Ci, Ni)
        return self.W(y) + x

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, inter_channels={self.inter_channels}, mode={self.mode!r}, "
            f"sub_sample={self.sub_sample}" + (", use_scale=True" if self.use_scale else "")
            + ("" if self.floor_affinities else ", floor_affinities=False")
        )
