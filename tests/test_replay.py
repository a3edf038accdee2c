"""Replay: what closed-loop evaluation feeds a policy is what ``wamlab train`` fed it.

For every policy (its ``cpu`` preset, with its own inputs) one recorded expert episode is
replayed in the simulator. At every control step the batch that the evaluation path
builds from the env is compared with the batch that the training path builds from the
same frame of the dataset:

* **evaluation path**: the checkpoint's policy and normalizer (``load_for_eval``), the
  ``_PolicyActor`` of ``evaluate`` with its ``ObservationAdapter``, run by
  ``_run_episode``; the batch is what the actor hands to ``policy.select_action``;
* **training path**: ``train_cli`` (``wamlab train NAME --data DIR``) with its prepare
  hook; its training dataset, collate function and normalizer are taken where
  ``train_cli`` hands them to ``wamlab.train.train`` (which then runs one optimizer step,
  so that a checkpoint exists). Sample ``i`` collated as a batch of one and normalized is
  what a training step sees.

The episode is PushToMark, seed 0, its first ``FRAMES`` control steps, 64 px, recorded
with point tracks (FLOMO trains on scene-flow windows). In the replay the env's
autopilot (the task's scripted expert, applied as ``wamlab collect`` applies it) drives
the robot, so the env retraces the recorded episode while the policy is queried as in an
evaluation; the policy's own actions are discarded. The weights are untrained: batches,
not actions, are compared.

What "equal" means per policy:

* bc, act, diffusion, flow_dit, bet, mimo, last, rise train on ``WindowDataset``
  samples, one per frame. At frame ``t`` every entry of the eval batch (the inputs, their
  ``_is_pad`` masks, ``task``, ``embodiment``, the modality masks, ``frame_index``) is in
  sample ``t``'s batch and equal to it: ``torch.equal`` with the same dtype and shape,
  strings equal. RISE's samples also carry the frozen encoder's cached tokens of the
  frame, which its backbone reads instead of running the ViT; its image tokens from the
  eval batch (ViT on the rendered frame) equal those from the training batch up to float
  rounding (``ENCODER_TOL``: the cache encodes the frames in batches).
* flomo trains on one latent window per track query window (frames 0, 16, ...): at those
  frames the instruction and embodiment are equal, and the observation latents the
  policy computes from the eval image (``FlomoPolicy.observation_latents``) equal the
  sample's cached ones up to float rounding. (Its windows carry no ``mask.motion``, which
  collate fills with False while the eval batch has True; FLOMO does not read it.)
* being trains on prior windows with expert queries (``BeingWindows``, sample ``(r, k)``:
  window ending at frame ``r``, query at ``r + k``). At every expert query of the replay
  the prior's inputs (latents and window-canonical motion of the K context frames, padded
  at the episode start, and the instruction) and the expert's (latent of the current
  frame, normalized state, progress, motion feedback, query offset) equal those of the
  sample for the runtime's refresh step ``r`` and offset ``k``.

A policy whose config names an observation history (diffusion's ``n_obs_steps``, BeT's
``window``; both read :meth:`~wamlab.policy.Policy.observation_history`) gets that many
frames in both batches, oldest first, the episode's first frame repeated before its start.
Being's K context frames are checked above.

Frozen encoders: the module sets ``WAMLAB_ENCODER_PRESET=test`` (as ``wamlab figures
--quick`` does), so a cold cache trains the tiny test encoders in seconds instead of the
cpu ones in minutes. The policy presets stay ``cpu``; the checkpoint records the encoder
preset actually used, so evaluation loads the one training used.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from wamlab import keys

TASK = "PushToMark"
SEED = 0
FRAMES = 25  # control steps replayed (PushToMark's expert needs ~65: the episode is cut)
ENCODER_TOL = 1e-5  # frozen-encoder outputs, cached (batches of 64) vs online (one frame): relative
PER_FRAME = ("bc", "act", "diffusion", "flow_dit", "bet", "mimo", "last", "rise")


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def _encoder_preset():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WAMLAB_ENCODER_PRESET", "test")
        yield


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, _encoder_preset):
    """One expert episode of TASK (seed SEED, FRAMES frames, point tracks)."""
    from wamlab.data.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("replay") / "data"
    res = collect(CollectConfig(task=TASK, episodes=1, seed=SEED, max_steps=FRAMES, tracks=True), root,
                  progress=False)
    assert res.episodes == 1 and res.frames == FRAMES
    return root


# ----------------------------------------------------------------------------- the two paths


@dataclasses.dataclass
class Replay:
    """Both paths of one policy over the recorded episode."""

    name: str
    policy: Any  # the evaluated policy (loaded from the checkpoint)
    eval_batches: list[dict[str, Any]]  # what select_action got, one per control step
    train: Any  # the training dataset train_cli built
    collate_fn: Callable
    normalizer: Any
    calls: dict[str, list[dict[str, Any]]]  # recorded model-internal calls (being)

    def train_batch(self, i: int) -> dict[str, Any]:
        """Training sample ``i`` as a training step sees it: collated (batch of one), normalized."""
        batch = self.collate_fn([self.train[i]])
        return self.normalizer.normalize(batch) if self.normalizer is not None else batch


def _detached(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: _detached(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(_detached(v) for v in x)
    return x


def _record(calls: list, fn: Callable, extra: Callable[[], dict] | None = None) -> Callable:
    """``fn`` that also appends its (cloned) arguments, and ``extra()``, to ``calls``."""

    def wrapper(*args, **kwargs):
        calls.append({"args": _detached(args), "kwargs": _detached(kwargs), **(extra() if extra else {})})
        return fn(*args, **kwargs)

    return wrapper


@pytest.fixture(scope="module")
def replay(dataset, tmp_path_factory) -> Callable[[str], Replay]:
    """``replay(name)``: train ``name`` for one step through ``train_cli`` and replay the
    episode through the evaluation path (memoised per policy)."""
    import wamlab.train as wt
    from wamlab import cli
    from wamlab.actors import PolicyActor as _PolicyActor
    from wamlab.evaluate import _run_episode, _RunConfig, _task_axes, load_for_eval

    class ReplayActor(_PolicyActor):
        """The evaluation actor, with the task's expert driving the env (autopilot)."""

        autopilot = True

    done: dict[str, Replay] = {}

    def run(name: str) -> Replay:
        if name in done:
            return done[name]
        out = tmp_path_factory.mktemp(f"run-{name}")
        seen: dict[str, Any] = {}
        real_train = wt.train

        def train(policy, data, config=None, normalizer=None, *args, **kwargs):
            seen.update(train=data, normalizer=normalizer, collate_fn=kwargs.get("collate_fn"))
            return real_train(policy, data, config, normalizer, *args, **kwargs)

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(wt, "train", train)
            cli.train_cli(name, dataset, steps=1, out_dir=out, overrides=["batch_size=1", "progress=false"])
        assert seen["collate_fn"] is not None, "train_cli gave train() no collate function"

        policy, normalizer, _ = load_for_eval(out, device="cpu")
        batches: list[dict[str, Any]] = []
        policy.select_action = _record(batches, policy.select_action)
        calls: dict[str, list] = {}
        if name == "being":  # its runtime feeds the prior and the expert tensors derived from the batch
            rt = policy.runtime
            for method in ("prior_rollout", "expert_rollout"):
                calls[method] = []
                setattr(policy, method, _record(calls[method], getattr(policy, method),
                                                lambda: {"step": rt.step, "cache_step": rt.cache_step}))
        actor = ReplayActor(policy, normalizer)
        rc = _RunConfig(task=TASK, embodiment="robot", randomize=_task_axes(TASK, None), max_steps=FRAMES,
                        image_size=64, seed=SEED)
        rec = _run_episode(actor, rc, 0)
        assert rec.error is None, rec.error
        assert rec.steps == FRAMES and len(batches) == FRAMES, (rec.steps, len(batches))
        done[name] = Replay(name, policy, [b["args"][0] for b in batches], seen["train"], seen["collate_fn"],
                            seen["normalizer"], calls)
        return done[name]

    return run


