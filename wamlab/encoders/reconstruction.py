"""Reconstruction encoder: a convolutional (optionally KL-regularised) autoencoder.

**Stands in for** FLOMO's frozen video VAE (§3.3; the Wan 2.2 VAE, latent channels
``c = 16``, spatial stride 16): video frames and scene flow rendered as RGB
(``wamlab.sim.sceneflow.flow_to_rgb``, ``FrameCorpus.flow_rgb``) are encoded by the *same*
encoder into one latent space, the backbone predicts those latents, and the decoder maps
predicted latents back to images for visualisation (``rgb_to_flow`` then recovers metric
flow from a decoded flow image). Here the autoencoder is trained on the simulator's
frame corpus (``wamlab.encoders.frames``) -- its RGB frames *and* its RGB-rendered scene
flow frames (``include_flow``), because unlike Wan's internet-scale VAE a small model
trained on sim frames alone would not reconstruct flow images well.

Model: ``encoder`` = a 2x2 pixel-unshuffle (space-to-depth, 3 -> 12 channels at half
resolution) and a 3x3 conv to ``base_channels * channel_mult[0]`` channels, then
``num_res_blocks`` residual blocks (GroupNorm, SiLU, 3x3 convs) per level, each further
level starting with a stride-2 3x3 conv to ``base_channels * channel_mult[i]``; a 3x3
conv to the latent. ``decoder`` mirrors it (nearest-neighbour 2x upsampling + 3x3 conv
between levels, a 3x3 conv to 12 channels and a 2x2 pixel-shuffle out). So
``len(channel_mult)`` levels give stride ``2**len(channel_mult)``; no convolution runs
at full resolution, which keeps the 64-px model cheap on a CPU.

**KL regularisation** (``variational=True``, the default, as in a VAE / the Wan and
Stable-Diffusion "KL-f8" autoencoders): the encoder outputs a mean ``mu`` and a log
variance ``logvar`` per latent element; training decodes ``z = mu + exp(logvar / 2) * eps``
and adds ``kl_weight * KL(N(mu, sigma^2) || N(0, 1))`` (mean over latent elements) to the
reconstruction loss. The weight is small (1e-4), as in those autoencoders, so the
latent is a smooth, bounded space rather than a generative prior. ``encode`` returns the
*mean* (deterministic). With ``variational=False`` it is a plain autoencoder.

Latent normalisation: after training the per-channel mean and standard deviation of the
latents over the corpus are stored (buffers ``latent_shift`` / ``latent_scale``);
``encode`` returns ``(mu - shift) / scale`` (about zero mean, unit variance per channel,
what a flow-matching backbone wants as its target) and ``decode`` undoes it.

**Training** runs through the one training loop, :func:`wamlab.train.train`, which drives
:class:`AutoencoderObjective` (see :mod:`wamlab.encoders.objective`): AdamW (weight
decay ``weight_decay``, none on biases and norms), linear warm-up over ``warmup_steps``,
then cosine from ``lr`` to ``min_lr`` at step ``steps``, gradient clipping at
``grad_clip``; each batch takes its flow share from the flow images and the rest from
the frames, each in shuffled epochs.

**Shapes**: ``encode(images [..., 3, H, W]) -> z [..., C, h, w]`` (uint8 or float in [0,
1], resized to ``image_size``); ``decode(z) -> images [..., 3, S, S]`` float in [0, 1];
``forward(images) = decode(encode(images))``. cpu preset: 64x64 -> ``z [16, 8, 8]``
(stride 8, 16 channels, 16x compression); paper preset: 256x256 -> ``z [16, 16, 16]``
(stride 16 and c = 16 as FLOMO's 256-px setting). Video is encoded frame by frame: the
Wan VAE's 4x temporal compression (and its causal 3-D convolutions) are not modelled.

**Plugging in the real VAE**: ``wamlab.encoders.registry.register_weights_loader(
"reconstruction", loader)`` with ``loader(path, device) -> module`` providing ``encode``
/ ``decode`` with the shapes above (e.g. wrapping diffusers' ``AutoencoderKLWan`` loaded
from your local Wan 2.2 VAE folder), then ``get_encoder("reconstruction", weights=path)``
or ``$WAMLAB_RECONSTRUCTION_WEIGHTS``. Nothing is ever downloaded.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from wamlab.encoders.frames import FrameCorpus, to_float_images
from wamlab.encoders.objective import EncoderObjective, FrameDataset, config_to_dict
from wamlab.sampling import MixtureSampler

__all__ = [
    "PRESETS",
    "VERSION",
    "AutoencoderObjective",
    "ConvAutoencoder",
    "ReconstructionConfig",
    "kl_divergence",
]

VERSION = "1"
"""Part of the registry's cache key: bump when the model or training code changes."""


