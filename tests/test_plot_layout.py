"""Legibility of the study figures drawn by ``wamlab.studies.plots`` for the notebooks 00, 01,
02, 06 and 07: lines told apart, titles whole and clear of each other, colour keys where colour
carries data, tick labels and legends clear of each other and of the data."""

import itertools

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


TITLE_GAP_PX = 4  # at 100 dpi: the old suptitle of attention_share_by_layer sat 1.7 px above its panel titles
LABEL_GAP_PX = 10  # at 100 dpi: the old, rotated "unseen motion primitive" ran into "unseen task" 7.6 px off


def _box(artist, fig):
    return artist.get_window_extent(fig.canvas.get_renderer())


def _apart(a, b, gap=0.0):
    """Two display boxes are ``gap`` px apart or more (touching within half a pixel: 0 px)."""
    tol = 0.5 - gap
    return a.x1 <= b.x0 + tol or b.x1 <= a.x0 + tol or a.y1 <= b.y0 + tol or b.y1 <= a.y0 + tol


def _rotated_corners(text, fig):
    """The four corners (display px) of a text's box rotated by its angle (0..90 degrees), from
    its axis-aligned extent."""
    box = _box(text, fig)
    theta = np.deg2rad(text.get_rotation())
    c, s = np.cos(theta), np.sin(theta)
    if theta:
        w, h = np.linalg.solve([[c, s], [s, c]], [box.width, box.height])  # the unrotated box
    else:
        w, h = box.width, box.height
    x0, y0 = box.x0, box.y0
    return np.array([(x0 + h * s, y0), (x0 + h * s + w * c, y0 + w * s), (x0 + w * c, y0 + w * s + h * c),
                     (x0, y0 + h * c)])


def _labels_apart(labels, fig, gap=LABEL_GAP_PX):
    """No two tick labels overlap or run into each other: their boxes, rotated alike, are
    ``gap`` px apart along one of the boxes' own axes (the separating-axis test; without
    rotation the plain box test)."""
    theta = np.deg2rad(labels[0].get_rotation()) if labels else 0.0
    axes = np.array([(np.cos(theta), np.sin(theta)), (-np.sin(theta), np.cos(theta))])
    corners = [_rotated_corners(t, fig) @ axes.T for t in labels]  # [4, 2] coordinates along the axes
    for a, b in itertools.combinations(corners, 2):
        if not any(a[:, k].max() + gap <= b[:, k].min() or b[:, k].max() + gap <= a[:, k].min() for k in (0, 1)):
            return False
    return True


def _inside(box, fig, tol=1.0):
    page = fig.bbox
    return box.x0 >= page.x0 - tol and box.x1 <= page.x1 + tol and box.y0 >= page.y0 - tol and box.y1 <= page.y1 + tol


def _titles_clear(fig):
    """Suptitle and every non-empty axes title: inside the figure, none overlapping another."""
    texts = [ax.title for ax in fig.axes if ax.get_title()]
    if fig._suptitle is not None:
        texts.append(fig._suptitle)
    boxes = [_box(t, fig) for t in texts]
    assert all(_inside(b, fig) for b in boxes), [t.get_text() for t, b in zip(texts, boxes) if not _inside(b, fig)]
    for (ta, a), (tb, b) in itertools.combinations(zip(texts, boxes), 2):
        assert _apart(a, b, gap=TITLE_GAP_PX), (ta.get_text(), tb.get_text())


def _sweep_rows():
    rows = []
    for d, base in (("eight_gaussians", 1.4), ("two_moons", 1.1), ("checkerboard", 1.1)):
        for schedule in ("uniform", "beta"):
            for shift in (1.0, 3.0):
                for n in (1, 2, 4, 8, 16, 32):
                    rows.append({"distribution": d, "schedule": schedule, "shift": shift, "num_steps": n,
                                 "sliced_w2": base / n ** (0.8 if shift == 1.0 else 0.6) + 0.05,
                                 "floor_sliced_w2": 0.05})
    return rows


def test_sampling_sweep_tells_every_line_apart_and_keeps_its_legend_off_the_panels():
    from wamlab.studies.plots.flow_toy import plot_sampling_sweep

    fig = plot_sampling_sweep(_sweep_rows())
    fig.canvas.draw()
    panels = fig.axes
    assert [ax.get_title() for ax in panels] == ["uniform training time", "Beta(1.5, 1) training time"]
    for ax in panels:
        data = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]  # not the floor lines
        assert len(data) == 6  # 3 distributions x 2 shifts
        styles = {(matplotlib.colors.to_hex(ln.get_color()), ln.get_linestyle()) for ln in data}
        assert len(styles) == len(data)  # no two lines of a panel look the same
    legend = fig.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts[:3] == ["eight_gaussians", "two_moons", "checkerboard"] and "shift 3" in texts
    assert _box(legend, fig).x0 >= _box(panels[-1], fig).x1 and _inside(_box(legend, fig), fig)
    _titles_clear(fig)

    quick = plot_sampling_sweep([r for r in _sweep_rows() if r["schedule"] == "uniform"])
    assert len(quick.axes) == 1


