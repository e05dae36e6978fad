"""The non-local block of Wang et al., "Non-local Neural Networks" (CVPR 2018), for 2D feature maps.

The paper this package implements places one such block after RoI pooling as spatial
self-attention over each RoI's feature map.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["NonLocalBlock2d"]

_MODES = ("embedded_gaussian", "dot_product", "gaussian")


def _check_positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, instead got {value!r}")
    return value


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

    The softmax modes floor each row of affinities at its maximum minus
    ``ln(N_j) - 2 ln(eps)`` (``eps`` of the dtype, 37 for float32 and 196 positions) before the
    softmax. That changes no weight above ``eps^2 / N_j``, so the output is the formula's to the
    dtype's precision, and it keeps the weights, and the products of the softmax's backward, clear
    of subnormal floats, which sharp attention otherwise produces and x86 CPUs process several
    times slower (a 128-RoI training step of a 256-channel block at 14x14 took 5x longer). Floored
    entries get no gradient.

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
    ) -> None:
        super().__init__()
        _check_positive_int(in_channels, "in_channels")
        if inter_channels is None:
            inter_channels = max(in_channels // 2, 1)
        _check_positive_int(inter_channels, "inter_channels")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, instead got {mode!r}")
        self.in_channels = in_channels
        self.inter_channels = inter_channels
        self.mode = mode
        self.sub_sample = bool(sub_sample)
        if use_scale and mode == "dot_product":
            raise ValueError("use_scale applies to the softmax modes ('embedded_gaussian', 'gaussian'), "
                             "instead got mode='dot_product'")
        self.use_scale = bool(use_scale)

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

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a torch.Tensor, instead got {type(x).__name__}")
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x must have shape (B, {self.in_channels}, H, W), instead got {list(x.shape)}")
        b, _, h, w = x.shape
        if self.sub_sample and (h < 2 or w < 2):
            raise ValueError(f"sub_sample needs at least 2x2 positions, instead got x of shape {list(x.shape)}")
        value = self.pool(self.g(x)).flatten(2)  # (B, Ci, Nj)
        if self.theta is None:  # gaussian: the affinity of the raw features
            query = x.flatten(2)  # (B, C, Ni)
            key = self.pool(x).flatten(2)  # (B, C, Nj)
        else:
            query = self.theta(x).flatten(2)
            key = self.pool(self.phi(x)).flatten(2)
        affinity = query.transpose(1, 2) @ key  # (B, Ni, Nj)
        if self.use_scale:
            affinity = affinity * (query.shape[1] ** -0.5)
        if self.mode == "dot_product":
            attention = affinity / key.shape[-1]
        else:
            attention = torch.softmax(self._floored(affinity), dim=-1)
        y = (value @ attention.transpose(1, 2)).reshape(b, self.inter_channels, h, w)  # (B, Ci, Ni)
        return self.W(y) + x

    @staticmethod
    def _floored(affinity: Tensor) -> Tensor:
        # Each row raised to at least (row max - ln(N_j) + 2 ln(eps)): see the class docstring.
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
        return torch.maximum(affinity, floor)

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, inter_channels={self.inter_channels}, mode={self.mode!r}, "
            f"sub_sample={self.sub_sample}" + (", use_scale=True" if self.use_scale else "")
        )
