"""ResNet-18 encoder and U-Net decoder: an image -> the d-channel feature map F_inp and the object's mask logits."""

from __future__ import annotations

import os

import torch
from torch import nn

__all__ = ["BasicBlock", "InferenceUNet", "ResNet18Encoder", "UNet", "load_encoder_weights"]


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock (same module names), with dilation (torchvision's raises for dilation > 1)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet18Encoder(nn.Module):
    """ResNet-18 with dilated last stages (output stride 8, as PVNet's backbone).

    The modules and parameter names and shapes are torchvision's ``resnet18`` (``conv1``, ``bn1``,
    ``layer1``..``layer4``, blocks with ``conv1/bn1/conv2/bn2/downsample``; its ``fc`` is not used): any state
    dict of a torchvision ResNet-18 (ImageNet, or a pose estimator's backbone) loads into it with
    :func:`load_encoder_weights`. Strides 2 of layer3 and layer4 are replaced by dilations 2 and 4 (no weight
    changes shape). Randomly initialised (``width=64``: ResNet-18 itself; other widths: a slimmer copy).

    ``forward(x)`` with x (B, 3, H, W) normalised returns the skip features
    ``[s2 (B,w,H/2,W/2), s4 (B,w,H/4,W/4), s8 (B,8w,H/8,W/8)]``.
    """

    def __init__(self, width: int = 64):
        super().__init__()
        w = width
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 1, 2), BasicBlock(4 * w, 4 * w, 1, 2))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 1, 4), BasicBlock(8 * w, 8 * w, 1, 4))
        self.channels = (w, w, 8 * w)

    def forward(self, x):
        s2 = self.relu(self.bn1(self.conv1(x)))
        s4 = self.layer1(self.maxpool(s2))
        s8 = self.layer4(self.layer3(self.layer2(s4)))
        return [s2, s4, s8]


_PREFIXES = ("module.", "backbone.", "encoder.", "resnet.", "unet.encoder.")


def load_encoder_weights(encoder: ResNet18Encoder, source) -> list:
    """Load a torchvision-format ResNet-18 state dict into ``encoder``; returns the keys it ignored.

    ``source``: a path (``torch.load(..., weights_only=True)``: a pickle that would run code is refused) or a
    dict; a checkpoint with the state dict under ``state_dict`` or ``model`` is unwrapped, and the prefixes
    ``module.``, ``backbone.``, ``encoder.``, ``resnet.`` are stripped. ``fc.*`` (the classifier) and other keys
    the encoder does not have are ignored and returned; a missing encoder key or a shape that differs raises
    ValueError naming them (nothing is loaded then)."""
    if isinstance(source, (str, os.PathLike)):
        try:
            state = torch.load(source, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise ValueError(f"encoder weights: {source}: no such file") from None
        except Exception as exc:  # weights_only refusal, truncated or foreign file
            raise ValueError(f"encoder weights: {source}: not a plain torch state dict ({exc.__class__.__name__}: "
                             f"{str(exc).splitlines()[0][:200]})") from None
    else:
        state = source
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError("encoder weights: expected a state dict of tensors")
    own = encoder.state_dict()
    # the one prefix (if any) under which the encoder's keys are found is stripped from every key that has it
    prefix = next((p for p in _PREFIXES if any(k.startswith(p) and k[len(p):] in own for k in state)), "")
    renamed = {k[len(prefix):] if prefix and k.startswith(prefix) else k: v for k, v in state.items()}
    missing = [k for k in own if k not in renamed]
    wrong = [f"{k} {tuple(renamed[k].shape)} (expected {tuple(own[k].shape)})" for k in own
             if k in renamed and renamed[k].shape != own[k].shape]
    if missing or wrong:
        raise ValueError("encoder weights: not a ResNet-18 of this width: "
                         + (f"missing {missing[:5]}{'...' if len(missing) > 5 else ''} " if missing else "")
                         + (f"shape mismatch {wrong[:3]}" if wrong else ""))
    encoder.load_state_dict({k: renamed[k] for k in own})
    return sorted(k for k in renamed if k not in own)


def upsample(y: torch.Tensor, size) -> torch.Tensor:
    """Bilinear upsampling of ``y`` (B, C, h, w) to ``size`` (H, W).

    Without gradients it runs in ``y``'s own dtype: autocast would run it in float32 (and so the concatenation
    after it and a cast back before the next convolution), although the convolution reads its input in the
    autocast dtype either way; the interpolation itself accumulates in float32 for bf16 / fp16 inputs, so the
    values are the float32 ones rounded once. Where ``y`` needs a gradient it stays in autocast's float32: the
    backward of a bf16 interpolation adds its contributions with bf16 atomics, which loses precision (measured on
    an H100: the train-mode graph's and the eager U-Net's encoder gradients then differ by ~3% of their size)."""
    if y.requires_grad and torch.is_grad_enabled():
        return nn.functional.interpolate(y, size=size, mode="bilinear", align_corners=False)
    with torch.autocast(y.device.type, enabled=False):
        return nn.functional.interpolate(y, size=size, mode="bilinear", align_corners=False)


def conv_bn_lrelu(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, True))


