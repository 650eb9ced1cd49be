"""Offline rendering of scenarios and rollouts: PNG stills and animated GIFs.

Uses matplotlib's Agg canvas directly (no pyplot, no global backend switch, no
display, no network) and Pillow for GIFs.

Inputs are numpy arrays or the pytrees of `pidt.datatypes` (jax arrays are
pulled to the host):

- ``scenario``: a `datatypes.Scenario`, a `SimState` or a reader
  `ParsedScenario` (anything with ``log_trajectory``, ``object_metadata`` and
  ``roadgraph_points``, or with a ``scenario`` attribute holding one); one
  scenario, not a batch (see `take`).
- ``sim``: what was simulated, optional: a `RolloutOutput` (its final state's
  ``sim_trajectory``, its ``timesteps`` and its ``overlap``/``offroad``
  metrics), a `SimState` or a `datatypes.Trajectory` [O, T].
- ``sim_xy``: alternatively only the SDC's simulated positions [K, 2].
- ``overlap`` / ``offroad``: per-step flags [K] (SDC) or [K, O] (the SDC's
  column is used), overriding what ``sim`` provides.
- ``steps``: the log timesteps of those K entries; by default the last K log
  steps (K = 81 -> 10..90, the rollout convention; K = 91 -> 0..90).

Pixel convention (`View`, `world_to_pixel`): the image is ``height`` rows by
``width`` columns; ``(col, row) = world_to_pixel(view, x, y)`` are continuous
coordinates with (0, 0) the top-left corner of the top-left pixel, so the world
point lies in pixel ``image[int(row), int(col)]``; +x is right, +y is up.

`python -m pidt.viz synth-vs-real` (`render_comparison`) draws synthetic and
real scenes side by side for docs/data.md (docs/viz.md).

Colours (``COLORS``): lane centres light grey, road lines ochre, road edges
black, crosswalks green-grey hatching, stop signs red dots; vehicles blue,
pedestrians green, cyclists cyan, others brown; the SDC in ``SDC_COLOR`` (a
pink used by nothing else), its simulated path purple and its logged path
dashed grey (its logged box at t is a dashed outline); red crosses mark steps
where the SDC overlapped another object, orange squares steps where it was
off-road.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Callable, Optional, Sequence

import numpy as np

from pidt import datatypes as dt

INIT_STEPS = 11  # same as pidt.sim.state.INIT_STEPS (not imported: no jax work here)

SDC_COLOR = "#ff1493"  # reserved: nothing else is drawn in this colour
COLORS = {
    "background": "#ffffff",
    "lane": "#c8c8c8",
    "road_line": "#c9a227",
    "road_edge": "#222222",
    "crosswalk": "#7fa88f",
    "stop_sign": "#d62728",
    "speed_bump": "#a0522d",
    "other_map": "#e0e0e0",
    "vehicle": "#1f77b4",
    "pedestrian": "#2ca02c",
    "cyclist": "#17becf",
    "other": "#8c564b",
    "sim_path": "#6a3d9a",
    "log_path": "#666666",
    "overlap": "#e41a1c",
    "offroad": "#ff7f00",
    "text": "#000000",
}
_TYPE_COLOR = {dt.OBJECT_VEHICLE: "vehicle", dt.OBJECT_PEDESTRIAN: "pedestrian",
               dt.OBJECT_CYCLIST: "cyclist"}


# ---------------------------------------------------------------------------
# The view and its world -> pixel transform


@dataclasses.dataclass(frozen=True)
class View:
    """A north-up window of the world: centre, scale and image size."""

    center_x: float
    center_y: float
    meters_per_pixel: float
    width: int  # pixels (columns)
    height: int  # pixels (rows)

    @property
    def extent(self):
        """(xmin, xmax, ymin, ymax) in world metres."""
        hw = 0.5 * self.width * self.meters_per_pixel
        hh = 0.5 * self.height * self.meters_per_pixel
        return (self.center_x - hw, self.center_x + hw, self.center_y - hh, self.center_y + hh)


def world_to_pixel(view: View, x, y):
    """World metres -> (col, row) pixel coordinates (floats, arrays broadcast).

    (0, 0) is the top-left corner of the image; the point lies in pixel
    ``image[int(row), int(col)]``.
    """
    col = (np.asarray(x, np.float64) - view.center_x) / view.meters_per_pixel + 0.5 * view.width
    row = 0.5 * view.height - (np.asarray(y, np.float64) - view.center_y) / view.meters_per_pixel
    return col, row


def pixel_to_world(view: View, col, row):
    """Inverse of `world_to_pixel`."""
    x = (np.asarray(col, np.float64) - 0.5 * view.width) * view.meters_per_pixel + view.center_x
    y = (0.5 * view.height - np.asarray(row, np.float64)) * view.meters_per_pixel + view.center_y
    return x, y


# ---------------------------------------------------------------------------
# Input normalisation (everything to numpy)


def take(tree, i: int):
    """Scenario ``i`` of a batched pytree (Scenario, SimState, RolloutOutput, ...) as numpy."""
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a[i]), tree)


def _np(a):
    return np.asarray(a)


def _scenario_parts(scenario):
    if not hasattr(scenario, "log_trajectory") and hasattr(scenario, "scenario"):
        scenario = scenario.scenario  # ParsedScenario
    return scenario.log_trajectory, scenario.object_metadata, scenario.roadgraph_points


def _default_steps(k: int, num_log_steps: int):
    return np.arange(num_log_steps - k, num_log_steps)


@dataclasses.dataclass
class _Scene:
    """One scenario's drawing inputs, as numpy."""

    log: Any  # Trajectory [O, T]
    meta: Any
    rg: Any
    sdc: int
    traj: Any  # Trajectory [O, T] the boxes come from (sim if given, else log)
    sim_steps: Optional[np.ndarray]  # [K] log steps of the simulated SDC path
    sim_xy: Optional[np.ndarray]  # [K, 2]
    sim_valid: Optional[np.ndarray]  # [K]
    event_steps: Optional[np.ndarray]  # [K']
    overlap: Optional[np.ndarray]  # [K'] bool
    offroad: Optional[np.ndarray]  # [K'] bool

    @property
    def num_steps(self) -> int:
        return self.log.x.shape[-1]

    def sdc_pose(self, t: int):
        """SDC (x, y) at t from the drawn trajectory, else the nearest valid step."""
        for traj in (self.traj, self.log):
            valid = _np(traj.valid[self.sdc])
            if valid.any():
                idx = np.flatnonzero(valid)
                s = int(idx[np.argmin(np.abs(idx - t))])
                return float(traj.x[self.sdc, s]), float(traj.y[self.sdc, s])
        return 0.0, 0.0

    def event_at(self, t: int):
        out = []
        if self.event_steps is None:
            return out
        k = np.flatnonzero(self.event_steps == t)
        if k.size:
            if self.overlap is not None and self.overlap[k[0]]:
                out.append("OVERLAP")
            if self.offroad is not None and self.offroad[k[0]]:
                out.append("OFFROAD")
        return out

    def first_event_step(self):
        """First log step with an SDC overlap or off-road flag, or None."""
        if self.event_steps is None:
            return None
        bad = np.zeros(len(self.event_steps), bool)
        for f in (self.overlap, self.offroad):
            if f is not None:
                bad |= f
        return int(self.event_steps[np.argmax(bad)]) if bad.any() else None