# ----------------------------------------------------------------------------- comparisons


def _assert_equal(got: Any, want: Any, where: str) -> None:
    if isinstance(got, torch.Tensor):
        assert isinstance(want, torch.Tensor), f"{where}: eval gives a tensor, training {type(want).__name__}"
        assert (got.dtype, tuple(got.shape)) == (want.dtype, tuple(want.shape)), (
            f"{where}: eval {got.dtype} {tuple(got.shape)}, training {want.dtype} {tuple(want.shape)}")
        if not torch.equal(got, want):
            diff = (got.double() - want.double()).abs()
            raise AssertionError(f"{where}: values differ at {int((diff > 0).sum())} of {diff.numel()} "
                                 f"entries (max |diff| {float(diff.max()):.3g})")
    else:
        assert got == want, f"{where}: eval {got!r}, training {want!r}"


def _assert_close(got: torch.Tensor, want: torch.Tensor, where: str) -> None:
    """Equal up to ``ENCODER_TOL`` relative to the largest magnitude of ``want``."""
    assert (got.dtype, tuple(got.shape)) == (want.dtype, tuple(want.shape)), (
        f"{where}: eval {got.dtype} {tuple(got.shape)}, training {want.dtype} {tuple(want.shape)}")
    err = float((got.double() - want.double()).abs().max())
    bound = ENCODER_TOL * max(1.0, float(want.abs().max()))
    assert err <= bound, f"{where}: max |diff| {err:.3g} > {bound:.3g}"