class UNet(nn.Module):
    """Encoder + decoder with skip connections up to full resolution (the published decoder's shape), with two
    heads on the last level: the d feature channels F_inp and one channel of mask logits (the object's
    visible pixels).

    ``forward(images)``: images (B, 3, H, W) float in [0, 1], H and W multiples of 8 -> ``(features, mask_logits)``:
    features (B, H, W, d) channels-last float32 (the layout :func:`repose_warp.refine` takes) and mask_logits
    (B, H, W) float32 (``> 0``: the object). Under ``torch.autocast`` the convolutions run in the autocast
    dtype and both outputs come back as float32.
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
        self.mask_head = nn.Conv2d(dw // 2, 1, 1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % 8 or images.shape[3] % 8:
            raise ValueError(f"images: expected (B, 3, H, W) with H, W multiples of 8, got {tuple(images.shape)}")
        x = (images - self.mean) / self.std
        s2, s4, s8 = self.encoder(x)
        y = self.up8(s8)
        y = self.up4(torch.cat([upsample(y, s4.shape[-2:]), s4], 1))
        y = self.up2(torch.cat([upsample(y, s2.shape[-2:]), s2], 1))
        y = self.up1(torch.cat([upsample(y, images.shape[-2:]), images.to(y.dtype)], 1))
        features = self.head(y).float().permute(0, 2, 3, 1).contiguous()
        mask_logits = self.mask_head(y).float()[:, 0].contiguous()
        return features, mask_logits


def _fold_batch_norm(conv: nn.Conv2d, bn: nn.BatchNorm2d, in_channels: int | None = None) -> nn.Conv2d:
    """A convolution computing ``bn(conv(x))`` with the batch norm's running statistics (eval mode), optionally
    with zero input channels appended up to ``in_channels`` (the same output for inputs padded with zeros)."""
    scale = bn.weight.detach() * torch.rsqrt(bn.running_var.detach() + bn.eps)
    weight = conv.weight.detach() * scale[:, None, None, None]
    bias = bn.bias.detach() - bn.running_mean.detach() * scale
    if conv.bias is not None:
        bias = bias + conv.bias.detach() * scale
    cin = conv.in_channels if in_channels is None else in_channels
    folded = nn.Conv2d(cin, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
                       bias=True).to(device=weight.device, dtype=weight.dtype)
    with torch.no_grad():
        folded.weight.zero_()
        folded.weight[:, : conv.in_channels] = weight
        folded.bias.copy_(bias)
    return folded.requires_grad_(False)


class _FoldedBlock(nn.Module):
    """A :class:`BasicBlock` with its batch norms folded into its convolutions."""

    def __init__(self, block: BasicBlock):
        super().__init__()
        self.conv1 = _fold_batch_norm(block.conv1, block.bn1)
        self.conv2 = _fold_batch_norm(block.conv2, block.bn2)
        self.downsample = (None if block.downsample is None
                           else _fold_batch_norm(block.downsample[0], block.downsample[1]))

    def forward(self, x):
        y = self.conv2(torch.relu(self.conv1(x)))
        return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class InferenceUNet(nn.Module):
    """A frozen copy of a :class:`UNet` for eval-mode inference, with the same outputs to float rounding and
    fewer, cheaper kernels: every batch norm folded into the convolution before it (with its running
    statistics), the two heads as one 1x1 convolution (4 output channels instead of 3 and 1), and the last
    level's input padded with zero channels to a multiple of 8 (with zero weights), which spares cuDNN its own
    padding pass on the full-resolution tensor.

    It copies the weights when made: a later change of the U-Net's weights or statistics needs a new copy
    (:class:`~repose_warp.models.RePOSE` makes one when the weights' version counters change).
    ``weights_dtype`` (e.g. ``torch.bfloat16``, for calls under autocast to that dtype): the convolutions'
    weights and biases are stored in it, so that autocast does not cast them again on every call (the same
    values: autocast would round them the same way); the input's normalisation stays float32.
    ``forward(images)``: as :meth:`UNet.forward`."""

    def __init__(self, unet: UNet, weights_dtype: torch.dtype | None = None):
        super().__init__()
        enc = unet.encoder
        self.conv1 = _fold_batch_norm(enc.conv1, enc.bn1)
        self.maxpool = enc.maxpool
        self.layers = nn.ModuleList(nn.Sequential(*(_FoldedBlock(b) for b in layer))
                                    for layer in (enc.layer1, enc.layer2, enc.layer3, enc.layer4))

        def folded(seq, in_channels=None):
            return nn.Sequential(_fold_batch_norm(seq[0], seq[1], in_channels), seq[2])

        self.up8, self.up4, self.up2 = folded(unet.up8), folded(unet.up4), folded(unet.up2)
        cin = unet.up1[0].in_channels
        self.pad_channels = -cin % 8
        self.up1 = folded(unet.up1, cin + self.pad_channels)
        self.out_channels = unet.head.out_channels
        heads = nn.Conv2d(unet.head.in_channels, self.out_channels + 1, 1).to(unet.head.weight.device)
        with torch.no_grad():
            heads.weight.copy_(torch.cat([unet.head.weight, unet.mask_head.weight]))
            heads.bias.copy_(torch.cat([unet.head.bias, unet.mask_head.bias]))
        self.heads = heads.requires_grad_(False)
        self.register_buffer("mean", unet.mean.clone())
        self.register_buffer("std", unet.std.clone())
        if weights_dtype is not None:
            for m in self.modules():
                if isinstance(m, nn.Conv2d):
                    m.to(weights_dtype)
        self.eval()

    def forward(self, images: torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % 8 or images.shape[3] % 8:
            raise ValueError(f"images: expected (B, 3, H, W) with H, W multiples of 8, got {tuple(images.shape)}")
        x = (images - self.mean) / self.std
        s2 = torch.relu(self.conv1(x))
        s4 = self.layers[0](self.maxpool(s2))
        s8 = self.layers[3](self.layers[2](self.layers[1](s4)))
        y = self.up8(s8)
        y = self.up4(torch.cat([upsample(y, s4.shape[-2:]), s4], 1))
        y = self.up2(torch.cat([upsample(y, s2.shape[-2:]), s2], 1))
        last = [upsample(y, images.shape[-2:]), images.to(y.dtype)]
        if self.pad_channels:
            last.append(y.new_zeros(y.shape[0], self.pad_channels, *images.shape[-2:]))
        y = self.up1(torch.cat(last, 1))
        both = self.heads(y).float()
        features = both[:, : self.out_channels].permute(0, 2, 3, 1).contiguous()
        mask_logits = both[:, self.out_channels].contiguous()
        return features, mask_logits
