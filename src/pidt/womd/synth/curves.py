"""Dense planar polylines with exact headings: the geometry every map is built from.

A `Curve` is sampled about every `SPACING` metres (WOMD's roadgraph spacing);
its headings are exact (the analytic tangent of lines and arcs), not finite
differences, so lanes built from them give vehicles exact yaw.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

SPACING = 0.5  # m between samples (WOMD roadgraph spacing)


def unit(h):
    """Unit vector(s) of heading h: [..., 2]."""
    if np.ndim(h) == 0:
        return np.array((math.cos(h), math.sin(h)))
    h = np.asarray(h)
    out = np.empty(h.shape + (2,))
    out[..., 0], out[..., 1] = np.cos(h), np.sin(h)
    return out


def left(h):
    """Unit normal(s) to the left of heading h: [..., 2]."""
    if np.ndim(h) == 0:
        return np.array((-math.sin(h), math.cos(h)))
    h = np.asarray(h)
    out = np.empty(h.shape + (2,))
    out[..., 0], out[..., 1] = -np.sin(h), np.cos(h)
    return out


def wrap(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def solve2(c0, c1, rhs):
    """(a, b) with a * c0 + b * c1 = rhs for 2-vectors (Cramer's rule)."""
    det = c0[0] * c1[1] - c0[1] * c1[0]
    if abs(det) < 1e-12:
        raise np.linalg.LinAlgError("parallel lines")
    return ((rhs[0] * c1[1] - rhs[1] * c1[0]) / det, (c0[0] * rhs[1] - c0[1] * rhs[0]) / det)


@dataclasses.dataclass
class Curve:
    xy: np.ndarray  # [n, 2] float64
    h: np.ndarray  # [n] heading (unwrapped)

    @property
    def s(self):
        """[n] arc length of each sample."""
        seg = np.hypot(*np.diff(self.xy, axis=0).T)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self):
        return float(self.s[-1])

    def offset(self, d):
        """The curve shifted by d metres to its left (negative: right)."""
        return Curve(self.xy + d * left(self.h), self.h.copy())

    def reversed(self):
        return Curve(self.xy[::-1].copy(), self.h[::-1] + np.pi)

    def clip(self, s0, s1):
        s = self.s
        keep = (s >= s0 - 1e-9) & (s <= s1 + 1e-9)
        return Curve(self.xy[keep], self.h[keep])


def line(p0, h, length) -> Curve:
    n = max(2, int(math.ceil(length / SPACING)) + 1)
    t = np.arange(n) * (length / (n - 1))
    xy = np.empty((n, 2))
    xy[:, 0] = p0[0] + t * math.cos(h)
    xy[:, 1] = p0[1] + t * math.sin(h)
    return Curve(xy, np.full(n, float(h)))


def segment(p0, p1) -> Curve:
    """Straight line from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    return line(p0, math.atan2(d[1], d[0]), float(np.hypot(*d)))


def arc(p0, h0, radius, angle) -> Curve:
    """Arc from p0 with heading h0 turning by `angle` (positive = left)."""
    n = max(2, int(math.ceil(abs(angle) * radius / SPACING)) + 1)
    sign = 1.0 if angle > 0 else -1.0
    centre = np.asarray(p0, float) + sign * radius * left(h0)
    h = h0 + np.linspace(0.0, angle, n)
    xy = centre - sign * radius * left(h)
    return Curve(xy, h)


def join(*parts: Curve) -> Curve:
    """Concatenation (each part starts where the previous ends; headings unwrapped)."""
    out = [parts[0]]
    for p in parts[1:]:
        if p.xy.shape[0] < 2:
            continue
        last = out[-1]
        h = p.h + 2 * np.pi * np.round((last.h[-1] - p.h[0]) / (2 * np.pi))
        out.append(Curve(p.xy[1:], h[1:]))
    return Curve(np.concatenate([c.xy for c in out]), np.concatenate([c.h for c in out]))


def fillet(p_in, h_in, p_out, h_out, radius) -> Curve:
    """Line from p_in (heading h_in), an arc of `radius`, line to p_out (heading h_out)."""
    p_in, p_out = np.asarray(p_in, float), np.asarray(p_out, float)
    phi = float(wrap(h_out - h_in))
    if abs(phi) < 1e-6:
        return line(p_in, h_in, float(np.dot(p_out - p_in, unit(h_in))))
    u_in, u_out = unit(h_in), unit(h_out)
    # Intersection p_in + a u_in = p_out - b u_out.
    a, b = solve2(u_in, u_out, p_out - p_in)
    tangent = radius * math.tan(abs(phi) / 2)
    l1, l2 = a - tangent, b - tangent
    if l1 < -1e-6 or l2 < -1e-6:
        raise ValueError(f"fillet radius {radius:.1f} does not fit ({l1:.2f}, {l2:.2f})")
    start = p_in + max(l1, 0.0) * u_in
    parts = []
    if l1 > 1e-3:
        parts.append(line(p_in, h_in, l1))
    bend = arc(start, h_in, radius, phi)
    parts.append(bend)
    if l2 > 1e-3:
        parts.append(line(bend.xy[-1], h_in + phi, l2))
    return join(*parts)


def max_fillet_radius(p_in, h_in, p_out, h_out) -> float:
    """The largest radius `fillet` accepts for these two rays."""
    p_in, p_out = np.asarray(p_in, float), np.asarray(p_out, float)
    phi = float(wrap(h_out - h_in))
    a, b = solve2(unit(h_in), unit(h_out), p_out - p_in)
    return min(a, b) / math.tan(abs(phi) / 2)


def shifted(p0, h, length, shift) -> Curve:
    """Reverse curve from p0 along heading h: `length` ahead and `shift` to the
    left (negative: right), two tangent arcs of equal radius, same heading at
    both ends."""
    if abs(shift) < 0.02:
        return line(p0, h, length)
    beta = 2 * math.atan(abs(shift) / length)
    radius = length / (2 * math.sin(beta))
    sign = 1.0 if shift > 0 else -1.0
    first = arc(p0, h, radius, sign * beta)
    second = arc(first.xy[-1], h + sign * beta, radius, -sign * beta)
    out = join(first, second)
    out.xy[-1] = np.asarray(p0, float) + length * unit(h) + shift * left(h)  # exact end
    return out


def profile(origin, h, t0, t1, lateral) -> Curve:
    """Polyline along a straight axis (origin, heading h) from t0 to t1 with a
    lateral offset `lateral(t)` (a function of arrays, positive = left);
    headings from the sampled direction.  Used for kerbs with parking bays."""
    n = max(2, int(math.ceil(abs(t1 - t0) / SPACING)) + 1)
    t = np.linspace(t0, t1, n)
    xy = np.asarray(origin, float) + t[:, None] * unit(h) + lateral(t)[:, None] * left(h)
    d = np.diff(xy, axis=0)
    head = np.arctan2(d[:, 1], d[:, 0])
    head = np.concatenate([head, head[-1:]])
    return Curve(xy, np.unwrap(head))
