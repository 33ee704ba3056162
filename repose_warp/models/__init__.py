"""Learned parts of RePOSE (torch only; they know nothing of Warp)."""

from .damping import LearnedDamping
from .repose import RePOSE, RePOSEOutput
from .texture import TextureNet
from .unet import ResNet18Encoder, UNet

__all__ = ["ResNet18Encoder", "UNet", "TextureNet", "LearnedDamping", "RePOSE", "RePOSEOutput"]