@dataclass(frozen=True)
class ReconstructionConfig:
    """Autoencoder and training hyper-parameters (defaults: the paper-sized 256-px model)."""

    image_size: int = 256
    base_channels: int = 128
    channel_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    latent_channels: int = 16
    variational: bool = True
    kl_weight: float = 1e-4
    l1_weight: float = 1.0  # loss = l1_weight * L1 + MSE (+ kl) on images in [-1, 1]
    include_flow: bool = True  # also train on the corpus's RGB-rendered scene flow
    flow_fraction: float = 0.25  # share of flow images per batch when the corpus has them
    steps: int = 200_000
    batch_size: int = 32
    lr: float = 2e-4
    min_lr: float = 1e-5
    warmup_steps: int = 500
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self):
        stride = 2 ** len(self.channel_mult)
        if self.image_size % stride:
            raise ValueError(
                f"ReconstructionConfig: image_size {self.image_size} must be a multiple of {stride}"
            )
        if not 0.0 <= self.flow_fraction < 1.0:
            raise ValueError("ReconstructionConfig: flow_fraction must be in [0, 1)")

    def to_dict(self) -> dict:
        """JSON-able fields (tuples as lists), as training checkpoints record them."""
        return config_to_dict(self)


PRESETS: dict[str, ReconstructionConfig] = {
    "paper": ReconstructionConfig(),
    # 64 px -> 8x8x16; ~0.5M parameters, ~5 min on 2 busy cores
    "cpu": ReconstructionConfig(
        image_size=64, base_channels=32, channel_mult=(1, 2, 2), num_res_blocks=1, steps=800,
        batch_size=16, lr=1e-3, min_lr=5e-5, warmup_steps=20,
    ),
    "test": ReconstructionConfig(
        image_size=32, base_channels=16, channel_mult=(1, 2), num_res_blocks=1, latent_channels=4,
        steps=3, batch_size=4, lr=2e-3, warmup_steps=0,
    ),
}  # fmt: skip


def _gn(ch: int) -> nn.GroupNorm:
    for g in (32, 16, 8, 4, 2, 1):
        if ch % g == 0 and ch // g >= 2 or g == 1:
            return nn.GroupNorm(g, ch, eps=1e-6)
    raise AssertionError  # pragma: no cover