def _assert_batch(got: dict[str, Any], want: dict[str, Any], where: str) -> None:
    """Every entry of the eval batch ``got`` is in ``want`` and equal to it."""
    missing = sorted(set(got) - set(want))
    assert not missing, f"{where}: the training batch lacks {missing}"
    for k in got:
        _assert_equal(got[k], want[k], f"{where} {k!r}")


def _inputs(policy) -> list[str]:
    """What the eval batch must hold for ``policy``: its inputs, their pad masks and the task."""
    obs = [k for k in policy.input_keys() if k != keys.TASK]
    return [*obs, *(keys.pad_key(k) for k in obs), keys.TASK]


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("name", PER_FRAME)
def test_eval_batch_equals_the_training_window_at_every_frame(name, replay):
    r = replay(name)
    assert len(r.train) == FRAMES
    for t, got in enumerate(r.eval_batches):
        assert set(_inputs(r.policy)) <= set(got), f"{name} frame {t}: eval batch has {sorted(got)}"
        want = r.train_batch(t)
        assert int(want[keys.EPISODE_INDEX]) == 0 and int(want[keys.FRAME_INDEX]) == t
        _assert_batch(got, want, f"{name} frame {t}")
        if name == "rise":  # cached ViT tokens (training) vs the ViT on the rendered frame (eval)
            from wamlab.prepare import feature_key

            assert all(feature_key("semantic", c) in want for c in r.policy.config.cameras)
            with torch.no_grad():
                _assert_close(r.policy.backbone.image_tokens(got), r.policy.backbone.image_tokens(want),
                              f"rise frame {t} image tokens")


def test_flomo_eval_latents_equal_the_training_windows(replay):
    r = replay("flomo")
    c = r.policy.config
    starts = list(range(0, FRAMES, c.flow_window))  # one latent window per track query window
    assert len(r.train) == len(starts)
    for i, t in enumerate(starts):
        got, want = r.eval_batches[t], r.train_batch(i)
        assert set(_inputs(r.policy)) <= set(got)
        for k in (keys.TASK, keys.EMBODIMENT):  # the instruction, and the view mask's embodiment
            _assert_equal(got[k], want[k], f"flomo window {i} (frame {t}) {k!r}")
        _assert_close(r.policy.observation_latents(got), r.policy.observation_latents(want),
                      f"flomo window {i} (frame {t}) observation latents")