def test_attention_share_title_clears_the_panel_titles():
    from wamlab.models.flomo.model import GROUPS
    from wamlab.studies.attention_share import MODALITIES, renormalise
    from wamlab.studies.plots.attention_share import plot_attention_share_by_layer

    shares = np.random.default_rng(0).dirichlet(np.ones(len(GROUPS)), size=(3, 4))
    fig = plot_attention_share_by_layer(shares, renormalise(shares), ratio=0.96)
    fig.canvas.draw()
    _titles_clear(fig)
    assert "3 seeds" in fig._suptitle.get_text() and "0.96x" in fig._suptitle.get_text()
    legend = fig.legends[0]
    assert [t.get_text() for t in legend.get_texts()] == ["image", "motion (scene flow)", "video", "action (self)"]
    assert all(_apart(_box(legend, fig), _box(ax, fig)) for ax in fig.axes)  # below the panels
    left, right = fig.axes
    assert len(left.get_lines()) == len(MODALITIES) and len(right.get_lines()) == len(GROUPS)


def test_scene_flow_tokens_carry_the_tokenizer_colour_key():
    from wamlab.sim.sceneflow import flow_to_rgb
    from wamlab.studies.plots.attention_share import plot_scene_flow_tokens

    rng = np.random.default_rng(0)
    lo, hi = np.array([-0.2, -0.15, -0.3]), np.array([0.25, 0.1, 0.2])
    head = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
    gt, rt, pr = rng.normal(0, 0.1, (3, 12, 12, 3)), rng.normal(0, 0.1, (3, 32, 32, 3)), rng.normal(0, 0.1, (3, 32, 32, 3))
    fig = plot_scene_flow_tokens(head, gt, rt, pr, (5, 10, 15), lo, hi)
    fig.canvas.draw()
    keys = [ax for ax in fig.axes if ax.get_title().startswith(("R:", "G:", "B:"))]
    assert [ax.get_title()[:1] for ax in keys] == ["R", "G", "B"]
    for c, ax in enumerate(keys):
        np.testing.assert_array_equal(ax.images[0].get_array()[0, 0], flow_to_rgb(np.eye(3)[c] * lo[c], lo, hi))
        assert ax.get_xlim() == pytest.approx((lo[c], hi[c]))
    shown = [ax for ax in fig.axes if ax.images and ax not in keys]
    assert len(shown) == 1 + 3 * 3
    np.testing.assert_array_equal(shown[1].images[0].get_array(), flow_to_rgb(gt[0], lo, hi))
    for key in keys:  # the key sits in the empty column under the head view, on no image
        assert all(_apart(_box(key, fig), _box(ax, fig)) for ax in shown)
        assert _inside(_box(key, fig), fig)
    _titles_clear(fig)


def _core_rows():
    """Like the full run: every SR 0 and three probe errors within 0.2 cm of each other."""
    errs = {"geometry_registers": 4.18, "geometry_pooled": 4.02, "reconstruction": 4.17, "semantic": 3.80}
    rows = [{"variant": v, "probe_latent_cm": e, "probe_target_cm": 1.0, "probe_action_cm": 2.1,
             "probe_mean_baseline_cm": 6.38, "sr": 0.0, "paper_probe_cm": p}
            for (v, e), p in zip(errs.items(), (0.23, 0.29, 1.88, 2.69))]
    return rows + [{"variant": "none", "probe_latent_cm": float("nan"), "probe_target_cm": float("nan"),
                    "probe_action_cm": 1.89, "probe_mean_baseline_cm": 6.38, "sr": 0.0, "paper_probe_cm": float("nan")}]


def test_probe_error_and_success_names_variants_in_a_legend_not_on_the_points():
    from wamlab.studies.plots.probes import plot_probe_error_and_success

    fig = plot_probe_error_and_success(_core_rows(), eval_episodes=8)
    fig.canvas.draw()
    bars, paper, scatter = fig.axes
    assert not scatter.texts  # no labels beside the points, which overlapped
    legend = scatter.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == [r["variant"] for r in _core_rows()]
    assert _box(legend, fig).x0 >= _box(scatter, fig).x1 and _inside(_box(legend, fig), fig)
    markers = {c.get_paths()[0].vertices.tobytes() for c in scatter.collections}
    assert len(markers) == len(_core_rows())  # one marker shape per variant
    assert _box(bars.get_legend(), fig).y0 >= _box(bars, fig).y1 - 1  # above the bars and the dashed line
    _titles_clear(fig)
    for ax in (bars, paper):
        assert _labels_apart(ax.get_xticklabels(), fig)
        assert all(_inside(_box(t, fig), fig) for t in ax.get_xticklabels())


