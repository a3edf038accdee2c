"""Gallery captions and legibility of the library's figures: a plotting function attaches a
caption that says what the figure shows and for which embodiment, model and task
(``wamlab.viz.save.set_caption``); colour keys where colour carries data; legends and
colour bars clear of the data and of the next panel; titles never cut."""

import json

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

from wamlab.viz import save  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _bbox(artist, fig):
    """An artist's extent in figure pixels after a draw."""
    return artist.get_window_extent(fig.canvas.get_renderer())


def test_save_figure_records_the_attached_caption_unless_given_one(tmp_path):
    fig, ax = plt.subplots()
    ax.set_title("panel title")
    save.save_figure(fig, "plain", tmp_path)
    save.set_caption(fig, "What it shows,\n for which task.")
    save.save_figure(fig, "captioned", tmp_path)
    save.save_figure(fig, "explicit", tmp_path, caption="given")
    index = json.loads((tmp_path / save.FIGURE_INDEX).read_text())
    assert index["plain"]["caption"] == "panel title"
    assert index["captioned"]["caption"] == "What it shows, for which task."
    assert index["explicit"]["caption"] == "given"
    import plotly.graph_objects as go

    pf = save.set_caption(go.Figure(), "interactive one")
    assert save.figure_caption(pf) == "interactive one"
    with pytest.raises(ValueError, match="caption"):
        save.set_caption(fig, " ")


def _samples():
    from wamlab.data import WamDataset
    from wamlab.data.samples import sample_path

    return WamDataset(sample_path("PutInBowl-robot")), WamDataset(sample_path("PutInBowl-human"))


def test_sample_frames_of_robot_and_human_have_their_own_captions():
    from wamlab.viz import episode as ev

    robot, human = _samples()
    a, b = save.figure_caption(ev.frames_figure(robot, 0)), save.figure_caption(ev.frames_figure(human, 0))
    assert a != b
    assert "robot embodiment (Unitree G1)" in a and "human embodiment (CMU humanoid)" in b
    for cap in (a, b):
        assert "task PutInBowl" in cap and "episode 0" in cap and "Put the cup in the bowl." in cap
    assert "robot embodiment" in save.figure_caption(ev.motion_figure(robot, 0))


def test_scene_flow_figure_has_a_colour_key():
    from wamlab.sim.sceneflow import flow_to_rgb
    from wamlab.viz import episode as ev

    robot, _ = _samples()
    lo, hi = ev.dataset_flow_percentiles(robot)
    fig = ev.flow_figure(robot, 0, window=0, lo=lo, hi=hi)
    keys = [ax for ax in fig.axes if ax.get_title().startswith(("R:", "G:", "B:"))]
    assert [ax.get_title()[:1] for ax in keys] == ["R", "G", "B"]
    for c, ax in enumerate(keys):
        strip = ax.images[0].get_array()
        np.testing.assert_array_equal(strip[0, 0], flow_to_rgb(np.eye(3)[c] * lo[c], lo, hi))
        assert ax.get_xlim() == pytest.approx((lo[c], hi[c]))  # the axis is in metres
    cap = save.figure_caption(fig)
    assert "colour key" in cap and "robot embodiment" in cap and "track window 0" in cap


