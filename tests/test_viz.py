"""Offline rendering (pidt.viz): geometry of the drawn SDC, GIF frames, worst-N export."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from pidt import viz

MPP = 0.25


def _rgb(hex_color):
    return np.array([int(hex_color[k:k + 2], 16) for k in (1, 3, 5)], float)


def _sdc_mask(img, tol=40.0):
    img = np.asarray(img.convert("RGB") if isinstance(img, Image.Image) else img, float)
    return np.linalg.norm(img - _rgb(viz.SDC_COLOR), axis=-1) < tol


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    return cols.mean() + 0.5, rows.mean() + 0.5  # pixel centres, (col, row)


def _shifted(traj, row, dx, dy):
    x, y = np.array(traj.x), np.array(traj.y)
    x[row] += dx
    y[row] += dy
    return dataclasses.replace(traj, x=x, y=y)


@pytest.fixture(scope="module")
def sc(official_scenario):
    return official_scenario.scenario


@pytest.fixture(scope="module")
def sdc(sc):
    return int(np.argmax(sc.object_metadata.is_sdc))


def test_world_to_pixel_convention():
    view = viz.View(10.0, -5.0, 0.5, 200, 100)
    x0, x1, y0, y1 = view.extent
    assert (x0, x1, y0, y1) == (-40.0, 60.0, -30.0, 20.0)
    np.testing.assert_allclose(viz.world_to_pixel(view, x0, y1), (0, 0))  # top-left corner
    np.testing.assert_allclose(viz.world_to_pixel(view, x1, y0), (200, 100))
    np.testing.assert_allclose(viz.world_to_pixel(view, 10.0, -5.0), (100, 50))
    col, row = viz.world_to_pixel(view, np.array([11.0, 10.0]), np.array([-5.0, -4.0]))
    np.testing.assert_allclose(col, [102, 100])  # +x is right
    np.testing.assert_allclose(row, [50, 48])  # +y is up
    np.testing.assert_allclose(viz.pixel_to_world(view, col, row), ([11, 10], [-5, -4]))


def test_png_sdc_pixels_where_its_position_maps(tmp_path, official_scenario, sc, sdc):
    t = 10
    log = sc.log_trajectory
    x, y = float(log.x[sdc, t]), float(log.y[sdc, t])
    view = viz.render_png(tmp_path / "a.png", official_scenario, t=t, meters_per_pixel=MPP,
                          size=(320, 240), title="official")
    img = Image.open(tmp_path / "a.png")
    assert img.size == (320, 240)
    assert view.meters_per_pixel == MPP and (view.width, view.height) == (320, 240)
    mask = _sdc_mask(img)
    # The box is filled with the SDC colour: about length x width / mpp^2 pixels.
    area = log.length[sdc, t] * log.width[sdc, t] / MPP**2
    assert 0.6 * area < mask.sum() < 1.3 * area
    target = viz.world_to_pixel(view, x, y)
    np.testing.assert_allclose(_centroid(mask), target, atol=1.5)
    np.testing.assert_allclose(target, (160, 120), atol=1e-3)  # view centred on the SDC

    # Same view, SDC moved 12 m east and 7 m south: its pixels follow the transform.
    moved = dataclasses.replace(sc, log_trajectory=_shifted(log, sdc, 12.0, -7.0))
    viz.render_png(tmp_path / "b.png", moved, t=t, view=view)
    mask_b = _sdc_mask(Image.open(tmp_path / "b.png"))
    np.testing.assert_allclose(_centroid(mask_b), viz.world_to_pixel(view, x + 12, y - 7),
                               atol=1.5)
    np.testing.assert_allclose(np.subtract(_centroid(mask_b), _centroid(mask)),
                               (12 / MPP, 7 / MPP), atol=1.5)

    # Nothing else is drawn in the SDC colour.
    valid = np.array(log.valid)
    valid[sdc] = False
    hidden = dataclasses.replace(sc, log_trajectory=dataclasses.replace(log, valid=valid))
    img_c, _ = viz.render_array(hidden, t=t, view=view)
    assert _sdc_mask(img_c).sum() == 0


def _fake_rollout(sc, sdc, overlap_steps, offroad_steps):
    """A RolloutOutput whose sim is the log with the SDC drifting 0.1 m/step north."""
    from pidt.sim.metrics import MetricResult
    from pidt.sim.rollout import RolloutOutput
    from pidt.sim.state import count_road_edges, reset

    state = reset(sc, count_road_edges(sc.roadgraph_points))
    log = sc.log_trajectory
    y = np.array(log.y)
    y[sdc, 11:] += 0.1 * np.arange(1, 81)
    sim = dataclasses.replace(log, y=y)
    ts = np.arange(10, 91)
    flags = np.zeros((81, log.x.shape[0]), np.float32)
    ov, off = flags.copy(), flags.copy()
    ov[np.asarray(overlap_steps, int) - 10, sdc] = 1.0
    off[np.asarray(offroad_steps, int) - 10, sdc] = 1.0
    ones = np.ones_like(flags, bool)
    return RolloutOutput(final_state=state.replace(sim_trajectory=sim), timesteps=ts,
                         metrics={"overlap": MetricResult(ov, ones),
                                  "offroad": MetricResult(off, ones)},
                         action=np.zeros((80, log.x.shape[0], 2)),
                         action_valid=np.zeros((80, log.x.shape[0]), bool),
                         controlled=np.zeros((80, log.x.shape[0]), bool))


def _color_near(img, hex_color, col, row, radius=4, tol=60.0):
    img = np.asarray(img, float)
    r0, c0 = int(row), int(col)
    patch = img[max(r0 - radius, 0):r0 + radius + 1, max(c0 - radius, 0):c0 + radius + 1]
    return (np.linalg.norm(patch - _rgb(hex_color), axis=-1) < tol).sum()


def test_rollout_output_markers_and_gif(tmp_path, sc, sdc):
    out = _fake_rollout(sc, sdc, overlap_steps=[30], offroad_steps=[70])
    sim = out.final_state.sim_trajectory
    # Agents at the last simulated step by default; view centred on the simulated SDC.
    img, view = viz.render_array(sc, out, meters_per_pixel=MPP, size=(400, 400))
    x90, y90 = float(sim.x[sdc, 90]), float(sim.y[sdc, 90])
    np.testing.assert_allclose((view.center_x, view.center_y), (x90, y90))
    np.testing.assert_allclose(_centroid(_sdc_mask(img)), (200, 200), atol=1.5)
    # The markers sit where the SDC was at the flagged steps.
    for step, color in ((30, viz.COLORS["overlap"]), (70, viz.COLORS["offroad"])):
        col, row = viz.world_to_pixel(view, sim.x[sdc, step], sim.y[sdc, step])
        assert 0 <= col < 400 and 0 <= row < 400
        assert _color_near(img, color, col, row) >= 3, step
    far = viz.world_to_pixel(view, sim.x[sdc, 50], sim.y[sdc, 50])
    assert _color_near(img, viz.COLORS["overlap"], *far) == 0

    # GIF: one frame per 4th simulated step (10, 14, ..., 90), fixed view.
    gview = viz.render_gif(tmp_path / "r.gif", sc, out, every=4, size=(160, 160))
    gif = Image.open(tmp_path / "r.gif")
    assert gif.n_frames == 21
    assert gif.size == (160, 160)
    for k, t in ((0, 10), (20, 90)):
        gif.seek(k)
        mask = _sdc_mask(gif.convert("RGB"), tol=50.0)
        assert mask.sum() > 10
        target = viz.world_to_pixel(gview, sim.x[sdc, t], sim.y[sdc, t])
        np.testing.assert_allclose(_centroid(mask), target, atol=2.0)


def test_gif_from_log_and_explicit_frames(tmp_path, official_scenario):
    viz.render_gif(tmp_path / "log.gif", official_scenario, frames=[0, 5, 10, 20, 40],
                   size=(96, 96))
    assert Image.open(tmp_path / "log.gif").n_frames == 5


def test_save_worst(tmp_path, sc, sdc):
    out = _fake_rollout(sc, sdc, overlap_steps=[30, 31], offroad_steps=[])
    scores = [0.1, float("nan"), 0.9, 0.5]
    called = []

    import jax

    batch = jax.tree_util.tree_map(lambda *a: np.stack(a), *[out] * 4)  # [4, ...] like a vmap

    def scene(i):
        called.append(i)
        return dict(scenario=sc, sim=viz.take(batch, i))

    res = viz.save_worst(tmp_path / "worst", scores, scene, n=2, names=["a", "b", "c", "d/e"],
                         png_kwargs=dict(size=(120, 120)),
                         gif_kwargs=dict(size=(64, 64), every=20))
    assert sorted(called) == [2, 3]
    assert [r["index"] for r in res] == [2, 3]
    assert [r["name"] for r in res] == ["c", "d/e"]
    for r in res:
        assert Image.open(tmp_path / "worst" / r["png"]).size == (120, 120)
        assert Image.open(tmp_path / "worst" / r["gif"]).n_frames == 5  # steps 10, 30, 50, 70, 90
    assert res[1]["png"] == "01_d_e.png"  # relative: the folder may be renamed
    assert json.loads((tmp_path / "worst" / "worst.json").read_text()) == res
    assert viz.worst_indices(scores, 3, higher_is_worse=False) == [0, 3, 2]


def test_synth_vs_real_grid(tmp_path, official_file, official_scenario, capsys):
    """`python -m pidt.viz synth-vs-real`: panels fitted to each SDC's path,
    synthetic on the left, real on the right, the SDC drawn where its view
    maps it; a missing real glob is one clear line and status 2."""
    from pidt.womd import parse_example, synth

    panel = 160
    real = official_scenario
    fake = parse_example(synth.generate(0, 2), "synth", 0)
    for p in (real, fake):
        view = viz.fit_view(p, panel)
        log, i = p.scenario.log_trajectory, int(np.argmax(p.scenario.object_metadata.is_sdc))
        col, row = viz.world_to_pixel(view, log.x[i][log.valid[i]], log.y[i][log.valid[i]])
        assert (col >= 0).all() and (col <= panel).all() and (row >= 0).all() and (row <= panel).all()
    out = viz.render_comparison(tmp_path / "grid.png", [fake], [real], columns=1, panel=panel)
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] == 2 * panel + 12 and img.shape[0] == panel + 22
    head = 22
    for k, p in enumerate((fake, real)):
        half = img[head:head + panel, k * (panel + 12):k * (panel + 12) + panel]
        view = viz.fit_view(p, panel)
        log, i = p.scenario.log_trajectory, int(np.argmax(p.scenario.object_metadata.is_sdc))
        col, row = viz.world_to_pixel(view, log.x[i, 10], log.y[i, 10])
        c, r = _centroid(_sdc_mask(half))
        assert abs(c - col) < 4 and abs(r - row) < 4, (k, c, col, r, row)
    rc = viz.main(["synth-vs-real", "--real", str(official_file), "--count", "2",
                   "--out", str(tmp_path / "cli.png")])
    assert rc == 0 and (tmp_path / "cli.png").stat().st_size < 400_000
    assert viz.main(["synth-vs-real", "--real", str(tmp_path / "none*.tfrecord"),
                     "--out", str(tmp_path / "x.png")]) == 2
    assert "--real" in capsys.readouterr().err
