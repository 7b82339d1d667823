"""The benchmark's numpy reference: the model of the bench's cases written as numpy array
operations over all robots, one Python iteration per control period (lock step).

It is what a careful numpy programmer would write instead of the compiled kernel, for the one
configuration the benchmark runs: the expert PID with error-domain smoothing on seeded random
flights (`sim.target.TGT_SINES`), one physics substep, no platform noise or latency, one rule
table shared by every robot. It keeps the online metrics the kernel keeps for the figures the
paper compares (cross-track deviation, distance, control jumps, rule switches). A test checks
that it follows the kernel's trajectories, so that the comparison is between two programs of
one model. Not used by the lab itself.

Written as fast as numpy allows (each choice measured on this model): every array is
allocated before the loop and every operation writes into one of them (`out=`, in-place
operators), so a period allocates nothing; masks enter arithmetic as 0/1 factors
(`np.copyto(where=)`, `np.where` and a masked `divide` cost 5-20 times a multiply); the two
PID channels and the two wheels are stacked so that one operation covers both; the rule
table's blend sums, over the rules, each rule's weight (row weight x column weight: separable
smoothsteps, as the bands cannot overlap, `sim.expert.check_band_widths`) times its gains,
in (6, N) arrays (fancy indexing of the four neighbours, or a matrix product, cost far more);
angles are wrapped by comparisons as the kernel does (`np.mod` costs as much as a sine) and
distances are sqrt(x^2 + y^2) (`np.hypot` costs far more).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim.engine import Case
from sim.target import TGT_SINES

TWO_PI = 2.0 * math.pi


class _Scratch:
    """Preallocated (n,) float buffers, handed out by name."""

    def __init__(self, n: int):
        self.n = n
        self.bufs: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        buf = self.bufs.get(name)
        if buf is None:
            buf = self.bufs[name] = np.zeros(self.n)
        return buf


def _wrap(a: np.ndarray, tmp: np.ndarray) -> None:
    """a, within (-3 pi, 3 pi], wrapped to (-pi, pi] in place: minus 2 pi where above pi,
    plus 2 pi where at or below -pi (sim.expert.wrap_angle's branches)."""
    np.greater(a, math.pi, out=tmp, casting="unsafe")
    tmp *= TWO_PI
    a -= tmp
    np.less_equal(a, -math.pi, out=tmp, casting="unsafe")
    tmp *= TWO_PI
    a += tmp


def _hypot(a: np.ndarray, b: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    np.multiply(a, a, out=out)
    np.multiply(b, b, out=tmp)
    out += tmp
    np.sqrt(out, out=out)


class _Axis:
    """One axis of the rule table (distance or |bearing|): the hard match (the interval's
    index, as sim.expert.interval_index) and the weights of its intervals: the smoothstep
    s_m of each threshold's band (0 below, 1 above), weight of interval r = s_(r-1) - s_r."""

    def __init__(self, thresholds: np.ndarray, above: np.ndarray, half: float, n: int):
        if not half > 0.0:
            raise ValueError("the numpy reference runs the bench's configuration only")
        self.thr = [float(t) for t in thresholds]
        self.above = [bool(a) for a in above]
        m = len(self.thr)
        self.lower = np.array([[t - half] for t in self.thr])
        self.inv_width = 1.0 / (2.0 * half)
        self.hard = np.zeros(n)
        self.hit = np.zeros(n)
        self.steps = np.zeros((m + 2, n))  # 1, s_0 .. s_(m-1), 0
        self.steps[0] = 1.0
        self.z = self.steps[1:-1]
        self.tmp = np.zeros((m, n))
        self.weights = np.zeros((m + 1, n))

    def match(self, x: np.ndarray) -> None:
        hard, hit = self.hard, self.hit
        hard.fill(0.0)
        for t, up in zip(self.thr, self.above, strict=True):
            (np.greater_equal if up else np.greater)(x, t, out=hit, casting="unsafe")
            hard += hit
        z, tmp = self.z, self.tmp
        np.subtract(x, self.lower, out=tmp)
        tmp *= self.inv_width
        np.clip(tmp, 0.0, 1.0, out=tmp)
        np.multiply(tmp, -2.0, out=z)  # z^2 (3 - 2 z)
        z += 3.0
        z *= tmp
        z *= tmp
        np.subtract(self.steps[:-1], self.steps[1:], out=self.weights)


def _check(cases: Sequence[Case]) -> None:
    c0 = cases[0]
    table, sm, v = c0.controller.table, c0.controller.smoothing, c0.vehicle
    for c in cases:
        if (c.target.kind != TGT_SINES or c.controller.table is not table or c.substeps != 1
                or c.controller.smoothing != sm or c.vehicle != v):  # fmt: skip
            raise ValueError("the numpy reference runs the bench's configuration only")


def _two_sines(
    tp: np.ndarray, base: int, first: int, t: float, out: np.ndarray, a: np.ndarray, b: np.ndarray
) -> None:
    """out = tp[base] + A1 sin(w1 t + p1) + A2 sin(w2 t + p2), the amplitude, rate and phase
    of the two sines in tp[first : first + 6] (a, b: scratch)."""
    for scratch, k in ((a, first), (b, first + 3)):
        np.multiply(tp[k + 1], t, out=scratch)
        scratch += tp[k + 2]
        np.sin(scratch, out=scratch)
        scratch *= tp[k]
    np.add(tp[base], a, out=out)
    out += b


def run(cases: Sequence[Case], n_steps: int) -> dict[str, np.ndarray]:
    """Step the cases n_steps periods; return the final pose and the metric accumulators."""
    _check(cases)
    c0 = cases[0]
    table, sm, v = c0.controller.table, c0.controller.smoothing, c0.vehicle
    n = len(cases)
    tp = np.ascontiguousarray(np.array([c.target.params for c in cases]).T)
    dt = c0.dt_s
    alpha_d = dt / (c0.controller.derivative_tau_s + dt)
    lag = 1.0 - math.exp(-dt / v.wheel_tau_s)
    max_dw = v.wheel_accel_max_rad_s2 * dt
    lim = np.array([[v.speed_max_m_s], [v.turn_rate_max_rad_s]]) / v.command_scale
    neg_lim = -lim
    twist_max = np.array([[v.speed_max_m_s], [v.turn_rate_max_rad_s]])
    neg_twist_max = -twist_max
    dist = _Axis(table.distance_thresholds_m, table.distance_above, sm.distance_band_m / 2.0, n)
    ang = _Axis(table.angle_thresholds_rad, table.angle_above,
                math.radians(sm.angle_band_deg) / 2.0, n)  # fmt: skip
    n_rows, n_cols = table.gains.shape[:2]
    # the gains as (6, rule) columns: kp_l, kp_a, ki_l, ki_a, kd_l, kd_a (term-major, linear
    # first; GAIN_NAMES' order is kp_a, ki_a, kd_a, kp_l, ki_l, kd_l)
    gains = np.ascontiguousarray(table.gains.reshape(-1, 6)[:, [3, 0, 4, 1, 5, 2]].T)
    columns = [(r, col, gains[:, r * n_cols + col : r * n_cols + col + 1])
               for r in range(n_rows) for col in range(n_cols)]  # fmt: skip
    gt = np.zeros((6, n))  # rows kp (l, a), ki (l, a), kd (l, a)
    gterm = np.zeros((6, n))
    kp, ki, kd = gt[0:2], gt[2:4], gt[4:6]
    # state
    x, y, yaw = np.zeros(n), np.zeros(n), np.zeros(n)
    wheel = np.zeros((2, n))  # right, left
    e, e_prev, integ, df = (np.zeros((2, n)) for _ in range(4))  # linear, angular
    u, u_prev = np.zeros((2, n)), np.zeros((2, n))
    rule, rule_prev = np.zeros(n), np.full(n, -1.0)
    hx, hy = np.ones(n), np.zeros(n)
    ptx, pty = np.zeros(n), np.zeros(n)
    sum_cross, max_cross, sum_dist, switches = (np.zeros(n) for _ in range(4))
    jump = np.zeros((2, n))
    last_out = np.full(n, -1.0)
    head_step = c0.metrics.heading_speed_min_m_s * dt
    tol = c0.metrics.tolerance_m
    # scratch, allocated once
    s = _Scratch(n)
    tx, ty, a, b, c, md = s["tx"], s["ty"], s["a"], s["b"], s["c"], s["md"]
    de, p, trial, term, total, hold, flag2 = (np.zeros((2, n)) for _ in range(7))
    twist, wset, wnew = np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n))
    e_l, e_a = e[0], e[1]
    for k in range(n_steps):
        t = k * dt
        # the UAV: two sines per axis
        _two_sines(tp, 0, 2, t, tx, a, b)
        _two_sines(tp, 1, 8, t, ty, a, b)
        # errors
        np.subtract(tx, x, out=a)
        np.subtract(ty, y, out=b)
        _hypot(a, b, e_l, c)
        np.arctan2(b, a, out=e_a)
        e_a -= yaw
        _wrap(e_a, c)
        # the rule table: hard match, and the error-domain blend of its gains
        dist.match(e_l)
        np.abs(e_a, out=a)
        ang.match(a)
        np.multiply(dist.hard, n_cols, out=rule)
        rule += ang.hard
        gt.fill(0.0)  # sum over the rules of (row weight x column weight) x their gains
        for r, col, rule_gains in columns:
            np.multiply(dist.weights[r], ang.weights[col], out=a)
            np.multiply(rule_gains, a, out=gterm)
            gt += gterm
        # the two PID channels at once
        np.subtract(e, e_prev, out=de)
        _wrap(de[1], c)
        if k > 0:
            de /= dt
            de -= df
            de *= alpha_d
            df += de
        np.multiply(kp, e, out=p)
        np.multiply(ki, e, out=trial)
        trial *= dt
        trial += integ
        np.multiply(kd, df, out=term)  # the D term
        np.add(p, trial, out=total)
        total += term
        # anti-windup: no increment that pushes the output further out (hold = 1)
        np.greater(total, lim, out=hold, casting="unsafe")
        np.greater(e, 0.0, out=flag2, casting="unsafe")
        hold *= flag2
        np.less(total, neg_lim, out=flag2, casting="unsafe")
        np.less(e, 0.0, out=total, casting="unsafe")
        flag2 *= total
        hold += flag2
        np.subtract(integ, trial, out=total)  # trial + hold (integ - trial)
        total *= hold
        trial += total
        np.clip(trial, neg_lim, lim, out=integ)
        np.add(p, integ, out=u)
        u += term
        np.clip(u, neg_lim, lim, out=u)
        # online metrics, on the pose before this period's motion
        if k > 0:  # the UAV's forward axis follows its motion when it moved enough
            np.subtract(tx, ptx, out=a)
            np.subtract(ty, pty, out=b)
            _hypot(a, b, md, c)
            np.greater(md, head_step, out=c, casting="unsafe")  # moved
            np.maximum(md, head_step, out=md)  # (no division by zero where it did not)
            a /= md
            a -= hx
            a *= c
            hx += a
            b /= md
            b -= hy
            b *= c
            hy += b
        np.subtract(x, tx, out=a)
        np.subtract(y, ty, out=b)
        _hypot(a, b, md, c)
        sum_dist += md
        np.greater(md, tol, out=c, casting="unsafe")  # last_out = t where outside
        np.subtract(t, last_out, out=md)
        md *= c
        last_out += md
        a *= hy
        b *= hx
        a -= b
        np.abs(a, out=a)
        sum_cross += a
        np.maximum(max_cross, a, out=max_cross)
        if k > 0:
            np.subtract(u, u_prev, out=de)
            np.abs(de, out=de)
            np.maximum(jump, de, out=jump)
            np.not_equal(rule, rule_prev, out=c, casting="unsafe")
            switches += c
        np.copyto(ptx, tx)
        np.copyto(pty, ty)
        np.copyto(e_prev, e)
        np.copyto(u_prev, u)
        np.copyto(rule_prev, rule)
        # the driver: limited twist, wheel set points scaled together, wheel loops, pose
        np.multiply(u, v.command_scale, out=twist)
        np.clip(twist, neg_twist_max, twist_max, out=twist)
        np.multiply(twist[1], 0.5 * v.track_m, out=a)
        np.add(twist[0], a, out=wset[0])
        np.subtract(twist[0], a, out=wset[1])
        wset /= v.wheel_radius_m
        np.abs(wset, out=wnew)
        np.maximum(wnew[0], wnew[1], out=a)  # the faster wheel; scale both by limit / it
        np.maximum(a, v.wheel_speed_max_rad_s, out=a)
        np.divide(v.wheel_speed_max_rad_s, a, out=a)
        wset *= a
        wset -= wheel
        wset *= lag
        np.clip(wset, -max_dw, max_dw, out=wset)
        np.add(wheel, wset, out=wnew)
        # mean wheel speeds over the period (wheel + wnew) / 2, then the wheels move on
        wheel += wnew
        wheel *= 0.5
        speed, omega = s["speed"], s["omega"]
        np.add(wheel[0], wheel[1], out=speed)
        speed *= 0.5 * v.wheel_radius_m
        np.subtract(wheel[0], wheel[1], out=omega)
        omega *= v.wheel_radius_m / v.track_m
        np.copyto(wheel, wnew)
        half, sinc = s["half"], s["sinc"]
        np.multiply(omega, 0.5 * dt, out=half)
        # sin(half) / half, 1 where |half| < 1e-9
        np.abs(half, out=a)
        np.less(a, 1e-9, out=c, casting="unsafe")
        np.add(half, c, out=b)  # a denominator that is 1 + half there
        np.sin(half, out=sinc)
        sinc /= b
        np.subtract(1.0, sinc, out=a)
        a *= c
        sinc += a
        sinc *= speed
        sinc *= dt  # the step along the chord
        np.add(yaw, half, out=a)
        np.cos(a, out=b)
        b *= sinc
        x += b
        np.sin(a, out=b)
        b *= sinc
        y += b
        np.multiply(omega, dt, out=a)
        yaw += a
        _wrap(yaw, c)
    return {"x": x, "y": y, "yaw": yaw, "average_deviation_m": sum_cross / n_steps,
            "peak_deviation_m": max_cross, "rule_switches": switches,
            "max_jump_linear": jump[0], "max_jump_angular": jump[1]}  # fmt: skip