class _ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(
            _gn(cin), nn.SiLU(), nn.Conv2d(cin, cout, 3, padding=1),
            _gn(cout), nn.SiLU(), nn.Conv2d(cout, cout, 3, padding=1),
        )  # fmt: skip
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.skip(x) + self.body(x)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """Mean over elements of ``KL(N(mu, exp(logvar)) || N(0, 1)) = 0.5 (mu^2 + e^lv - 1 - lv)``."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean()


class ConvAutoencoder(nn.Module):
    """Images -> latent grid -> images (see the module docstring for shapes)."""

    def __init__(self, config: ReconstructionConfig):
        super().__init__()
        self.config = c = config
        self.image_size = c.image_size
        self.latent_channels = c.latent_channels
        self.stride = 2 ** len(c.channel_mult)
        self.latent_size = c.image_size // self.stride
        self.variational = c.variational
        chans = [c.base_channels * m for m in c.channel_mult]
        # encoder: 2x2 pixel-unshuffle stem (no convolution at full resolution), residual
        # blocks, then per further level a stride-2 conv + residual blocks
        enc: list[nn.Module] = [nn.PixelUnshuffle(2), nn.Conv2d(12, chans[0], 3, padding=1)]
        ch = chans[0]
        enc += [_ResBlock(ch, ch) for _ in range(c.num_res_blocks)]
        for out in chans[1:]:
            enc.append(nn.Conv2d(ch, out, 3, stride=2, padding=1))
            ch = out
            enc += [_ResBlock(ch, ch) for _ in range(c.num_res_blocks)]
        enc += [_gn(ch), nn.SiLU()]
        enc.append(
            nn.Conv2d(
                ch, 2 * c.latent_channels if c.variational else c.latent_channels, 3, padding=1
            )
        )
        self.encoder = nn.Sequential(*enc)
        # decoder: the mirror image (nearest 2x upsampling + conv per level, pixel-shuffle out)
        rev = chans[::-1]
        dec: list[nn.Module] = [nn.Conv2d(c.latent_channels, rev[0], 3, padding=1)]
        for i, cur in enumerate(rev):
            dec += [_ResBlock(cur, cur) for _ in range(c.num_res_blocks)]
            if i + 1 < len(rev):
                dec += [
                    nn.Upsample(scale_factor=2, mode="nearest"),
                    nn.Conv2d(cur, rev[i + 1], 3, padding=1),
                ]
        dec += [_gn(chans[0]), nn.SiLU(), nn.Conv2d(chans[0], 12, 3, padding=1), nn.PixelShuffle(2)]
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("latent_shift", torch.zeros(1, c.latent_channels, 1, 1))
        self.register_buffer("latent_scale", torch.ones(1, c.latent_channels, 1, 1))

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.latent_channels, self.latent_size, self.latent_size)

    def moments(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """Float images in [0, 1] ``[B, 3, S, S]`` -> raw ``(mu, logvar)`` (logvar None if not
        variational), before latent normalisation."""
        h = self.encoder(x * 2.0 - 1.0)
        if not self.variational:
            return h, None
        mu, logvar = h.chunk(2, dim=1)
        return mu, logvar.clamp(-30.0, 20.0)

    def decode_raw(self, z: Tensor) -> Tensor:
        """Raw latent ``[B, C, h, w]`` -> decoder output in [-1, 1] units (unclamped)."""
        return self.decoder(z)

    def encode(self, images: Tensor) -> Tensor:
        x, lead = to_float_images(images, self.image_size)
        mu, _ = self.moments(x)
        z = (mu - self.latent_shift) / self.latent_scale
        return z.reshape(*lead, *z.shape[1:])

    def decode(self, z: Tensor) -> Tensor:
        if z.shape[-3:] != self.latent_shape:
            raise ValueError(f"latents must be [..., {self.latent_shape}], got {tuple(z.shape)}")
        lead = z.shape[:-3]
        z = z.reshape(-1, *self.latent_shape) * self.latent_scale + self.latent_shift
        y = ((self.decode_raw(z) + 1.0) / 2.0).clamp(0.0, 1.0)
        return y.reshape(*lead, *y.shape[1:])

    def forward(self, images: Tensor) -> Tensor:
        return self.decode(self.encode(images))


class AutoencoderObjective(EncoderObjective):
    """Trains a :class:`ConvAutoencoder` through :func:`wamlab.train.train` (``encoder``:
    the model to export).

    The samples are the RGB frames followed by the RGB-rendered scene flow (when the
    corpus has it and ``include_flow`` is set); every batch holds ``round(flow_fraction *
    batch_size)`` flow images and frames for the rest (:class:`wamlab.sampling.MixtureSampler`).
    ``forward(batch)`` minimises ``l1_weight * |x - y| + (x - y)^2 (+ kl_weight * KL)`` on
    [-1, 1] images, the latent noise drawn from torch's global RNG; ``metrics["mse"]`` is
    the mean squared error in [0, 1] pixel units of that batch.
    """

    name = "reconstruction"

    def __init__(self, config: ReconstructionConfig):
        super().__init__(config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.model = ConvAutoencoder(config)

    @property
    def encoder(self) -> ConvAutoencoder:
        return self.model

    @staticmethod
    def corpus_tensors(corpus: FrameCorpus, config: ReconstructionConfig) -> dict[str, Tensor]:
        """RGB frames, plus the RGB-rendered scene flow if ``include_flow`` and present."""
        data = {"images": corpus.image_tensor()}
        if config.include_flow and corpus.num_flow:
            data["flow"] = torch.from_numpy(corpus.flow_rgb()).permute(0, 3, 1, 2).contiguous()
        return data

    def training_data(self, tensors: Mapping[str, Tensor]) -> tuple[FrameDataset, MixtureSampler | None]:
        """Frames and flow images as one dataset, with the flow share of every batch fixed."""
        images, flow = tensors["images"], tensors.get("flow")
        if flow is None or not len(flow) or self.config.flow_fraction == 0:
            return FrameDataset({"images": images}), None
        sampler = MixtureSampler([len(images), len(flow)], [1.0 - self.config.flow_fraction,
                                                            self.config.flow_fraction], seed=self.config.seed)
        return FrameDataset({"images": torch.cat([images, flow])}), sampler

    def loss(self, x: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Training loss of float images in [0, 1] ``[B, 3, S, S]`` (reparameterised)."""
        c = self.config
        mu, logvar = self.model.moments(x)
        if logvar is not None:
            eps = torch.randn(mu.shape).to(mu.device)  # drawn on the CPU: the same on every device
            z = mu + torch.exp(0.5 * logvar) * eps
        else:
            z = mu
        y = self.model.decode_raw(z)
        target = x * 2.0 - 1.0
        mse = F.mse_loss(y, target)
        loss = mse + c.l1_weight * F.l1_loss(y, target)
        metrics = {"mse": mse.item() / 4.0}  # [-1, 1] -> [0, 1] units
        if logvar is not None:
            kl = kl_divergence(mu, logvar)
            loss = loss + c.kl_weight * kl
            metrics["kl"] = kl.item()
        return loss, metrics

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        x, _ = to_float_images(batch["images"], self.config.image_size)
        loss, metrics = self.loss(x)
        return loss, {"loss": loss.item(), **metrics}

    @torch.no_grad()
    def _moments_and_mse(self, images: Tensor, max_images: int) -> tuple[Tensor, float]:
        m, c = self.model, self.config
        idx = torch.linspace(0, images.shape[0] - 1, min(images.shape[0], max_images)).long()
        mus, err = [], 0.0
        for chunk in idx.split(256):
            x, _ = to_float_images(images[chunk].to(self.device), c.image_size)
            mu, _ = m.moments(x)
            mus.append(mu)
            y = ((m.decode_raw(mu) + 1) / 2).clamp(0, 1)
            err += F.mse_loss(y, x, reduction="sum").item()
        return torch.cat(mus), err / (len(idx) * 3 * c.image_size**2)

    @torch.no_grad()
    def finalize(
        self,
        data: dict[str, Tensor],
        eval_data: dict[str, Tensor] | None = None,
        max_images: int = 2048,
    ) -> dict[str, float]:
        """Set the latent normalisation (per-channel mean / std of ``mu`` over ``data``) and
        report the MSE (pixels in [0, 1]) of mean-latent reconstructions per source
        (``images`` / ``flow``) on ``eval_data`` (``eval_*``) or else ``data`` (``train_*``)."""
        m = self.model
        m.eval()
        m.latent_shift.zero_()
        m.latent_scale.fill_(1.0)
        out, mus = {}, []
        for key in ("images", "flow"):
            if key in data and data[key].shape[0]:
                mu, mse = self._moments_and_mse(data[key], max_images)
                mus.append(mu)
                if eval_data is None:
                    out[f"train_mse_{key}"] = mse
            if eval_data is not None and key in eval_data and eval_data[key].shape[0]:
                out[f"eval_mse_{key}"] = self._moments_and_mse(eval_data[key], max_images)[1]
        allmu = torch.cat(mus)
        m.latent_shift.copy_(allmu.mean(dim=(0, 2, 3), keepdim=True))
        m.latent_scale.copy_(allmu.std(dim=(0, 2, 3), keepdim=True).clamp_min(1e-4))
        return out
