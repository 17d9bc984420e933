"""RoomNet: the head over cached backbone features, and the complete model for reference.

The head (exported as ``head.onnx``) combines, as in the paper, the current frame's feature x_t,
the short-term queue (n1 features every t1 s, newest = x_t) through an LSTM, and the long-term
memory bank (n2 features every t2 s) read by an attention block whose query is x_t; the LSTM's
last state and the attention output are concatenated into a softmax over m rooms + transit.

``mode`` builds the ablations of the report with the same code: ``single`` (backbone + linear,
no memory), ``lstm`` (short queue only), ``attention`` (long bank only), ``full`` (RoomNet).
"""

from __future__ import annotations

import math
from typing import Final

import torch
from torch import nn

from models.backbones import Backbone

HEAD_MODES: Final = ("single", "lstm", "attention", "full")
MASK_BIAS: Final = (
    -1e4
)  # added to the scores of empty long-term slots: finite, so an all-empty bank is no NaN


class RoomNetHead(nn.Module):
    """forward(current [B,D], short [B,n1,D], long [B,n2,D], long_mask [B,n2]) -> logits [B, m+1].

    ``long_mask`` is 1 for a real long-term slot, 0 for one padded at start-up (it repeats the
    oldest available feature, and attention leaves it out). The short queue's padded slots are
    fed as they are: the oldest feature repeated, as if the robot had stood still.
    """

    def __init__(
        self,
        feature_dim: int,
        num_classes: int,
        *,
        mode: str = "full",
        hidden: int = 128,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        if mode not in HEAD_MODES:
            raise ValueError(f"unknown head mode {mode!r}: choose one of {', '.join(HEAD_MODES)}")
        self.mode = mode
        self.feature_dim = feature_dim
        self.num_classes = num_classes
        self.hidden = hidden
        self.drop = nn.Dropout(dropout)
        if mode == "single":
            self.classifier = nn.Linear(feature_dim, num_classes)
            return
        # One projection for every feature: VGG's 512 and the small net's 256 come to the same width,
        # and LayerNorm evens out the very different feature scales of the two backbones.
        self.proj = nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, hidden), nn.ReLU())
        width = 0
        if mode in ("lstm", "full"):
            self.lstm = nn.LSTM(hidden, hidden, batch_first=True)
            width += hidden
        if mode in ("attention", "full"):
            self.query = nn.Linear(hidden, hidden)
            self.key = nn.Linear(hidden, hidden)
            self.value = nn.Linear(hidden, hidden)
            self.out = nn.Linear(hidden, hidden)
            width += hidden
        self.classifier = nn.Linear(width, num_classes)

    def forward(
        self, current: torch.Tensor, short: torch.Tensor, long: torch.Tensor, long_mask: torch.Tensor
    ) -> torch.Tensor:
        if self.mode == "single":
            return self.classifier(self.drop(current))
        parts = []
        if self.mode in ("lstm", "full"):
            seq = self.proj(self.drop(short))  # [B, n1, H]
            out, _ = self.lstm(seq)
            parts.append(out[:, -1])  # the state after the newest (current) frame
        if self.mode in ("attention", "full"):
            x = self.proj(self.drop(current))  # [B, H]: the query is the current frame
            mem = self.proj(self.drop(long))  # [B, n2, H]
            q = self.query(x).unsqueeze(1)  # [B, 1, H]
            scores = (q * self.key(mem)).sum(-1) / math.sqrt(self.hidden)  # [B, n2]
            scores = scores + (1.0 - long_mask) * MASK_BIAS
            weights = torch.softmax(scores, dim=-1).unsqueeze(-1)
            context = (weights * self.value(mem)).sum(1)  # [B, H]
            parts.append(x + self.out(context))  # residual: with an empty bank the current frame remains
        return self.classifier(self.drop(torch.cat(parts, dim=-1)))


class RoomNetProbs(nn.Module):
    """The head with its softmax: what ``head.onnx`` computes."""

    def __init__(self, head: RoomNetHead) -> None:
        super().__init__()
        self.head = head

    def forward(
        self, current: torch.Tensor, short: torch.Tensor, long: torch.Tensor, long_mask: torch.Tensor
    ) -> torch.Tensor:
        return torch.softmax(self.head(current, short, long, long_mask), dim=-1)


class RoomNet(nn.Module):
    """The complete model on images (the paper's figure): every frame through the one backbone.

    forward(current [B,3,H,W], short [B,n1,3,H,W], long [B,n2,3,H,W], long_mask [B,n2])
    -> logits [B, m+1]. Training and the robot use the two halves separately, so each frame's
    backbone runs once; this module is the reference that the split must equal.
    """

    def __init__(self, backbone: Backbone, head: RoomNetHead) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head

    def forward(
        self, current: torch.Tensor, short: torch.Tensor, long: torch.Tensor, long_mask: torch.Tensor
    ) -> torch.Tensor:
        b, n1, n2 = current.shape[0], short.shape[1], long.shape[1]
        frames = torch.cat([current, short.flatten(0, 1), long.flatten(0, 1)])
        feats = self.backbone(frames)
        f_cur, f_short, f_long = feats[:b], feats[b : b + b * n1], feats[b + b * n1 :]
        return self.head(f_cur, f_short.view(b, n1, -1), f_long.view(b, n2, -1), long_mask)
