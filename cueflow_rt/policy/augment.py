"""Training-time image augmentation of the base: random shift, mild colour jitter, channel
swaps and hue rotation.

Random shift (DrQ, Kostrikov et al. 2020; RAD, Laskin et al. 2020): each image is padded by
``shift_px`` with its edge pixels and cut back to its size at a random offset, so the content
moves by up to ``shift_px`` in x and y. For a policy whose grasp must land within 3 cm this
teaches that a few pixels of camera shake or mount error do not change the action. Colour
jitter scales brightness and contrast and each channel's gain by a small random factor
(lighting and white balance of another camera). Both act per sample and per camera, only in
training (the loss applies them to the batch; serving never sees them), drawn from the training
loop's generator so a resumed run draws the same.

Channel swap permutes the RGB channels of a sample (both cameras alike, so the scene stays one
scene), with a given probability: a red bag turns green or blue, a light-blue one tan. It
teaches that where to close the gripper does not depend on a bag's hue, for bags of colours no
corpus holds. It breaks the link between the colour words of a prompt and the pixels for those
samples, so it is for a base that a cue steers, not one that must pick a bag by its colour.

Hue rotation turns a sample's colours (both cameras alike) about the grey axis of RGB space by
an angle drawn uniformly from the whole circle, with a given probability. Channel swaps reach
six hues of each colour; the rotation reaches every hue at the colour's own saturation and
brightness, so a pale pink bag also passes for a pale blue or a pale green one. Grey, black and
white pixels do not move. Its caveat is the channel swap's: the colour words of those samples
no longer match their pixels.

The cue heatmap lives on the third-person image's patch grid: :func:`random_shift` moves it with
camera 0 when one is passed (bilinear, by the shift in patches, zero outside), so a consumer
that trains on the cue keeps cue and image aligned. The base itself never reads the cue.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812

from cueflow_rt.policy.errors import AugmentConfigError


@dataclass(frozen=True)
class ImageAugmentConfig:
    shift_px: int = 0  # 0: no random shift; DrQ uses 4 at 84 px
    colour_jitter: float = 0.0  # 0: none; 0.1 scales brightness and contrast by up to +-10 %
    channel_swap: float = 0.0  # the probability that a sample's RGB channels are permuted
    hue_rotation: float = 0.0  # the probability that a sample's hues are turned at random

    def __post_init__(self) -> None:
        if not isinstance(self.shift_px, int) or self.shift_px < 0:
            raise AugmentConfigError(f"shift_px {self.shift_px!r}: a whole number >= 0")
        if not 0.0 <= self.colour_jitter < 1.0:
            raise AugmentConfigError(f"colour_jitter {self.colour_jitter}: in [0, 1)")
        for name in ("channel_swap", "hue_rotation"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise AugmentConfigError(f"{name} {value}: in [0, 1]")

    @property
    def active(self) -> bool:
        return (
            self.shift_px > 0
            or self.colour_jitter > 0
            or self.channel_swap > 0
            or self.hue_rotation > 0
        )


def augment_images(
    images: torch.Tensor,
    config: ImageAugmentConfig,
    generator: torch.Generator,
    cue: torch.Tensor | None = None,
    cue_patch: int = 1,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(B, cameras, 3, S, S) uint8 images augmented as ``config`` says, and the cue moved with
    camera 0 (``cue_patch``: image pixels per cue cell)."""
    if config.shift_px > 0:
        images, cue = random_shift(images, config.shift_px, generator, cue, cue_patch)
    if config.colour_jitter > 0:
        images = colour_jitter(images, config.colour_jitter, generator)
    if config.channel_swap > 0:
        images = channel_swap(images, config.channel_swap, generator)
    if config.hue_rotation > 0:
        images = hue_rotation(images, config.hue_rotation, generator)
    return images, cue


