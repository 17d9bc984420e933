"""Backbones: one feature vector per frame.

``vgg16``: the paper's backbone, layer for layer as torchvision's ``vgg16().features`` (13 3x3
convolutions with ReLU, 5 max-pools; the same module indices), so torchvision's
``vgg16-397923af.pth`` loads from a file; the feature is the global average of the last
512-channel map. Frozen as in the paper unless fine-tuning is asked for.

``small``: our backbone for the robot's Celeron (2 cores, no AVX2): a stem convolution and seven
depthwise-separable blocks (MobileNet-style, BatchNorm folded away by the ONNX export), global
average pooled to 256 values; about 0.1 M parameters and 10 M multiply-adds at 120x160, trained on
the site's recordings. Both are fully convolutional and run at any input size.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

import torch
from torch import nn

IMAGENET_MEAN: Final = (0.485, 0.456, 0.406)
IMAGENET_STD: Final = (0.229, 0.224, 0.225)
BACKBONES: Final = ("small", "vgg16")
DEFAULT_INPUT_SIZE: Final = {"small": (120, 160), "vgg16": (224, 224)}  # (H, W); the camera is 4:3

# torchvision's vgg16 "D" configuration: conv widths, "M" = 2x2 max-pool.
VGG16_CFG: Final[tuple[int | str, ...]] = (
    64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M",
)  # fmt: skip
VGG16_CONV_INDICES: Final = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)

# small: stem width, then (out channels, stride) of each depthwise-separable block.
SMALL_STEM: Final = 24
SMALL_BLOCKS: Final = ((32, 2), (64, 2), (64, 1), (128, 2), (128, 1), (256, 2), (256, 1))


class BackboneError(ValueError):
    """A backbone cannot be built or its weights cannot be loaded; the message names the file."""


class Backbone(nn.Module):
    """image [B, 3, H, W] (normalised RGB) -> feature [B, feature_dim]."""

    name: str = ""
    feature_dim: int = 0

    def set_trainable(self, trainable: bool) -> None:
        for p in self.parameters():
            p.requires_grad_(trainable)


def vgg16_features() -> nn.Sequential:
    """torchvision's ``vgg16().features``: same layers, same indices (conv at VGG16_CONV_INDICES)."""
    layers: list[nn.Module] = []
    channels = 3
    for v in VGG16_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            assert isinstance(v, int)
            layers += [nn.Conv2d(channels, v, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = v
    return nn.Sequential(*layers)


class VGG16Backbone(Backbone):
    name = "vgg16"
    feature_dim = 512

    def __init__(self) -> None:
        super().__init__()
        self.features = vgg16_features()  # attribute name = torchvision's, so keys are "features.N.*"
        self.pool = nn.AdaptiveAvgPool2d(1)
        for m in self.features:
            if isinstance(m, nn.Conv2d):  # torchvision's init, for training without the ImageNet weights
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                assert m.bias is not None
                nn.init.zeros_(m.bias)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.pool(self.features(image)), 1)

    def load_torchvision(self, path: str | Path) -> None:
        """Load a torchvision-format VGG-16 state dict (``features.N.weight`` ...; the classifier's
        keys are ignored; a bare ``vgg16().features`` state dict with ``N.weight`` keys also works)."""
        path = Path(path)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)  # weights only: no code runs
        except FileNotFoundError:
            raise BackboneError(f"{path}: no such VGG-16 weights file") from None
        except Exception as exc:  # torch raises pickle, zip and runtime errors alike for a bad file
            raise BackboneError(f"{path}: not a torch state dict: {exc}") from exc
        if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise BackboneError(f"{path}: holds a {type(state).__name__}, not a state dict")
        if not any(str(k).startswith("features.") for k in state):
            state = {f"features.{k}": v for k, v in state.items()}
        own = self.features.state_dict()
        missing = [f"features.{k}" for k in own if f"features.{k}" not in state]
        if missing:
            raise BackboneError(f"{path}: not a VGG-16 state dict: missing {', '.join(missing[:4])}")
        for k, want in own.items():
            got = state[f"features.{k}"]
            if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(want.shape):
                shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
                raise BackboneError(
                    f"{path}: features.{k} has shape {shape}, VGG-16 needs {tuple(want.shape)}"
                )
        self.features.load_state_dict({k: state[f"features.{k}"] for k in own})


def _conv_bn(cin: int, cout: int, kernel: int, stride: int, groups: int = 1) -> list[nn.Module]:
    return [
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    ]


class SmallBackbone(Backbone):
    """Stem 3x3/2, then depthwise 3x3 + pointwise 1x1 blocks; ReLU only (int8-friendly, no hard-swish)."""

    name = "small"

    def __init__(self, stem: int = SMALL_STEM, blocks: tuple[tuple[int, int], ...] = SMALL_BLOCKS) -> None:
        super().__init__()
        layers = _conv_bn(3, stem, 3, 2)
        channels = stem
        for cout, stride in blocks:
            layers += _conv_bn(channels, channels, 3, stride, groups=channels)
            layers += _conv_bn(channels, cout, 1, 1)
            channels = cout
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.feature_dim = channels
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.pool(self.features(image)), 1)


def build_backbone(name: str, weights: str | Path | None = None) -> Backbone:
    """``small`` or ``vgg16``; ``weights`` (vgg16 only) is a torchvision-format state dict file."""
    if name == "vgg16":
        vgg = VGG16Backbone()
        if weights is not None:
            vgg.load_torchvision(weights)
        return vgg
    if name == "small":
        if weights is not None:
            raise BackboneError(f"{weights}: the small backbone has no pretrained weights; it trains here")
        return SmallBackbone()
    raise BackboneError(f"unknown backbone {name!r}: choose one of {', '.join(BACKBONES)}")


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