def _flags(a, sdc):
    a = _np(a)
    if a.ndim == 2:
        a = a[:, sdc]
    return a.astype(bool) if a.dtype == bool else (a > 0)


def _scene(scenario, sim=None, sim_xy=None, overlap=None, offroad=None, steps=None) -> _Scene:
    log, meta, rg = (jax_free(p) for p in _scenario_parts(scenario))
    sdc = int(np.argmax(_np(meta.is_sdc)))
    T = log.x.shape[-1]
    traj, timesteps, mets = None, None, {}
    if sim is not None:
        if hasattr(sim, "final_state"):  # RolloutOutput
            traj = jax_free(sim.final_state.sim_trajectory)
            timesteps = _np(sim.timesteps).astype(int)
            mets = sim.metrics or {}
        elif hasattr(sim, "sim_trajectory"):  # SimState
            traj = jax_free(sim.sim_trajectory)
        else:  # Trajectory
            traj = jax_free(sim)

    def metric(name):
        m = mets.get(name)
        if m is None:
            return None
        value, valid = _np(m.value)[:, sdc], _np(m.valid)[:, sdc]
        return (value > 0) & valid

    overlap = _flags(overlap, sdc) if overlap is not None else metric("overlap")
    offroad = _flags(offroad, sdc) if offroad is not None else metric("offroad")
    if steps is not None:
        event_steps = _np(steps).astype(int)
    elif timesteps is not None:
        event_steps = timesteps
    else:
        k = len(overlap) if overlap is not None else len(offroad) if offroad is not None else 0
        event_steps = _default_steps(k, T) if k else None

    sim_steps = sim_valid = None
    if sim_xy is not None:
        sim_xy = _np(sim_xy).astype(np.float64).reshape(-1, 2)
        sim_steps = _np(steps).astype(int) if steps is not None else _default_steps(len(sim_xy), T)
        sim_valid = np.isfinite(sim_xy).all(-1)
    elif traj is not None:
        sim_steps = timesteps if timesteps is not None else _default_steps(T - INIT_STEPS + 1, T)
        sim_xy = np.stack([_np(traj.x)[sdc, sim_steps], _np(traj.y)[sdc, sim_steps]], -1)
        sim_valid = _np(traj.valid)[sdc, sim_steps]
    if event_steps is not None:
        n = len(event_steps)
        overlap = overlap[:n] if overlap is not None else None
        offroad = offroad[:n] if offroad is not None else None
    return _Scene(log=log, meta=meta, rg=rg, sdc=sdc, traj=traj if traj is not None else log,
                  sim_steps=sim_steps, sim_xy=sim_xy, sim_valid=sim_valid,
                  event_steps=event_steps, overlap=overlap, offroad=offroad)