def random_shift(
    images: torch.Tensor,
    pad: int,
    generator: torch.Generator,
    cue: torch.Tensor | None = None,
    cue_patch: int = 1,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Pad each image by ``pad`` (edge pixels repeated) and cut it back at a random offset."""
    b, cams, ch, h, w = images.shape
    if pad * 2 >= min(h, w):
        raise AugmentConfigError(f"a {pad} px shift of a {w}x{h} image leaves nothing of it")
    offsets = torch.randint(
        0, 2 * pad + 1, (b, cams, 2), generator=generator, device=generator.device
    ).to(images.device)
    flat = images.reshape(b * cams, ch, h, w).to(torch.float32)
    padded = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    out = torch.empty_like(flat)
    for i, (ox, oy) in enumerate(offsets.reshape(-1, 2).tolist()):
        out[i] = padded[i, :, oy : oy + h, ox : ox + w]
    shifted = out.round().to(torch.uint8).reshape(b, cams, ch, h, w)
    if cue is None:
        return shifted, None
    # Content moves by pad - offset pixels; the cue by that many pixels over its cell size.
    move = (pad - offsets[:, 0]).to(torch.float32) / float(cue_patch)
    return shifted, shift_grid(cue, move)


def shift_grid(grid: torch.Tensor, move: torch.Tensor) -> torch.Tensor:
    """(B, rows, cols) maps moved by ``move`` (B, 2) cells (x, y), bilinear, zero outside."""
    rows, cols = grid.shape[1:]
    ys = torch.arange(rows, dtype=torch.float32, device=grid.device)
    xs = torch.arange(cols, dtype=torch.float32, device=grid.device)
    move = move.to(grid.device)
    src_y = (ys[None, :, None] - move[:, 1, None, None]).expand(-1, rows, cols)
    src_x = (xs[None, None, :] - move[:, 0, None, None]).expand(-1, rows, cols)
    # grid_sample's normalized coordinates for align_corners=True: cell centres at -1 .. 1.
    norm_x = src_x * (2.0 / max(cols - 1, 1)) - 1.0
    norm_y = src_y * (2.0 / max(rows - 1, 1)) - 1.0
    where = torch.stack([norm_x, norm_y], dim=-1)
    moved = F.grid_sample(
        grid[:, None].to(torch.float32), where, mode="bilinear", align_corners=True
    )
    return moved[:, 0].to(grid.dtype)


def colour_jitter(
    images: torch.Tensor, strength: float, generator: torch.Generator
) -> torch.Tensor:
    """Brightness and contrast by up to ``strength`` and each channel's gain by up to half of
    it, per sample and camera; the result clipped to uint8."""
    b, cams, ch = images.shape[:3]

    def factor(shape: tuple[int, ...], size: float) -> torch.Tensor:
        u = torch.rand(shape, generator=generator, device=generator.device).to(images.device)
        return 1.0 + size * (2.0 * u - 1.0)

    x = images.to(torch.float32)
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    contrast = factor((b, cams, 1, 1, 1), strength)
    brightness = factor((b, cams, 1, 1, 1), strength)
    gain = factor((b, cams, ch, 1, 1), strength / 2)
    x = ((x - mean) * contrast + mean) * brightness * gain
    return x.clamp(0, 255).round().to(torch.uint8)


# The five orders of (R, G, B) other than the identity.
_SWAPS = torch.tensor([[0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])


def channel_swap(images: torch.Tensor, prob: float, generator: torch.Generator) -> torch.Tensor:
    """(B, cameras, 3, S, S): each sample's channels, in every camera, put in one of the five
    other orders with probability ``prob``."""
    b = images.shape[0]
    draw = torch.rand(b, generator=generator, device=generator.device).to(images.device)
    which = torch.randint(0, len(_SWAPS), (b,), generator=generator, device=generator.device)
    order = _SWAPS.to(images.device)[which.to(images.device)]  # (B, 3)
    identity = torch.arange(3, device=images.device).expand(b, 3)
    order = torch.where((draw < prob)[:, None], order, identity)
    index = order[:, None, :, None, None].expand_as(images)
    return torch.gather(images, 2, index)


def hue_rotation_matrices(angles: torch.Tensor) -> torch.Tensor:
    """(B,) angles in radians -> (B, 3, 3) rotations of RGB about the grey axis (1, 1, 1)."""
    u = torch.full((3,), 3.0**-0.5, dtype=torch.float32, device=angles.device)
    cross = torch.tensor(
        [[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]], device=angles.device
    )
    cos, sin = torch.cos(angles)[:, None, None], torch.sin(angles)[:, None, None]
    eye = torch.eye(3, device=angles.device)
    return cos * eye + (1.0 - cos) * torch.outer(u, u) + sin * cross


def hue_rotation(images: torch.Tensor, prob: float, generator: torch.Generator) -> torch.Tensor:
    """(B, cameras, 3, S, S) uint8: each sample's colours, in every camera, turned about the
    grey axis by a uniform random angle with probability ``prob``; clipped to uint8."""
    b = images.shape[0]
    draw = torch.rand(b, generator=generator, device=generator.device).to(images.device)
    angles = torch.rand(b, generator=generator, device=generator.device).to(images.device)
    angles = torch.where(draw < prob, angles * (2.0 * torch.pi), torch.zeros_like(angles))
    rotation = hue_rotation_matrices(angles)  # (B, 3, 3)
    x = images.to(torch.float32)
    turned = torch.einsum("bij,bcjhw->bcihw", rotation, x)
    return turned.clamp(0, 255).round().to(torch.uint8)
