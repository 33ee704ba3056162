"""Learned parts of RePOSE in torch: the U-Net, the deep textures and the damping; :class:`RePOSE` joins them
to the Warp refinement (:class:`repose_warp.Refiner`), whose autograd op carries gradients back into them."""

from .damping import LearnedDamping
from .repose import RePOSE, RePOSEOutput
from .texture import TextureNet
from .unet import InferenceUNet, ResNet18Encoder, UNet

__all__ = ["ResNet18Encoder", "UNet", "InferenceUNet", "TextureNet", "LearnedDamping", "RePOSE", "RePOSEOutput"]
