"""The default scout detector: a compact CenterNet (objects as points) in plain torch.

Reference: X. Zhou, D. Wang, P. Krähenbühl, *Objects as Points*, arXiv:1904.07850
(2019): an anchor-free single-stage detector that predicts, on one stride-8 grid, a
heatmap per class whose peaks are object centres, plus each centre's sub-cell offset
and box size. Targets are elliptical Gaussians sized by the box (TTFNet, Liu et al.,
AAAI 2020), so a plant's whole footprint teaches its centre.

Backbone: a small strided CNN (3x3 convolutions down to stride 8, depthwise-separable
residual blocks, one stride-16 stage fed back up for context), about 0.13 M parameters:
at 640 x 384 a forward pass is ~0.3 GMAC, a few tens of ms on one core. Objects at
scout altitude are 10-80 px wide, so one stride-8 level sees them all.

``UltralyticsHead`` wraps the network for export: heatmap peaks (3x3 max-pool, as
CenterNet decodes) and boxes in the Ultralytics ``[1, 4 + nc, N]`` layout, ``cx, cy, w,
h`` in input pixels, so ``aqr_field.perception.detector`` reads it like a YOLO export.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["STRIDE", "CenterNetTiny", "UltralyticsHead", "centernet_loss", "load_onnx_weights",
           "freeze_batchnorm"]

STRIDE = 8
PRIOR = 0.01  # initial heatmap probability (focal-loss initialisation, RetinaNet)


class ConvBN(nn.Sequential):
    """Convolution, batch norm, ReLU."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, stride: int = 1, groups: int = 1):
        # odd kernels keep the size (padding k // 2); an even one is a patchify stem
        super().__init__(
            nn.Conv2d(c_in, c_out, k, stride, k // 2 if k % 2 else 0, groups=groups, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class SeparableBlock(nn.Module):
    """Residual depthwise-separable block: ``x + pointwise(depthwise(x))``."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(ConvBN(c, c, 3, groups=c), ConvBN(c, c, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class CenterNetTiny(nn.Module):
    """Heatmap logits ``(B, nc, H/8, W/8)`` and box terms ``(B, 4, H/8, W/8)``.

    Box terms per cell: offset logits (x, y; sigmoid gives the centre inside the cell)
    and log size (w, h) in stride units. Input ``(B, 3, H, W)`` RGB in [0, 1], H and W
    multiples of 16.
    """

    def __init__(self, num_classes: int = 3, width: tuple[int, int, int] = (32, 64, 128)):
        super().__init__()
        c2, c3, c4 = width
        self.num_classes = num_classes
        self.stem = ConvBN(3, c2, 4, 4)  # 4x4 patches: stride 4 at a fraction of the cost
        self.stage3 = nn.Sequential(ConvBN(c2, c3, 3, 2), SeparableBlock(c3), SeparableBlock(c3))
        self.stage4 = nn.Sequential(ConvBN(c3, c4, 3, 2), SeparableBlock(c4), SeparableBlock(c4))
        self.lateral = ConvBN(c4, c3, 1)
        self.neck = SeparableBlock(c3)
        self.heat = nn.Sequential(ConvBN(c3, c3, 3, groups=c3), ConvBN(c3, c3, 1),
                                  nn.Conv2d(c3, num_classes, 1))
        self.box = nn.Sequential(ConvBN(c3, c3, 3, groups=c3), ConvBN(c3, c3, 1),
                                 nn.Conv2d(c3, 4, 1))
        nn.init.constant_(self.heat[-1].bias, -math.log((1 - PRIOR) / PRIOR))
        nn.init.zeros_(self.box[-1].weight)
        nn.init.zeros_(self.box[-1].bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s8 = self.stage3(self.stem(x))
        s16 = self.stage4(s8)
        up = F.interpolate(self.lateral(s16), size=s8.shape[-2:], mode="nearest")
        feat = self.neck(s8 + up)
        return self.heat(feat), self.box(feat)


class UltralyticsHead(nn.Module):
    """The network with CenterNet's decoding, in the Ultralytics export layout.

    Output ``(B, 4 + nc, N)`` with ``N = H/8 * W/8``: ``cx, cy, w, h`` (input pixels),
    then per-class scores, zero except at 3x3 heatmap peaks.
    """

    def __init__(self, net: CenterNetTiny):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        heat_logits, box = self.net(x)
        heat = torch.sigmoid(heat_logits)
        peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).to(heat.dtype)
        b, _, h, w = heat.shape
        gy = torch.arange(h, dtype=heat.dtype).view(1, h, 1)
        gx = torch.arange(w, dtype=heat.dtype).view(1, 1, w)
        cx = (gx + torch.sigmoid(box[:, 0])) * STRIDE
        cy = (gy + torch.sigmoid(box[:, 1])) * STRIDE
        bw = torch.exp(box[:, 2].clamp(max=6.0)) * STRIDE
        bh = torch.exp(box[:, 3].clamp(max=6.0)) * STRIDE
        xywh = torch.stack([cx, cy, bw, bh], dim=1)
        return torch.cat([xywh, peaks], dim=1).flatten(2)


def centernet_loss(
    heat_logits: torch.Tensor, box: torch.Tensor, heat_target: torch.Tensor,
    box_target: torch.Tensor, box_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """CenterNet's penalty-reduced focal loss and an L1 box loss, each per object.

    Parameters
    ----------
    heat_logits, heat_target : (B, nc, h, w)
        Logits; Gaussian targets with exactly 1 at object centres.
    box, box_target : (B, 4, h, w)
        Predicted and target (offset x, y in [0, 1], log w, log h in stride units).
    box_mask : (B, h, w) bool
        Cells that hold an object centre.

    Returns
    -------
    heat_loss, box_loss : scalar tensors
    """
    p = torch.sigmoid(heat_logits).clamp(1e-4, 1 - 1e-4)
    pos = heat_target.eq(1.0)
    n_pos = pos.sum().clamp(min=1)
    pos_loss = -(torch.log(p) * (1 - p) ** 2)[pos].sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - heat_target) ** 4)[~pos].sum()
    heat_loss = (pos_loss + neg_loss) / n_pos
    pred = torch.cat([torch.sigmoid(box[:, :2]), box[:, 2:]], dim=1).permute(0, 2, 3, 1)
    target = box_target.permute(0, 2, 3, 1)
    box_loss = F.l1_loss(pred[box_mask], target[box_mask], reduction="sum") / (
        box_mask.sum().clamp(min=1) * 4
    )
    return heat_loss, box_loss


def _conv_layers(net: CenterNetTiny) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every convolution in forward order, with the batch norm after it (None for the heads'
    last layers)."""
    pairs = []
    for module in net.modules():  # registration order is forward order in CenterNetTiny
        if isinstance(module, ConvBN):
            pairs.append((module[0], module[1]))
        elif isinstance(module, nn.Conv2d) and not any(module is c for c, _ in pairs):
            pairs.append((module, None))
    return pairs


def load_onnx_weights(net: CenterNetTiny, model: str | Path) -> None:
    """Start ``net`` from an exported ``CenterNetTiny`` ONNX model (``export_onnx``'s graph).

    The exporter folds each batch norm into its convolution, so the convolutions take the
    folded weights and the batch norms become the identity plus the folded bias (mean 0,
    variance 1 - eps): with the batch norms frozen (``freeze_batchnorm``) the network
    computes what the model does. Raises ``ValueError`` when the graph's convolutions do
    not match the network's layer for layer.
    """
    graph = onnx.load(str(model)).graph
    inits = {t.name: onnx.numpy_helper.to_array(t) for t in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    layers = _conv_layers(net)
    if len(convs) != len(layers):
        raise ValueError(f"{model}: {len(convs)} convolutions, CenterNetTiny has {len(layers)}")
    with torch.no_grad():
        for node, (conv, bn) in zip(convs, layers, strict=True):
            weight = inits.get(node.input[1])
            bias = inits.get(node.input[2]) if len(node.input) > 2 else None
            if weight is None or tuple(weight.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{model}: convolution {node.name} does not match "
                                 f"{tuple(conv.weight.shape)}")
            bias = np.zeros(weight.shape[0], np.float32) if bias is None else bias
            conv.weight.copy_(torch.from_numpy(np.array(weight)))
            if bn is None:
                conv.bias.copy_(torch.from_numpy(np.array(bias)))
            else:
                bn.weight.fill_(1.0)
                bn.bias.copy_(torch.from_numpy(np.array(bias)))
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)


def freeze_batchnorm(net: nn.Module) -> None:
    """Batch norms in eval mode (their statistics fixed) while the rest trains."""
    for module in net.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.eval()
