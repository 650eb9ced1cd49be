"""Maps without junctions: a curved two-way road and a freeway on-ramp merge.

These are the minority of WOMD scenes (most have a junction within 20 m of
some lane); the straight arterial lives in junctions.py, since real straight
roads have side streets.
"""

from __future__ import annotations

import math

import numpy as np

from pidt.womd.synth.curves import Curve, arc, join, line, unit
from pidt.womd.synth.maps import (BROKEN_WHITE, EDGE_BOUNDARY, EDGE_MEDIAN, LANE_FREEWAY,
                                  SOLID_WHITE, SOLID_YELLOW, Kerb, Lane, Map, add_road,
                                  set_neighbours)
from pidt.womd.synth.junctions import _section


def map_curved(rng) -> Map:
    """Straight, an arc of radius 60-250 m turning 30-90 degrees, straight."""
    m = Map("curved")
    radius = rng.uniform(60, 250)
    angle = rng.uniform(0.5, 1.6) * rng.choice([-1, 1])
    l1, l2 = rng.uniform(100, 160), rng.uniform(100, 160)
    ref = join(line((0.0, 0.0), 0.0, l1), arc((l1, 0.0), 0.0, radius, angle))
    ref = join(ref, line(ref.xy[-1], angle, l2))
    n = int(rng.integers(1, 3))
    width = rng.uniform(3.4, 3.8)
    shoulder = rng.uniform(0.2, 1.5)
    speed = min(rng.uniform(11, 20), math.sqrt(2.5 * (radius - 3 * width)))
    sec = _section(rng, n, n, width, shoulder, speed)
    add_road(m, ref, sec, straight=False)
    right, lft = sec.kerb_offset(True), sec.kerb_offset(False)
    m.add(EDGE_BOUNDARY, ref.offset(right))
    m.add(EDGE_BOUNDARY, ref.offset(lft).reversed())
    if shoulder > 0.3:
        m.add(SOLID_WHITE, ref.offset(right + shoulder))
        m.add(SOLID_WHITE, ref.offset(lft - shoulder).reversed())
    # Kerb stretches on the straight parts (road on the left of each).
    end = ref.xy[-1]
    m.kerbs += [Kerb(np.array([0.0, right]), 0.0, l1 - 5),
                Kerb(np.array([l1 - 5, lft]), np.pi, l1 - 5),
                Kerb(end - (l2 - 5) * unit(angle) + right * np.array([-math.sin(angle),
                                                                      math.cos(angle)]),
                     float(angle), l2 - 5),
                Kerb(end + lft * np.array([-math.sin(angle), math.cos(angle)]),
                     float(angle + np.pi), l2 - 5)]
    return m


def map_merge(rng) -> Map:
    """A freeway on-ramp: an auxiliary lane and a taper into the rightmost lane."""
    m = Map("merge")
    n = int(rng.integers(2, 4))
    width = rng.uniform(3.5, 3.8)
    half = rng.uniform(230, 260)
    speed = rng.uniform(22, 28)
    y_r = -(n - 0.5) * width  # rightmost main lane centre
    y_aux = -(n + 0.5) * width
    x_merge = rng.uniform(20, 80)
    taper = rng.uniform(50, 70)
    aux = rng.uniform(40, 80)
    x_aux = x_merge - taper - aux
    # Reverse curves for the taper (lateral shift = width over `taper`).
    beta = 2 * math.atan(width / taper)
    rad = taper / (2 * math.sin(beta))
    alpha = rng.uniform(0.12, 0.25)
    ramp_in = rng.uniform(120, 160)
    ramp_rad = 300.0
    p_aux = np.array([x_aux, y_aux])
    # Entry: straight at heading alpha, then an arc to heading 0 ending at p_aux.
    bend_start = p_aux - np.array([ramp_rad * math.sin(alpha), ramp_rad * (1 - math.cos(alpha))])
    start = bend_start - ramp_in * unit(alpha)
    ramp = join(line(start, alpha, ramp_in), arc(bend_start, alpha, ramp_rad, -alpha),
                line(p_aux, 0.0, aux))
    ramp = join(ramp, arc(ramp.xy[-1], 0.0, rad, beta))
    ramp = join(ramp, arc(ramp.xy[-1], beta, rad, -beta))
    ramp.xy[-1] = (x_merge, y_r)  # exact end on the main lane
    x0, x1 = -half, half
    main = []
    for k in range(n):
        y = -(k + 0.5) * width
        if k < n - 1:
            main.append(m.add_lane(Lane(line((x0, y), 0.0, x1 - x0), LANE_FREEWAY, speed, True)))
    up = m.add_lane(Lane(line((x0, y_r), 0.0, x_merge - x0), LANE_FREEWAY, speed, True))
    down = m.add_lane(Lane(line((x_merge, y_r), 0.0, x1 - x_merge), LANE_FREEWAY, speed, True))
    rlane = m.add_lane(Lane(ramp, LANE_FREEWAY, speed, False))
    m.lanes[rlane].rightmost = True
    m.connect(up, down)
    m.connect(rlane, down)
    # Lane-change neighbours: the full-length lanes and the split rightmost lane.
    set_neighbours(m, main)
    if main:
        m.lanes[main[-1]].rightmost = False
        m.lanes[main[-1]].right = up
        m.lanes[up].left = main[-1]
    m.lanes[up].rightmost = m.lanes[down].rightmost = True
    # Lines.
    m.add(SOLID_YELLOW, line((x0, 0.0), 0.0, x1 - x0))
    for k in range(1, n):
        m.add(BROKEN_WHITE, line((x0, -k * width), 0.0, x1 - x0))
    m.add(SOLID_WHITE, line((x0, -n * width), 0.0, x_aux - x0))
    m.add(BROKEN_WHITE, line((x_aux, -n * width), 0.0, x_merge - taper - x_aux))
    # Edges: median side, then the gore (main right edge, a blunt nose, back along the
    # ramp's left edge), then the ramp's right edge continuing as the main right edge.
    m.add(EDGE_MEDIAN, line((x1, 0.5), np.pi, x1 - x0))
    ramp_left = ramp.offset(width / 2)
    gap = -n * width - ramp_left.xy[:, 1]  # how far the ramp's left edge is below the main edge
    nose_i = int(np.nonzero(gap >= 1.2)[0].max())
    x_nose = ramp_left.xy[nose_i, 0]
    gore_main = line((x0, -n * width), 0.0, x_nose - x0)
    nose = line((x_nose, -n * width), -np.pi / 2, gap[nose_i])
    back = Curve(ramp_left.xy[:nose_i + 1], ramp_left.h[:nose_i + 1]).reversed()
    back.xy[0] = nose.xy[-1]
    m.add(EDGE_BOUNDARY, join(gore_main, nose, back))
    right = ramp.offset(-width / 2)
    right.xy[-1] = (x_merge, -n * width)
    m.add(EDGE_BOUNDARY, join(right, line((x_merge, -n * width), 0.0, x1 - x_merge)))
    return m