def test_motion_prediction_titles_are_wrapped_not_cut():
    from wamlab.studies.plots.being import plot_motion_prediction_paths

    methods = ["being_no_pretrain", "being_no_human", "being"]
    tasks = ["Pick up the apple and put it in the trash can beside the kitchen table.",
             "Walk to the table and pick up the apple."]
    g = np.c_[np.linspace(0, 0.7, 8), np.linspace(0, 0.5, 8)]
    exs = [{"task": t, "true_g": g.tolist(), **{f"{m}_g": (g + 0.01 * i).tolist() for i, m in enumerate(methods)}}
           for t in tasks]
    fig = plot_motion_prediction_paths(exs, 2, methods)
    fig.canvas.draw()
    for ax, t in zip(fig.axes, tasks):
        assert " ".join(ax.get_title().split()) == t
    assert "\n" in fig.axes[0].get_title()
    _titles_clear(fig)
    legend = fig.legends[0]
    assert all(_apart(_box(legend, fig), _box(ax, fig)) for ax in fig.axes)  # off the paths
    assert len(legend.get_texts()) == 2 + len(methods)


def test_ood_success_condition_labels_do_not_overlap():
    from wamlab.studies.flomo_ood import CONDITIONS
    from wamlab.studies.plots.flomo_ood import plot_ood_success

    models = ["BC", "Joint Video-Action", "FLOMO w/ Video", "FLOMO", "FLOMO (no human video)"]
    rows = [{"model": m, "condition": c, "SR": 0.0, "TP": 0.1 * j} for j, m in enumerate(models) for c, _, _ in CONDITIONS]
    rows[-1]["SR"] = None  # a missing value draws no bar
    fig = plot_ood_success(rows)
    fig.canvas.draw()
    for ax in fig.axes:
        labels = ax.get_xticklabels()
        assert [" ".join(t.get_text().split()) for t in labels] == [c for c, _, _ in CONDITIONS]
        assert labels[0].get_rotation() == 0 and _labels_apart(labels, fig)
        assert all(_inside(_box(t, fig), fig) for t in labels)
    legend = fig.legends[0]
    assert all(_apart(_box(legend, fig), _box(ax, fig)) for ax in fig.axes)
    assert all(_apart(_box(legend, fig), _box(t, fig)) for ax in fig.axes for t in ax.get_xticklabels())
    _titles_clear(fig)


def test_success_within_cap_steps_up_at_each_success_and_keeps_its_legend_off_the_panels():
    from wamlab.studies.benchmark.config import BenchmarkConfig
    from wamlab.studies.benchmark.ladder import BenchmarkResults
    from wamlab.studies.plots.benchmark import success_within_cap

    def row(policy, task, steps, n=4, mean=40.0):
        return {"policy": policy, "task": task, "status": "ok", "n": n, "success_steps": steps,
                "expert_mean_length": mean, "rollout_cap": 120, "converged": policy != "bc",
                "by_cap": [{"factor": 1.5}, {"factor": 3.0}]}

    cfg = BenchmarkConfig(policies=("bc", "act"), short_tasks=("PushToMark", "PutInBowl"))
    rows = [row("act", "PushToMark", [40, 60, 80]), row("bc", "PushToMark", []), row("act", "PutInBowl", [100])]
    fig = success_within_cap(BenchmarkResults(config=cfg.to_dict(), rows=rows))
    fig.canvas.draw()
    push = fig.axes[0]
    act, bc = push.get_lines()[:2]
    # the step curve reaches k/n at each success time (steps / expert mean) and holds to the cap
    assert list(act.get_xdata()) == [0.0, 1.0, 1.5, 2.0, 3.0] and list(act.get_ydata()) == [0, 0.25, 0.5, 0.75, 0.75]
    assert list(bc.get_ydata()) == [0.0, 0.0] and bc.get_linestyle() == "--"
    assert [ax.get_title() for ax in fig.axes if ax.get_visible()] == ["PushToMark", "PutInBowl"]
    legend = fig.legends[0]
    assert all(_apart(_box(legend, fig), _box(ax, fig)) for ax in fig.axes if ax.get_visible())
    _titles_clear(fig)
    assert success_within_cap(BenchmarkResults(config=cfg.to_dict(), rows=[{**rows[0], "success_steps": None}])) is None