def test_being_prior_and_expert_inputs_equal_the_training_windows(replay):
    from wamlab.models.being import data as bd

    r = replay("being")
    c = r.policy.config
    K = c.context
    index = np.asarray(r.train.index)  # (episode, window end r, query offset k) per sample
    prior = {call["step"]: call for call in r.calls["prior_rollout"]}
    experts = r.calls["expert_rollout"]
    # the runtime queries the expert every n_action_steps and refreshes the prior every refresh_every
    assert [e["step"] for e in experts] == list(range(0, FRAMES, c.n_action_steps))
    assert sorted(prior) == list(range(0, FRAMES, c.refresh_every))
    for call in experts:
        q, start = call["step"], call["cache_step"]
        k = q - start
        where = f"being query at step {q} (window {start}, offset {k})"
        hit = np.flatnonzero((index[:, 0] == 0) & (index[:, 1] == start) & (index[:, 2] == k))
        assert hit.size == 1, f"{where}: {hit.size} training samples for it, expected 1"
        want = r.train_batch(int(hit[0]))
        z_ctx, m_ctx, tasks = prior[start]["args"]
        _assert_close(z_ctx, want[bd.WINDOW_LATENTS][:, :K], f"{where}: prior context latents")
        _assert_equal(m_ctx, want[bd.WINDOW_MOTION][:, :K], f"{where}: prior context motion")
        _assert_equal(tasks, want[keys.TASK], f"{where}: instruction")
        _, latent, state, progress, feedback, offset = call["args"]
        _assert_close(latent, want[bd.QUERY_LATENT], f"{where}: query latent")
        _assert_equal(state, want[keys.OBS_STATE], f"{where}: state")
        _assert_equal(progress, want[bd.PROGRESS], f"{where}: progress")
        _assert_equal(feedback, want[bd.FEEDBACK], f"{where}: motion feedback")
        _assert_equal(offset, want[bd.QUERY_OFFSET], f"{where}: query offset")
        # the eval batch itself: K context frames at stride d, padded with frame 0 at the start
        got = r.eval_batches[q]
        idx = q - c.decimation * np.arange(K - 1, -1, -1)
        for key in (k for k in r.policy.input_keys() if k != keys.TASK):
            assert got[key].shape[1] == K, (key, tuple(got[key].shape))
            assert got[keys.pad_key(key)][0].tolist() == (idx < 0).tolist(), key


HISTORY = {"diffusion": "n_obs_steps", "bet": "window"}  # config fields: observation frames the model reads


@pytest.mark.parametrize("name", sorted(HISTORY))
def test_the_observation_history_a_policy_reads_reaches_both_batches(name, replay):
    r = replay(name)
    n = getattr(r.policy.config, HISTORY[name])
    assert n > 1
    t = FRAMES - 1
    got, want = r.eval_batches[t], r.train_batch(t)
    for key in (k for k in r.policy.input_keys() if k != keys.TASK):
        for path, batch in (("eval", got), ("training", want)):
            frames = batch[key].shape[1]
            assert frames == n, f"{name}: the {path} batch's {key!r} has {frames} frames, the model reads {n}"


@pytest.mark.parametrize("name", sorted(HISTORY))
def test_the_history_is_oldest_first_and_padded_with_the_first_frame(name, replay):
    """Position ``j`` of the history at step ``t`` is frame ``t - (n - 1 - j)``: the newest
    position of that step's batch, or frame 0 (with ``_is_pad`` True) before the start."""
    r = replay(name)
    n = getattr(r.policy.config, HISTORY[name])
    assert r.policy.observation_history() == (n, 1)
    for path, batches in (("eval", r.eval_batches), ("training", [r.train_batch(t) for t in range(FRAMES)])):
        for key in (k for k in r.policy.input_keys() if k != keys.TASK):
            moved = False
            for t, batch in enumerate(batches):
                for j in range(n):
                    s = t - (n - 1 - j)
                    where = f"{name} {path} step {t} {key!r} position {j}"
                    _assert_equal(batch[key][:, j], batches[max(s, 0)][key][:, -1], where)
                    assert bool(batch[keys.pad_key(key)][0, j]) == (s < 0), where
                moved |= not torch.equal(batch[key][:, 0], batch[key][:, -1])
            if key == keys.OBS_STATE:  # the robot moves: the history holds distinct frames
                assert moved, f"{name} {path}: every {key!r} history repeats one frame"
