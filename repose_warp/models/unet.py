"""ResNet-18 encoder and U-Net decoder that turn an image into the d-channel feature map F_inp."""

from __future__ import annotations

import torch
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18Encoder(nn.Module):
    """ResNet-18 with dilated last stages (output stride 8, as PVNet's backbone), randomly initialised.

    ``forward(x)`` with x (B, 3, H, W) returns the skip features
    ``[s2 (B,64,H/2,W/2), s4 (B,64,H/4,W/4), s8 (B,512,H/8,W/8)]``.
    """

    def __init__(self, width: int = 64):
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 1, 2), BasicBlock(4 * w, 4 * w, 1, 2))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 1, 4), BasicBlock(8 * w, 8 * w, 1, 4))
        self.channels = (w, w, 8 * w)

    def forward(self, x):
        s2 = self.stem(x)
        s4 = self.layer1(self.pool(s2))
        s8 = self.layer4(self.layer3(self.layer2(s4)))
        return [s2, s4, s8]


def conv_bn_lrelu(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, True))


class UNet(nn.Module):
    """Encoder + decoder with skip connections up to full resolution (the published decoder's shape).

    ``forward(images)``: images (B, 3, H, W) float in [0, 1], H and W multiples of 8 -> features
    (B, H, W, d) channels-last float32 (the layout :func:`repose_warp.refine` takes).
    """

    def __init__(self, out_channels: int = 3, width: int = 64, decoder_width: int = 64):
        super().__init__()
        self.encoder = ResNet18Encoder(width)
        c2, c4, c8 = self.encoder.channels
        dw = decoder_width
        self.up8 = conv_bn_lrelu(c8, 2 * dw)
        self.up4 = conv_bn_lrelu(2 * dw + c4, dw)
        self.up2 = conv_bn_lrelu(dw + c2, dw // 2)
        self.up1 = conv_bn_lrelu(dw // 2 + 3, dw // 2)
        self.head = nn.Conv2d(dw // 2, out_channels, 1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % 8 or images.shape[3] % 8:
            raise ValueError(f"images: expected (B, 3, H, W) with H, W multiples of 8, got {tuple(images.shape)}")
        x = (images - self.mean) / self.std
        s2, s4, s8 = self.encoder(x)
        up = nn.functional.interpolate
        y = self.up8(s8)
        y = self.up4(torch.cat([up(y, size=s4.shape[-2:], mode="bilinear", align_corners=False), s4], 1))
        y = self.up2(torch.cat([up(y, size=s2.shape[-2:], mode="bilinear", align_corners=False), s2], 1))
        y = self.up1(torch.cat([up(y, size=images.shape[-2:], mode="bilinear", align_corners=False), images], 1))
        return self.head(y).permute(0, 2, 3, 1).contiguous()