def jax_free(tree):
    """A pytree with every leaf as a numpy array (no-op for numpy leaves)."""
    if dataclasses.is_dataclass(tree):
        return dataclasses.replace(tree, **{f.name: np.asarray(getattr(tree, f.name))
                                            for f in dataclasses.fields(tree)
                                            if hasattr(getattr(tree, f.name), "shape")})
    return tree


# ---------------------------------------------------------------------------
# Drawing


def _new_figure(view: View):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(view.width / dpi, view.height / dpi), dpi=dpi,
                 facecolor=COLORS["background"])
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    x0, x1, y0, y1 = view.extent
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("auto")
    ax.set_autoscale_on(False)
    return fig, canvas, ax


def _map_class(types):
    cls = np.full(types.shape, "other_map", dtype=object)
    cls[np.isin(types, dt.RG_LANE_TYPES)] = "lane"
    cls[np.isin(types, dt.RG_ROAD_LINE_TYPES)] = "road_line"
    cls[np.isin(types, dt.RG_ROAD_EDGE_TYPES)] = "road_edge"
    cls[types == dt.RG_CROSSWALK] = "crosswalk"
    cls[types == dt.RG_STOP_SIGN] = "stop_sign"
    cls[types == dt.RG_SPEED_BUMP] = "speed_bump"
    return cls


_MAP_STYLE = {  # class -> (linewidth in points, zorder)
    "other_map": (0.5, 1), "lane": (0.6, 2), "crosswalk": (0.8, 2.5),
    "speed_bump": (1.2, 2.5), "road_line": (0.8, 3), "road_edge": (1.2, 4),
}


def _draw_map(ax, rg, view: View, margin: float = 5.0):
    from matplotlib.collections import LineCollection

    x, y, types, ids, valid = (_np(rg.x), _np(rg.y), _np(rg.types), _np(rg.ids),
                               _np(rg.valid).astype(bool))
    x0, x1, y0, y1 = view.extent
    inside = valid & (x > x0 - margin) & (x < x1 + margin) & (y > y0 - margin) & (y < y1 + margin)
    cls = _map_class(types)
    # Segments between consecutive points of one polyline (same id and type).
    seg = (valid[:-1] & valid[1:] & (ids[:-1] == ids[1:]) & (types[:-1] == types[1:])
           & (inside[:-1] | inside[1:]))
    # Crosswalks and speed bumps are polygons: also close them.
    segs_a, segs_b, segs_cls = [np.flatnonzero(seg)], [np.flatnonzero(seg) + 1], [cls[:-1][seg]]
    poly = valid & inside & np.isin(types, (dt.RG_CROSSWALK, dt.RG_SPEED_BUMP))
    if poly.any():
        for pid in np.unique(ids[poly]):
            idx = np.flatnonzero(valid & (ids == pid))
            if len(idx) > 2:
                segs_a.append(idx[-1:])
                segs_b.append(idx[:1])
                segs_cls.append(cls[idx[:1]])
    a, b, c = np.concatenate(segs_a), np.concatenate(segs_b), np.concatenate(segs_cls)
    for name, (lw, z) in _MAP_STYLE.items():
        m = c == name
        if m.any():
            lines = np.stack([np.stack([x[a[m]], y[a[m]]], -1), np.stack([x[b[m]], y[b[m]]], -1)], 1)
            ax.add_collection(LineCollection(lines, colors=COLORS[name], linewidths=lw, zorder=z))
    stop = inside & (types == dt.RG_STOP_SIGN)
    if stop.any():
        ax.scatter(x[stop], y[stop], s=12, c=COLORS["stop_sign"], marker="o", zorder=4.5,
                   linewidths=0)


