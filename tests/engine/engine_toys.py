"""Tiny stand-ins shared by the engine tests: a dataset of random images with pose-like targets
and a model that returns a dict of losses the way torchvision detection models do."""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.data import Dataset


class ToyDataset(Dataset):
    """``n`` items; each image is noise drawn from the (seeded) global RNG, as an augmentation
    would, so the tests see whether the engine's per-sample seeding makes it reproducible."""

    def __init__(self, n: int = 8, size: int = 4) -> None:
        self.n = n
        self.size = size

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        image = torch.full((3, self.size, self.size), float(i)) + 0.1 * torch.rand(3, self.size, self.size)
        target = {"value": torch.tensor([float(i)]), "index": i}
        return image, target


class _NaNGradient(torch.autograd.Function):
    """The identity, whose backward pass returns NaN: a finite loss with a non-finite gradient."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * float("nan")


class ToyModel(nn.Module):
    """Loss terms ``loss_a`` (a regression of each image's mean to its target, mean over the
    batch) and ``loss_b`` (weight decay-like); ``nan_at`` makes ``loss_b`` NaN from that call on,
    ``nan_grad_at`` makes its gradient NaN (the loss stays finite)."""

    def __init__(self, nan_at: int | None = None, noisy: bool = False, nan_grad_at: int | None = None) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 1)
        self.calls = 0
        self.nan_at = nan_at
        self.nan_grad_at = nan_grad_at
        self.noisy = noisy

    def forward(self, images, targets):
        x = torch.stack([im.mean(dim=(1, 2)) for im in images])
        y = torch.cat([t["value"] for t in targets])
        pred = self.lin(x).squeeze(1)
        if self.noisy:  # consumes the global RNG as torchvision's RoI sampling does
            pred = pred + 0.01 * torch.randn_like(pred)
        loss_b = (self.lin.weight ** 2).sum() * 0.01
        if self.nan_at is not None and self.calls >= self.nan_at:
            loss_b = loss_b * float("nan")
        if self.nan_grad_at is not None and self.calls >= self.nan_grad_at:
            loss_b = _NaNGradient.apply(loss_b)
        self.calls += 1
        return {"loss_a": ((pred - y) ** 2).mean(), "loss_b": loss_b}