def _trace(instructions=("walk to the table", "pick up the cup", "carry the cup to the sink")):
    T = 60
    inst = np.repeat(np.arange(3), T // 3)
    gate = np.stack([1 - np.linspace(0, 1, T), np.linspace(0, 1, T)], 1)
    return {"method": "RISE", "task": "MovePickMovePlace", "seed": 3, "success": False, "progress": 0.5,
            "gate": gate.tolist(), "gbar": gate[:, 1].tolist(), "boundaries": [20, 40], "detections": [22],
            "instruction_index": inst.tolist(), "instructions": list(instructions),
            "frames": np.zeros((T, 8, 8, 3), np.uint8)}


def test_gate_trace_keeps_its_legend_off_the_trace_and_its_thumbnail_titles_whole():
    from wamlab.studies.plots import gating

    fig = gating.plot_gate_trace(_trace(), delta=0.7, n_frames=6)
    fig.canvas.draw()
    main = fig.axes[0]
    legend = main.get_legend()
    assert _bbox(legend, fig).y0 >= _bbox(main, fig).y1 - 1  # above the plotting area, not on the trace
    page = fig.bbox
    for thumb in fig.axes[1:]:
        title = thumb.title
        text = " ".join(title.get_text().split())
        assert "..." not in text and text.split(": ", 1)[1] in _trace()["instructions"]
        box = _bbox(title, fig)
        assert box.x0 >= page.x0 - 1 and box.x1 <= page.x1 + 1  # inside the figure
    titles = [_bbox(t.title, fig) for t in fig.axes[1:]]
    assert all(a.x1 <= b.x0 + 1 for a, b in zip(titles, titles[1:]))  # neighbours do not overlap
    cap = save.figure_caption(fig)
    assert "RISE" in cap and "MovePickMovePlace" in cap and "Unitree G1" in cap and "seed 3" in cap


def test_success_table_legend_and_training_curve_labels_are_clear_of_the_data():
    from wamlab.studies.plots import gating

    rows = [{"horizon": "2-subtask", "task": "MovePick", "GR00T": 50.0, "RISE w/o warm-up": 25.0,
             "RISE (energy-guided only)": 0.0, "RISE": 0.0, "paper GR00T": 76.7, "paper RISE w/o warm-up": 90.0,
             "paper RISE": 93.3}]
    fig = gating.plot_success_table(rows)
    fig.canvas.draw()
    ax = fig.axes[0]
    assert _bbox(ax.get_legend(), fig).x0 >= _bbox(ax, fig).x1 - 1  # beside the bars
    assert "MovePick" in save.figure_caption(fig) and "Unitree G1" in save.figure_caption(fig)

    curve = [{"method": m, "task": "MovePick", "step": s, "SR": 0.0, "TP": 50.0}
             for m in ("GR00T", "RISE") for s in (300, 600)]
    hist = {"GR00T": [{"step": 1, "flow": 1.0}, {"step": 2, "flow": 0.5}],
            "RISE": [{"step": 1, "flow": 1.2}, {"step": 2, "flow": 0.6}]}
    fig = gating.plot_training_curve(curve, hist)
    fig.canvas.draw()
    left, right = fig.axes
    assert _bbox(right.yaxis.label, fig).x0 >= _bbox(left, fig).x1  # the right label off the left panel
    assert "MovePick" in save.figure_caption(fig)


def test_alpha_k_heatmap_colour_bars_sit_between_the_panels():
    from wamlab.studies.plots.sensitivity import COLORBAR_PX, PLOTLY_WIDTH, heatmap_figures

    res = [{"cell": {"overrides": {"alpha": a, "window": k}}, "trials": 1, "success_rate": 0.5,
            "task_progress": 0.5, "heldout_l1": 0.3 + a / 10} for a in (0.0, 0.4, 1.0) for k in (4, 6)]
    fig, pf = heatmap_figures(res)
    domains = [pf.layout[f"xaxis{c if c > 1 else ''}"].domain for c in (1, 2, 3)]
    margins = pf.layout.margin.l or 80, pf.layout.margin.r or 80
    plot_px = PLOTLY_WIDTH - sum(margins)
    for i, trace in enumerate(pf.data):
        bar = trace.colorbar
        assert trace.showscale is not False and bar.xanchor == "left"
        assert bar.x >= domains[i][1]  # right of its own panel
        if i + 1 < len(domains):  # bar and its tick labels (~40 px) end before the next panel
            assert bar.x + (COLORBAR_PX + 40) / plot_px <= domains[i + 1][0], (i, bar.x, domains[i + 1])
    assert save.figure_caption(pf) == save.figure_caption(fig)  # one gallery entry for both files
    assert "BoxStowing" in save.figure_caption(fig) and "MIMO" in save.figure_caption(fig)