def _box_corners(x, y, yaw, length, width):
    """[..., 4, 2] corners of oriented boxes."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    dx = np.stack([hl, -hl, -hl, hl], -1)
    dy = np.stack([hw, hw, -hw, -hw], -1)
    cx = x[..., None] + c[..., None] * dx - s[..., None] * dy
    cy = y[..., None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([cx, cy], -1)


def _agent_arrays(scene: _Scene, t: int):
    tr = scene.traj
    t = int(np.clip(t, 0, scene.num_steps - 1))
    get = lambda f: _np(getattr(tr, f))[:, t].astype(np.float64)
    x, y, yaw, length, width = (get(f) for f in ("x", "y", "yaw", "length", "width"))
    valid = _np(tr.valid)[:, t].astype(bool) & (length > 0) & (width > 0)
    return x, y, yaw, length, width, valid


class _Artists:
    """The per-frame artists (agents, SDC, heading ticks, log ghost, label)."""

    def __init__(self, ax, scene: _Scene, view: View, show_label: bool, title: Optional[str]):
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.patches import Polygon

        self.scene, self.view, self.title = scene, view, title
        self.others = PolyCollection([], zorder=10, edgecolors="#000000", linewidths=0.4)
        self.ticks = LineCollection([], colors="#000000", linewidths=0.8, zorder=11)
        self.ghost = Polygon(np.zeros((4, 2)), closed=True, fill=False, linestyle="--",
                             edgecolor=COLORS["log_path"], linewidth=0.8, zorder=12)
        self.sdc = Polygon(np.zeros((4, 2)), closed=True, facecolor=SDC_COLOR,
                           edgecolor=SDC_COLOR, linewidth=0.5, zorder=20)
        self.sdc_tick = LineCollection([], colors="#000000", linewidths=1.2, zorder=20)
        self.label = ax.text(0.01, 0.99, "", transform=ax.transAxes, ha="left", va="top",
                             fontsize=7, color=COLORS["text"], zorder=30,
                             bbox=dict(facecolor="#ffffff", alpha=0.7, edgecolor="none", pad=1))
        self.label.set_visible(show_label)
        self.all = [self.others, self.ticks, self.ghost, self.sdc, self.sdc_tick, self.label]
        for a in self.all[:-1]:
            ax.add_artist(a) if isinstance(a, Polygon) else ax.add_collection(a)
        for a in (self.ghost, self.sdc):
            a.set_visible(False)

    def update(self, t: int):
        sc, i = self.scene, self.scene.sdc
        x, y, yaw, length, width, valid = _agent_arrays(sc, t)
        types = _np(sc.meta.object_types)
        corners = _box_corners(x, y, yaw, length, width)
        o = valid.copy()
        o[i] = False
        self.others.set_verts(list(corners[o]))
        self.others.set_facecolor([COLORS[_TYPE_COLOR.get(int(k), "other")] for k in types[o]])
        front = np.stack([x + 0.5 * length * np.cos(yaw), y + 0.5 * length * np.sin(yaw)], -1)
        self.ticks.set_segments(list(np.stack([np.stack([x, y], -1)[o], front[o]], 1)))
        self.sdc.set_visible(bool(valid[i]))
        self.sdc_tick.set_segments([])
        if valid[i]:
            self.sdc.set_xy(corners[i])
            # The SDC's heading tick starts at its front edge, so the box stays one colour.
            ahead = front[i] + 2.0 * np.array([np.cos(yaw[i]), np.sin(yaw[i])])
            self.sdc_tick.set_segments([np.stack([front[i], ahead])])
        log = sc.log
        t_c = int(np.clip(t, 0, sc.num_steps - 1))
        ghost = sc.traj is not log and bool(_np(log.valid)[i, t_c])
        self.ghost.set_visible(ghost)
        if ghost:
            g = lambda f: float(_np(getattr(log, f))[i, t_c])
            self.ghost.set_xy(_box_corners(*(np.array(g(f)) for f in
                                             ("x", "y", "yaw", "length", "width"))))
        parts = [self.title] if self.title else []
        parts.append(f"t={t}")
        parts += sc.event_at(t)
        self.label.set_text("  ".join(parts))


def _draw_paths(ax, scene: _Scene):
    i, log = scene.sdc, scene.log
    lv = _np(log.valid)[i].astype(bool)
    if lv.any():
        lx, ly = _np(log.x)[i].astype(float), _np(log.y)[i].astype(float)
        lx, ly = np.where(lv, lx, np.nan), np.where(lv, ly, np.nan)
        ax.plot(lx, ly, color=COLORS["log_path"], linestyle="--", linewidth=1.0, zorder=6)
    if scene.sim_xy is not None:
        sx = np.where(scene.sim_valid, scene.sim_xy[:, 0], np.nan)
        sy = np.where(scene.sim_valid, scene.sim_xy[:, 1], np.nan)
        ax.plot(sx, sy, color=COLORS["sim_path"], linewidth=1.4, zorder=7)
    # Event markers at the SDC's position at each flagged step.
    if scene.event_steps is None:
        return
    pos = {}
    if scene.sim_xy is not None:
        for s, p, v in zip(scene.sim_steps, scene.sim_xy, scene.sim_valid):
            if v:
                pos[int(s)] = p
    tr = scene.traj
    for name, flags, marker, size in (("overlap", scene.overlap, "x", 28),
                                      ("offroad", scene.offroad, "s", 14)):
        if flags is None or not flags.any():
            continue
        pts = []
        for s in scene.event_steps[flags]:
            s = int(s)
            if s in pos:
                pts.append(pos[s])
            elif 0 <= s < scene.num_steps and _np(tr.valid)[i, s]:
                pts.append((float(tr.x[i, s]), float(tr.y[i, s])))
        if pts:
            pts = np.asarray(pts)
            if marker == "x":
                ax.scatter(pts[:, 0], pts[:, 1], s=size, marker="x", c=COLORS[name],
                           linewidths=1.2, zorder=8)
            else:
                ax.scatter(pts[:, 0], pts[:, 1], s=size, marker="s", facecolors="none",
                           edgecolors=COLORS[name], linewidths=1.0, zorder=8)


def _rgb(canvas):
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def make_view(scenario, sim=None, t: Optional[int] = None, meters_per_pixel: float = 0.25,
              size=(400, 400), **sim_kwargs) -> View:
    """The view `render_png` would use: centred on the SDC at t."""
    scene = _scene(scenario, sim, **sim_kwargs)
    t = _default_t(scene, t)
    cx, cy = scene.sdc_pose(t)
    return View(cx, cy, float(meters_per_pixel), int(size[0]), int(size[1]))


def _default_t(scene: _Scene, t):
    if t is not None:
        return int(t)
    if scene.sim_steps is not None and scene.traj is not scene.log:
        return int(scene.sim_steps[-1])
    return INIT_STEPS - 1


def render_array(scenario, sim=None, *, sim_xy=None, overlap=None, offroad=None, steps=None,
                 t: Optional[int] = None, meters_per_pixel: float = 0.25, size=(400, 400),
                 view: Optional[View] = None, title: Optional[str] = None,
                 label: bool = True):
    """Renders one frame; returns (image uint8 [height, width, 3], View).

    t: log timestep of the agent boxes (default: the last simulated step when a
    simulated trajectory is given, else 10, the current step). The view is
    centred on the SDC at t (nearest valid step if invalid) unless `view` is given.
    """
    scene = _scene(scenario, sim, sim_xy=sim_xy, overlap=overlap, offroad=offroad, steps=steps)
    t = _default_t(scene, t)
    if view is None:
        cx, cy = scene.sdc_pose(t)
        view = View(cx, cy, float(meters_per_pixel), int(size[0]), int(size[1]))
    fig, canvas, ax = _new_figure(view)
    _draw_map(ax, scene.rg, view)
    _draw_paths(ax, scene)
    _Artists(ax, scene, view, label, title).update(t)
    canvas.draw()
    return _rgb(canvas), view


def render_png(path, scenario, sim=None, *, sim_xy=None, overlap=None, offroad=None, steps=None,
               t: Optional[int] = None, meters_per_pixel: float = 0.25, size=(400, 400),
               view: Optional[View] = None, title: Optional[str] = None,
               label: bool = True) -> View:
    """Writes a PNG of the scenario at log step t; returns the View (see `world_to_pixel`).

    See the module docstring for the accepted inputs; `size` is (width, height)
    in pixels, 400x400 at 0.25 m/px shows 100 m x 100 m around the SDC.
    """
    from PIL import Image

    img, view = render_array(scenario, sim, sim_xy=sim_xy, overlap=overlap, offroad=offroad,
                             steps=steps, t=t, meters_per_pixel=meters_per_pixel, size=size,
                             view=view, title=title, label=label)
    _makedirs_for(path)
    Image.fromarray(img).save(path, format="PNG")
    return view


def _makedirs_for(path):
    d = os.path.dirname(os.fspath(path))
    if d:
        os.makedirs(d, exist_ok=True)


def gif_view(scene_or_scenario, sim=None, frames=None, meters_per_pixel: Optional[float] = None,
             size=(256, 256), margin: float = 20.0, min_meters_per_pixel: float = 0.3,
             **sim_kwargs) -> View:
    """A fixed view for an animation: centred on the SDC's path over the frames.

    meters_per_pixel None fits the path (simulated and logged, plus `margin`
    metres) into the image, never finer than `min_meters_per_pixel`.
    """
    scene = (scene_or_scenario if isinstance(scene_or_scenario, _Scene)
             else _scene(scene_or_scenario, sim, **sim_kwargs))
    frames = _frames(scene, frames)
    pts = [np.array(scene.sdc_pose(int(t))) for t in frames]
    i, log = scene.sdc, scene.log
    lv = _np(log.valid)[i].astype(bool)
    in_frames = np.zeros_like(lv)
    in_frames[np.clip(frames, 0, scene.num_steps - 1)] = True
    if (lv & in_frames).any():
        pts += list(np.stack([_np(log.x)[i], _np(log.y)[i]], -1)[lv & in_frames])
    if scene.sim_xy is not None and scene.sim_valid.any():
        pts += list(scene.sim_xy[scene.sim_valid])
    pts = np.asarray(pts, np.float64)
    lo, hi = pts.min(0), pts.max(0)
    cx, cy = 0.5 * (lo + hi)
    if meters_per_pixel is None:
        span = hi - lo + 2 * margin
        meters_per_pixel = max(min_meters_per_pixel, span[0] / size[0], span[1] / size[1])
    return View(float(cx), float(cy), float(meters_per_pixel), int(size[0]), int(size[1]))


def _frames(scene: _Scene, frames=None, every: int = 1):
    if frames is not None:
        return np.asarray(frames, int)
    if scene.sim_steps is not None:
        base = scene.sim_steps
    elif scene.event_steps is not None:
        base = scene.event_steps
    else:
        base = np.arange(INIT_STEPS - 1, scene.num_steps)
    return np.asarray(base, int)[::max(1, int(every))]


def _hex(c):
    return [int(c[k:k + 2], 16) for k in (1, 3, 5)]


def _gif_frames(images, adaptive_colors: int = 96):
    """RGB frames -> palette frames sharing one palette.

    The palette holds the exact drawing colours and an adaptive palette of the
    first frame. Slot 255 is the SDC colour and only pixels drawn in (nearly)
    that colour get it, so no anti-aliased blend of other colours is turned
    into the SDC's highlight by the quantisation.
    """
    from PIL import Image

    sdc = np.array(_hex(SDC_COLOR), np.int32)
    is_sdc = lambda rgb: np.abs(np.asarray(rgb, np.int32) - sdc).sum(-1) < 40
    first = np.array(images[0])
    first[is_sdc(first)] = _hex(COLORS["background"])  # no pink cluster in the palette
    adaptive = Image.fromarray(first).quantize(colors=adaptive_colors,
                                               method=Image.Quantize.MEDIANCUT)
    adaptive = np.array(adaptive.getpalette()[:3 * adaptive_colors]).reshape(-1, 3)
    adaptive = adaptive[np.abs(adaptive - sdc).sum(-1) >= 100]
    flat = [v for c in COLORS.values() for v in _hex(c)]  # slot 0: the background
    flat += [int(v) for v in adaptive.reshape(-1)]
    flat = (flat + flat[:3] * 256)[:765]  # pad with background copies
    quant = Image.new("P", (1, 1))
    quant.putpalette(flat + flat[:3])  # slot 255 = background while matching colours
    full = flat + _hex(SDC_COLOR)
    out = []
    for im in images:
        idx = np.array(im.quantize(palette=quant, dither=Image.Dither.NONE))
        idx[idx == 255] = 0
        idx[is_sdc(im)] = 255
        frame = Image.fromarray(idx.astype(np.uint8), mode="P")
        frame.putpalette(full)
        out.append(frame)
    return out


def render_gif(path, scenario, sim=None, *, sim_xy=None, overlap=None, offroad=None, steps=None,
               frames=None, every: int = 2, meters_per_pixel: Optional[float] = None,
               size=(256, 256), view: Optional[View] = None, fps: float = 5.0,
               title: Optional[str] = None) -> View:
    """Writes an animated GIF, one frame per log step; returns the fixed View.

    frames: the log timesteps to draw (default: the simulated steps, else the
    event steps, else 10..90), subsampled by `every` (default 2: 41 frames for
    a 80-step rollout). The map and paths are drawn once and the agents blitted
    on top per frame; every frame carries a "t=..." label, so no two frames are
    identical (the GIF keeps exactly len(frames) frames).
    """
    from PIL import Image

    scene = _scene(scenario, sim, sim_xy=sim_xy, overlap=overlap, offroad=offroad, steps=steps)
    frames = _frames(scene, frames, every)
    if len(frames) == 0:
        raise ValueError("render_gif: no frames to draw")
    if view is None:
        view = gif_view(scene, frames=frames, meters_per_pixel=meters_per_pixel, size=size)
    fig, canvas, ax = _new_figure(view)
    _draw_map(ax, scene.rg, view)
    _draw_paths(ax, scene)
    arts = _Artists(ax, scene, view, True, title)
    for a in arts.all:
        a.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for t in frames:
        canvas.restore_region(background)
        arts.update(int(t))
        for a in arts.all:
            if a.get_visible():
                ax.draw_artist(a)
        images.append(Image.fromarray(_rgb(canvas)))
    frames_p = _gif_frames(images)
    _makedirs_for(path)
    frames_p[0].save(path, format="GIF", save_all=True, append_images=frames_p[1:],
                     duration=int(round(1000 / fps)), loop=0, optimize=True, disposal=1)
    return view


# ---------------------------------------------------------------------------
# Worst scenarios of an evaluation


_INPUT_KEYS = ("sim_xy", "overlap", "offroad", "steps")


def worst_indices(scores: Sequence[float], n: int, higher_is_worse: bool = True) -> list:
    """Indices of the n worst scores, worst first; NaN scores are never picked."""
    s = np.asarray(scores, np.float64).reshape(-1)
    ok = np.flatnonzero(~np.isnan(s))
    key = -s[ok] if higher_is_worse else s[ok]
    return [int(i) for i in ok[np.argsort(key, kind="stable")][:max(0, int(n))]]


def save_worst(out_dir, scores: Sequence[float], scene: Callable[[int], dict], n: int = 5, *,
               higher_is_worse: bool = True, names: Optional[Sequence[str]] = None,
               gif: bool = True, png_kwargs: Optional[dict] = None,
               gif_kwargs: Optional[dict] = None) -> list:
    """Renders the n worst scenarios of an evaluation to out_dir as PNG (+ GIF).

    scores: one number per scenario (higher is worse unless higher_is_worse=False;
      NaN never counts as worst).
    scene: ``scene(i) -> dict`` of the inputs for scenario i: ``scenario`` and
      optionally ``sim`` (usually a RolloutOutput), ``sim_xy``, ``overlap``,
      ``offroad``, ``steps`` (see the module docstring); with batched arrays,
      ``lambda i: dict(scenario=take(batch, i), sim=take(rollout_out, i))``.
      It is only called for the n chosen scenarios.
    names: optional per-scenario names (e.g. scenario ids) for the file names.
    png_kwargs / gif_kwargs: rendering options for `render_png` / `render_gif`
      (size, meters_per_pixel, t, every, fps, ...).

    Writes ``{rank:02d}_{name}.png`` (agents at the SDC's first overlap/off-road
    step, else its last simulated step, unless ``t`` is given), ``.gif`` and
    ``worst.json`` (rank, index, name, score, files); returns that list of dicts.
    The files are named relative to out_dir (worst.json's folder): a stage
    renders into a temporary folder that is then renamed, and the same
    scenarios must give the same worst.json.
    """
    os.makedirs(out_dir, exist_ok=True)
    out = []
    for rank, i in enumerate(worst_indices(scores, n, higher_is_worse)):
        name = str(names[i]) if names is not None else f"scenario{i}"
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
        inputs = dict(scene(i))
        scenario = inputs.pop("scenario")
        sim = inputs.pop("sim", None)
        unknown = set(inputs) - set(_INPUT_KEYS)
        if unknown:
            raise TypeError(f"save_worst: scene({i}) returned unknown keys {sorted(unknown)}; "
                            "rendering options go in png_kwargs / gif_kwargs")
        base = f"{rank:02d}_{safe}"
        stem = os.path.join(os.fspath(out_dir), base)
        score = float(np.asarray(scores, np.float64).reshape(-1)[i])
        pkw = dict(inputs, **(png_kwargs or {}))
        if pkw.get("t") is None:
            pkw["t"] = _scene(scenario, sim, **inputs).first_event_step()
        pkw.setdefault("title", f"#{rank} {name} score={score:.4g}")
        render_png(stem + ".png", scenario, sim, **pkw)
        entry = {"rank": rank, "index": i, "name": name,
                 "score": score if math.isfinite(score) else None, "png": base + ".png"}
        if gif:
            gkw = dict(inputs, **(gif_kwargs or {}))
            gkw.setdefault("title", f"#{rank} {name}")
            render_gif(stem + ".gif", scenario, sim, **gkw)
            entry["gif"] = base + ".gif"
        out.append(entry)
    with open(os.path.join(os.fspath(out_dir), "worst.json"), "w") as f:
        json.dump(out, f, indent=1)
    return out


# ---------------------------------------------------------------------------
# Synthetic vs real: a grid of scenes side by side


def fit_view(scenario, size: int = 240, margin: float = 25.0, min_extent: float = 70.0) -> View:
    """A square view around the SDC's logged path (all valid steps) plus `margin`."""
    scene = _scene(scenario)
    i, log = scene.sdc, scene.log
    v = _np(log.valid)[i].astype(bool)
    x, y = _np(log.x)[i][v].astype(float), _np(log.y)[i][v].astype(float)
    if not v.any():
        x, y = np.zeros(1), np.zeros(1)
    extent = max(x.max() - x.min(), y.max() - y.min()) + 2 * margin
    extent = max(extent, min_extent)
    return View(float((x.max() + x.min()) / 2), float((y.max() + y.min()) / 2),
                extent / size, size, size)


def _behaviour_label(scenario) -> str:
    """"turn 87 deg, stopped 31 %": the SDC's heading change from t = 10 to its
    last valid step and the share of its valid steps below 0.5 m/s."""
    scene = _scene(scenario)
    i, log = scene.sdc, scene.log
    v = _np(log.valid)[i].astype(bool)
    if not v.any():
        return ""
    yaw = _np(log.yaw)[i].astype(float)
    last = int(np.flatnonzero(v)[-1])
    turn = abs(math.degrees((yaw[last] - yaw[INIT_STEPS - 1] + math.pi) % (2 * math.pi) - math.pi))
    speed = np.hypot(_np(log.vel_x)[i], _np(log.vel_y)[i])[v]
    return f"turn {turn:.0f} deg, stopped {100 * np.mean(speed < 0.5):.0f}%"


def scene_panel(scenario, size: int = 240, title: Optional[str] = None) -> np.ndarray:
    """One panel: the map, the agents at t = 10 and the SDC's logged path from
    t = 10 on (purple), in a view fitted to that path."""
    scene = _scene(scenario)
    i, log = scene.sdc, scene.log
    steps = np.arange(INIT_STEPS - 1, scene.num_steps)
    xy = np.stack([_np(log.x)[i, steps], _np(log.y)[i, steps]], -1).astype(float)
    xy[~_np(log.valid)[i, steps].astype(bool)] = np.nan
    label = _behaviour_label(scenario)
    text = f"{title}  {label}" if title else label
    img, _ = render_array(scenario, sim_xy=xy, steps=steps, t=INIT_STEPS - 1,
                          view=fit_view(scenario, size), title=text, label=True)
    # The label's "t=10" is implied by the caption; keep the frame as drawn.
    return img


def render_comparison(path, left: Sequence, right: Sequence, *, columns: int = 3,
                      panel: int = 240, headers=("synthetic", "real WOMD"),
                      names: Optional[Sequence[Sequence[str]]] = None, colors: int = 64) -> str:
    """Writes a PNG: the `left` scenarios in a grid of `columns` on the left,
    the `right` ones on the right, a header over each; palette-quantised (the
    drawing colours exact, `colors` adaptive ones) to stay small.  Returns the path."""
    from PIL import Image, ImageDraw

    gap, head = 12, 22
    groups = []
    for k, scenarios in enumerate((left, right)):
        panels = [scene_panel(sc, panel, names[k][j] if names else None)
                  for j, sc in enumerate(scenarios)]
        rows = -(-len(panels) // columns)
        grid = np.full((rows * panel + (rows - 1) * 2, columns * panel + (columns - 1) * 2, 3),
                       200, np.uint8)
        for j, p in enumerate(panels):
            r, c = divmod(j, columns)
            grid[r * (panel + 2):r * (panel + 2) + panel, c * (panel + 2):c * (panel + 2) + panel] = p
        groups.append(grid)
    height = max(g.shape[0] for g in groups) + head
    width = sum(g.shape[1] for g in groups) + gap
    canvas = np.full((height, width, 3), 255, np.uint8)
    x = 0
    for g in groups:
        canvas[head:head + g.shape[0], x:x + g.shape[1]] = g
        x += g.shape[1] + gap
    img = Image.fromarray(canvas)
    draw = ImageDraw.Draw(img)
    x = 0
    for g, text in zip(groups, headers):
        draw.text((x + 4, 4), text, fill=(0, 0, 0))
        x += g.shape[1] + gap
    _makedirs_for(path)
    # The GIF palette: exact drawing colours, an adaptive rest, the SDC's pink kept.
    _gif_frames([img], adaptive_colors=colors)[0].save(path, format="PNG", optimize=True)
    return os.fspath(path)


def _synthetic_default(count: int):
    """The first `count` scenarios of the default validation split (params.yaml's
    `synth` section, or its defaults), generated in memory."""
    from pidt.config import Params, load_params
    from pidt.womd import parse_example, synth

    p = load_params("params.yaml").synth if os.path.exists("params.yaml") else Params().synth
    indices = synth.split_indices("validation", min(count, p.num_validation))
    return [parse_example(synth.generate(p.seed, i), f"synth:{p.seed}:{i}", k)
            for k, i in enumerate(indices)]


def _evenly(items: list, count: int) -> list:
    if len(items) <= count:
        return items
    return [items[int(round(k))] for k in np.linspace(0, len(items) - 1, count)]


def main(argv=None) -> int:
    """`python -m pidt.viz synth-vs-real`: the comparison grid of docs/data.md."""
    import argparse

    from pidt.womd import read_scenarios

    parser = argparse.ArgumentParser(prog="python -m pidt.viz", description=main.__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    cmp = sub.add_parser("synth-vs-real", help="12 synthetic and 12 real scenes side by side")
    here = os.path.dirname(os.path.abspath(__file__))
    repo = os.path.dirname(os.path.dirname(here))
    cmp.add_argument("--real", default=os.path.join(repo, "..", "shared", "data", "womd",
                                                    "*.tfrecord"),
                     help="glob of real WOMD tf.Example files (default: ../shared/data/womd)")
    cmp.add_argument("--synth", default=None,
                     help="glob of synthetic files (default: the default validation split, "
                          "generated in memory)")
    cmp.add_argument("--count", type=int, default=12, help="scenes per side")
    cmp.add_argument("--out", default=os.path.join(repo, "docs", "synth_vs_real.png"))
    args = parser.parse_args(argv)
    if args.count < 1:
        parser.error("--count must be >= 1")
    try:
        real = _evenly(list(read_scenarios(args.real)), args.count)
    except FileNotFoundError as e:
        print(f"pidt.viz synth-vs-real: --real: {e}", file=__import__("sys").stderr)
        return 2
    syn = (_evenly(list(read_scenarios(args.synth)), args.count) if args.synth
           else _synthetic_default(args.count))
    names = [[p.scenario_id[-6:] for p in syn], [p.scenario_id[-6:] for p in real]]
    out = render_comparison(args.out, syn, real, names=names)
    print(f"wrote {out} ({os.path.getsize(out) / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
