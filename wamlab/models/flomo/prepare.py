"""FLOMO's prepare hook (:mod:`wamlab.prepare`): a collected dataset with point tracks ->
FLOMO's latent scene-flow windows.

:func:`prepare_data` (``FlomoPolicy.prepare_data``, what ``wamlab train flomo --data DIR``
runs). The dataset must have been collected with point tracks (``wamlab collect ...
--tracks``: ``observation.tracks`` and the head camera pose); FLOMO reads no state, so its
config keeps ``state_dim = 0`` whatever the data records.

* config: the preset with ``action_dim`` and ``cameras`` from the data
  (``wamlab.prepare.data_fields``), ``latent_channels`` / ``latent_size`` from the frozen
  ``reconstruction`` encoder's latent grid and ``encoder_preset`` the preset actually used
  (``$WAMLAB_ENCODER_PRESET`` may replace ``cpu``), so the checkpoint names the encoder its
  evaluation must load;
* latents of the views (``observation.latent.<cam>``, the current frame) and of the future
  head frames at ``flow_frames`` (``future.latent.video``): the encoder's output for every
  frame, once per (dataset, encoder) and shared with every model that uses that encoder
  (``wamlab.prepare.frame_features``);
* scene-flow latents (§3.2-3.3, ``future.latent.scene_flow``): the cumulative flow of
  every track query window (frames ``0, flow_window, 2 flow_window, ...`` of each episode,
  :func:`~.data.raw_flow_windows`) at ``flow_frames``, rendered as RGB with the dataset's
  1st / 99th percentile range (:class:`~.tokenize.FlowTokenizer`, over all its windows)
  and encoded; cached per (dataset, encoder, flow settings) (:func:`flow_latents`,
  ``flomo/flow_latents``);
* data: one :class:`~.data.LatentWindows` sample per query window of the selected
  episodes, with the action chunk from that window's first frame (``WindowDataset``), the
  modality masks and strings; actions quantile-normalised outside the model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.cache import cached, manifest
from wamlab.data.collect import flow_window_starts
from wamlab.data.errors import FeatureError
from wamlab.data.windows import WindowDataset
from wamlab.encoders.registry import effective_preset, encoder_identity, get_encoder
from wamlab.models.flomo.config import (
    FUTURE_FLOW_LATENT,
    FUTURE_VIDEO_LATENT,
    MASK_FLOW,
    obs_latent_key,
)
from wamlab.models.flomo.data import LatentWindows, raw_flow_windows
from wamlab.models.flomo.tokenize import FlowTokenizer
from wamlab.prepare import (
    PreparedData,
    build_config,
    data_fields,
    dataset_fingerprint,
    frame_features,
    quantile_normalizer,
)

__all__ = ["flow_latents", "latent_windows", "prepare_data"]


def flow_latents(root: Any, config: Any, *, preset: str, progress: bool = True, batch: int = 64
                 ) -> dict[str, Any]:
    """Scene-flow latents of every track query window of the dataset at ``root`` (cached):
    ``{"flow": float32 [W, F, C, h, w], "episode": [W], "start": [W] (first frame),
    "lo", "hi": the tokenizer's per-channel range}`` for ``config.flow_frames`` /
    ``flow_window`` and the ``reconstruction`` encoder of ``preset``."""
    frames = tuple(int(t) for t in config.flow_frames)
    key = {"dataset": dataset_fingerprint(root), "encoder": encoder_identity("reconstruction", preset),
           "flow_frames": list(frames), "flow_window": int(config.flow_window), "camera": "head",
           "percentiles": [1.0, 99.0]}

    def build(work: Path) -> dict[str, Any]:
        raw = raw_flow_windows(root, flow_frames=frames, horizon=1, window=config.flow_window, cameras=(),
                               images=False)
        enc = get_encoder("reconstruction", preset, train_if_missing=True, progress=progress)
        tok = FlowTokenizer.from_flows([r["flow"] for r in raw], masks=[r["flow_valid"] for r in raw],
                                       q=(1.0, 99.0), encoder=enc)
        grids = np.stack([r["flow"] for r in raw])
        z = torch.cat([tok.encode_flow(grids[i:i + batch]).float() for i in range(0, len(grids), batch)])
        np.save(work / "flow.npy", z.numpy())
        np.save(work / "episode.npy", np.asarray([r[keys.EPISODE_INDEX] for r in raw], np.int64))
        np.save(work / "start.npy", np.asarray([r[keys.FRAME_INDEX] for r in raw], np.int64))
        return tok.state_dict()

    path = cached("flomo/flow_latents", key, build, code=[__name__])
    rng = manifest(path)["result"]
    return {"flow": np.load(path / "flow.npy", mmap_mode="r"), "episode": np.load(path / "episode.npy"),
            "start": np.load(path / "start.npy"), "lo": rng["lo"], "hi": rng["hi"]}


def latent_windows(dataset: Any, config: Any, episodes: list[int], views: dict[str, np.ndarray],
                   head: np.ndarray, flows: dict[str, Any], source: str = "") -> Any:
    """:class:`~.data.LatentWindows` of the query windows of ``episodes``.

    ``views``: camera -> reconstruction latents of every frame ``[num_frames, C, h, w]``;
    ``head``: the head camera's (the future video frames); ``flows``: :func:`flow_latents`.
    """
    wd = WindowDataset(dataset, context=1, horizon=config.chunk_size, keys=[], episodes=episodes)
    row = {(int(e), int(t)): j for j, (e, t) in enumerate(zip(flows["episode"], flows["start"]))}
    offsets = np.asarray(config.flow_frames, np.int64)
    cols: dict[str, list] = {}
    strings: dict[str, list[str]] = {keys.TASK: [], keys.EMBODIMENT: [], keys.SOURCE: []}
    for i in flow_window_starts(wd, config.flow_window):
        s = wd[i]
        e, t, g = int(s[keys.EPISODE_INDEX]), int(s[keys.FRAME_INDEX]), int(s[keys.INDEX])
        first = g - t  # global index of the episode's first frame
        future = first + np.minimum(t + offsets, dataset.episode_length(e) - 1)
        for cam, z in views.items():
            cols.setdefault(obs_latent_key(cam), []).append(torch.from_numpy(np.array(z[g])))
        cols.setdefault(FUTURE_VIDEO_LATENT, []).append(torch.from_numpy(np.array(head[future])))
        cols.setdefault(FUTURE_FLOW_LATENT, []).append(torch.from_numpy(np.array(flows["flow"][row[(e, t)]])))
        for k in (keys.ACTION, keys.pad_key(keys.ACTION), keys.MASK_ACTION, keys.EPISODE_INDEX):
            cols.setdefault(k, []).append(s[k])
        strings[keys.TASK].append(s[keys.TASK])
        strings[keys.EMBODIMENT].append(s[keys.EMBODIMENT])
        strings[keys.SOURCE].append(source)
    tensors = {k: torch.stack(v) for k, v in cols.items()}
    n = len(strings[keys.TASK])
    tensors[MASK_FLOW] = torch.ones(n, dtype=torch.bool)
    tensors[keys.MASK_VIDEO] = torch.ones(n, dtype=torch.bool)
    return LatentWindows(tensors, strings)


def prepare_data(request: Any) -> Any:
    """The prepare hook (see the module docstring): ``PrepareRequest -> PreparedData``."""
    ds = request.dataset
    pose = keys.camera_pose_key("head")
    for k in (keys.OBS_TRACKS, pose, keys.image_key("head")):
        if k not in ds.features:
            raise FeatureError("flomo trains on scene-flow windows of the head camera: collect the dataset with "
                               "point tracks (`wamlab collect TASK ... --tracks`)", file=request.root, feature=k)
    preset = effective_preset(request.field("encoder_preset"))
    fields = data_fields(request, infer=("action_dim", "cameras"))
    cameras = tuple(request.overrides.get("cameras", fields.get("cameras", ())))

    def latents(cam: str) -> np.ndarray:
        return frame_features(request.root, "reconstruction", cam, preset=preset, progress=request.progress)

    views = {cam: latents(cam) for cam in cameras}
    head = views["head"] if "head" in views else latents("head")
    c, h, w = (int(v) for v in head.shape[1:])
    if h != w:
        raise ValueError(f"flomo: the reconstruction encoder's latent grid must be square, got {h} x {w}")
    fields.update({k: v for k, v in (("latent_channels", c), ("latent_size", h)) if k not in request.overrides})
    config = build_config(request, fields, resolved={"encoder_preset": preset})
    flows = flow_latents(request.root, config, preset=preset, progress=request.progress)
    policy = request.build_policy(config)
    name = Path(request.root).name
    train, val = request.datasets(lambda eps: latent_windows(ds, config, eps, views, head, flows, source=name))
    return PreparedData(policy, train, val, quantile_normalizer(ds, [keys.ACTION]))
