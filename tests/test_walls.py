"""Wall contact at joints and corners, and the Cundall–Strack sliding reset.

A wall is a segment with rounded ends, so a disc over the joint of two walls meets both.
Each case below has one right answer: the force of the face (or faces) the disc touches,
F = k_n δ n, and no force from the end point they share.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import contact, engine, materials
from silojax.silo import geometry as silo

KN = 1e4
R = 5e-3


def wall_forces(walls, centres, wall_on=None):
    """Forces (F_x, F_y) in N on one disc at rest (no gravity) placed at each of ``centres``
    [N, 2] in turn (a vmap), from ``walls``, and which walls it touches there."""
    law = materials.make_law(KN, model="frictionless")
    centres = np.atleast_2d(np.asarray(centres, float))
    scene, params, st = build(centres[:1], R, walls=walls, pw=law, allow_overlap=True)
    if wall_on is not None:
        params = params.replace(wall_on=jnp.asarray(wall_on))
    dyn = engine.DEMDynamics(scene, params, st)

    def one(c):
        q = st.particles.integ.q.at[0, :2].set(c)
        f, _, aux = dyn.force(q, st.particles.integ.u, (st.contacts.hist_pp, st.contacts.hist_pw))
        return f[0, :2], aux.wall["touch"][0]

    f, touch = jax.vmap(one)(jnp.asarray(centres))
    return np.asarray(f), np.asarray(touch)


def wall_force(walls, centre, wall_on=None):
    f, touch = wall_forces(walls, [centre], wall_on)
    return f[0], touch[0]


def face_force(a, b, centre):
    """k_n δ n of the infinite line through a→b, on the side of ``centre``."""
    a, b, c = (np.asarray(v, float) for v in (a, b, centre))
    e = (b - a) / np.linalg.norm(b - a)
    n = np.array([-e[1], e[0]])
    d = float((c - a) @ n)
    n = n if d > 0 else -n
    return KN * (R - abs(d)) * n


def test_disc_on_a_collinear_joint_feels_one_contact():
    walls = [((-0.05, 0.0), (0.0, 0.0)), ((0.0, 0.0), (0.05, 0.0))]
    f, touch = wall_force(walls, (0.0, R - 1e-5))
    np.testing.assert_allclose(f, [0.0, KN * 1e-5], rtol=1e-9, atol=1e-15)
    assert touch.sum() == 1


@pytest.mark.parametrize("dx", [1e-4, -1e-4, 1e-9, R / 2])
def test_disc_beside_a_collinear_joint_feels_no_sideways_force(dx):
    walls = [((-0.05, 0.0), (0.0, 0.0)), ((0.0, 0.0), (0.05, 0.0))]
    f, _ = wall_force(walls, (dx, R - 1e-5))
    np.testing.assert_allclose(f, [0.0, KN * 1e-5], rtol=1e-9, atol=1e-15)


def test_joint_of_three_collinear_walls_and_reversed_direction():
    # b→a orientation on the middle wall, and a third wall meeting at the same point
    walls = [((-0.05, 0.0), (0.0, 0.0)), ((0.05, 0.0), (0.0, 0.0)), ((0.0, 0.0), (0.0, -0.05))]
    f, touch = wall_force(walls, (0.0, R - 1e-5))
    np.testing.assert_allclose(f, [0.0, KN * 1e-5], rtol=1e-9, atol=1e-15)
    assert touch.sum() == 1


def every_contact(walls, c):
    """The sum of k_n δ n over every wall the disc at ``c`` overlaps, ends included, and
    whether one of them is an end contact."""
    F, end = np.zeros(2), False
    for a, b in walls:
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = float((c - a) @ (b - a)) / float((b - a) @ (b - a))
        p = a + min(max(t, 0.0), 1.0) * (b - a)
        d = np.linalg.norm(c - p)
        if d < R:
            F, end = F + KN * (R - d) * (c - p) / d, end or not 0 < t < 1
    return F, end


def nearest_contact(walls, c):
    """k_n δ n of the nearest point of all the walls: the one contact outside a convex corner."""
    best = None
    for a, b in walls:
        a, b = np.asarray(a, float), np.asarray(b, float)
        t = min(max(float((c - a) @ (b - a)) / float((b - a) @ (b - a)), 0.0), 1.0)
        p = a + t * (b - a)
        if best is None or np.linalg.norm(c - p) < np.linalg.norm(c - best):
            best = p
    d = np.linalg.norm(c - best)
    return KN * (R - d) * (c - best) / d if d < R else np.zeros(2)


def around(corner, inside):
    """Disc centres on a grid of 2.4 R around ``corner`` for which ``inside(points)`` holds."""
    g = np.linspace(-1.2 * R, 1.2 * R, 60)  # even: no centre exactly on a corner's perpendicular
    pts = corner + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return pts[inside(pts)]


def inside_silo(walls):
    """Centres inside the silo (left of each wall's direction), at least 0.05 R from every wall."""
    def keep(pts):
        ok = np.ones(len(pts), bool)
        for a, b in walls:
            e = (np.asarray(b) - a) / np.linalg.norm(np.asarray(b) - a)
            ok &= (pts - a) @ np.array([-e[1], e[0]]) > 0.05 * R
        return ok
    return keep


def check_concave(walls, corner):
    """Inside a concave corner every contact stays, the end cap's included (the disc overlaps
    both walls' solid), so the force is the plain sum over the walls the disc overlaps."""
    pts = around(corner, inside_silo(walls))
    f, _ = wall_forces(walls, pts)
    ends = 0
    for i, c in enumerate(pts):
        want, end = every_contact(walls, c)
        np.testing.assert_allclose(f[i], want, rtol=1e-9, atol=1e-9, err_msg=f"disc at {c}")  # up to 50 N
        ends += end
    assert ends > 0  # the grid reaches discs an end cap touches


@pytest.mark.parametrize("alpha", [5.0, 60.0])
def test_hopper_gate_corner_keeps_every_contact(alpha):
    a, b = (np.asarray(v) for v in silo.silo_walls(0.2, 0.5, alpha, 0.03))
    check_concave(list(zip(a, b)), b[1])  # the left hopper meets the gate


@pytest.mark.parametrize("alpha", [30.0])
def test_vertical_hopper_corner_keeps_every_contact(alpha):
    a, b = (np.asarray(v) for v in silo.silo_walls(0.2, 0.5, alpha, 0.03))
    check_concave(list(zip(a, b)), a[1])  # the left vertical wall meets the left hopper


@pytest.mark.parametrize("alpha", [5.0, 60.0])
def test_force_is_continuous_through_the_hopper_gate_corner(alpha):
    """A disc slid along the gate into the corner and up the hopper: no step in the force
    bigger than the change of k_n δ over one step of the path (no contact switches on or off
    with a finite overlap)."""
    a, b = (np.asarray(v) for v in silo.silo_walls(0.2, 0.5, alpha, 0.03))
    walls = list(zip(a, b))
    corner, up = b[1], (a[1] - b[1]) / np.linalg.norm(a[1] - b[1])
    n_h = np.array([up[1], -up[0]])
    n_h = n_h if n_h[1] > 0 else -n_h
    h = R - 2e-4  # 4 % overlap with whichever face the disc rests on
    path = [corner + np.array([x, h]) for x in np.linspace(2 * R, 0.0, 400)]
    path += [corner + s_ * up + h * n_h for s_ in np.linspace(0.0, 2 * R, 400)]
    f, _ = wall_forces(walls, np.array(path))
    step = np.linalg.norm(np.diff(f, axis=0), axis=1)
    ds = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)
    assert np.all(step <= 3 * KN * ds + 1e-9), (step.max(), (KN * ds).max())


def test_outside_a_convex_corner_one_contact_with_the_nearest_point():
    """A roof (two walls meeting at a ridge) seen from above: the disc meets the nearest point
    of the roof once — a face, or the ridge itself — never a face and the other wall's end."""
    s20 = math.tan(math.radians(20.0))
    walls = [((-0.05, -0.05 * s20), (0.0, 0.0)), ((0.0, 0.0), (0.05, -0.05 * s20))]
    above = lambda p: p[:, 1] > np.abs(p[:, 0]) * -s20 + 0.05 * R  # noqa: E731
    pts = around(np.zeros(2), above)
    f, touch = wall_forces(walls, pts)
    both = 0
    for i, c in enumerate(pts):
        np.testing.assert_allclose(f[i], nearest_contact(walls, c), rtol=1e-9, atol=1e-9, err_msg=f"disc at {c}")
        assert touch[i].sum() <= 1
        both += every_contact(walls, c)[1] and all(
            np.linalg.norm(c - np.asarray(p)) < R for p in [(0.0, 0.0)])
    assert both > 0  # the grid reaches discs the ridge touches


def test_open_gate_leaves_the_hopper_end_a_free_edge():
    a, b = (np.asarray(v) for v in silo.silo_walls(0.2, 0.5, 30.0, 0.03))
    walls = list(zip(a, b))
    tip = b[1]
    c = tip + np.array([0.3 * R, -0.5 * R])  # below the hopper's lower end, in the open outlet
    f, touch = wall_force(walls, c, wall_on=[True, True, False, True, True])
    d = c - tip
    want = KN * (R - np.linalg.norm(d)) * d / np.linalg.norm(d)
    np.testing.assert_allclose(f, want, rtol=1e-9, atol=1e-12)
    assert touch.tolist() == [False, True, False, False, False]


def test_wall_joints_of_the_silo():
    a, b = silo.silo_walls(0.2, 0.5, 30.0, 0.03)
    j = engine.wall_joints(np.asarray(a), np.asarray(b))
    assert sorted(j) == sorted([(0, 1, 1, 0), (1, 0, 0, 1), (1, 1, 2, 0), (2, 0, 1, 1),
                                (2, 1, 3, 0), (3, 0, 2, 1), (3, 1, 4, 0), (4, 0, 3, 1)])
    assert engine.wall_joints([[0, 0], [2, 0]], [[1, 0], [3, 0]]) == ()  # apart: nothing compiled


# ------------------------------------------------------------------- Cundall–Strack
def _slide_loop(kt, eta_t, mu, fn, v, dt, steps):
    xi = jnp.zeros(())
    out = []
    for vt in v:
        ft, xi = contact.tangential_force("cundall-strack", xi, jnp.asarray(vt), jnp.asarray(fn),
                                          kt, eta_t, mu, dt)
        out.append((float(ft), float(xi)))
    return np.array(out)


def test_cundall_strack_spring_resets_when_sliding_and_unloads_elastically():
    """Push past Coulomb, then reverse: the force unloads along −k_t with slope k_t and
    leaves the cap on the other side after a slip of 2 μ F_n / k_t (an elastic–plastic loop).
    Without the reset the spring would keep the whole displacement and the force would stay
    on the cap for as long again after the reversal."""
    kt, mu, fn, dt, speed = 1e3, 0.5, 1.0, 1e-4, 1e-2
    cap = mu * fn
    n_fwd, n_back = 1000, 300  # 1e-3 m forward: past the elastic limit cap / k_t = 5e-4 m
    v = np.r_[np.full(n_fwd, speed), np.full(n_back * 4, -speed)]
    got = _slide_loop(kt, 0.0, mu, fn, v, dt, len(v))
    disp = np.cumsum(v * dt)
    # analytic loop: loading ft = −k_t x until the cap; unloading from −cap with slope k_t
    x_rev = disp[n_fwd - 1]
    want = np.where(disp[:n_fwd] * kt < cap, -kt * disp[:n_fwd], -cap)
    back = np.clip(-cap + kt * (x_rev - disp[n_fwd:]), -cap, cap)
    np.testing.assert_allclose(got[:, 0], np.r_[want, back], atol=1e-9)
    # it does leave the cap on the other side, at a slip of 2 cap / k_t after the reversal
    leaves = np.flatnonzero(back >= cap - 1e-12)[0]
    assert abs((x_rev - disp[n_fwd + leaves]) - 2 * cap / kt) <= speed * dt + 1e-12
    assert got[n_fwd + leaves + 5, 0] == pytest.approx(cap)
    # while sliding the spring stores only what the cap allows
    np.testing.assert_allclose(np.abs(got[n_fwd - 10: n_fwd, 1]), cap / kt, rtol=1e-12)


def test_cundall_strack_reset_with_tangential_dashpot():
    """With η_t > 0 the rescaled spring makes −k_t ξ − η_t v_t equal the capped force."""
    kt, eta_t, mu, fn, dt, speed = 1e3, 2.0, 0.5, 1.0, 1e-4, 1e-2
    v = np.r_[np.full(1000, speed), np.full(1200, -speed)]
    got = _slide_loop(kt, eta_t, mu, fn, v, dt, len(v))
    ft, xi = got[:, 0], got[:, 1]
    sliding = np.abs(np.abs(ft) - mu * fn) < 1e-12
    assert sliding[:1000].any() and sliding[1000:].any()
    np.testing.assert_allclose((-kt * xi - eta_t * v)[sliding], ft[sliding], atol=1e-12)
    # just after the reversal the force steps by 2 η_t v (the dashpot) and then unloads at k_t
    assert ft[1000] - ft[999] == pytest.approx(2 * eta_t * speed + kt * speed * dt, rel=1e-9)


def test_a_wall_without_sensor_bins_adds_to_no_other_walls_bins():
    """The wall-bin sums keep each wall's force to its own bins: a disc pressing on a floor
    with no bins (``wall_bins`` 0: not sensed) adds nothing to the side walls' bins (the
    bins of all walls are one row, and a 0-bin wall's contacts once fell into the bin before
    its own), while the same floor with one bin reads the disc's k_n δ."""
    delta = 1e-4
    walls = (((-0.02, 0.05), (-0.02, 0.0)), ((-0.02, 0.0), (0.02, 0.0)), ((0.02, 0.0), (0.02, 0.05)))
    law = materials.make_law(KN, model="frictionless")
    for bins, want in (((2, 0, 2), np.zeros(4)), ((2, 1, 2), None)):
        scene, params, st = build([(0.0, R - delta)], R, walls=walls, bins=bins, pw=law, allow_overlap=True)
        _, _, aux = engine.DEMDynamics(scene, params, st).force(st.particles.integ.q, st.particles.integ.u,
                                                                (st.contacts.hist_pp, st.contacts.hist_pw))
        acc = np.asarray(engine.wall_sums(scene, aux, st.particles.integ.u, False))
        assert acc.shape == (sum(bins), 4)
        if want is None:  # the floor's one bin: F_n = k_n δ, and on the floor F_y = -k_n δ
            np.testing.assert_allclose(acc[2], [KN * delta, 0.0, 0.0, -KN * delta], rtol=1e-9, atol=1e-12)
            np.testing.assert_array_equal(np.delete(acc, 2, 0), 0.0)
        else:
            np.testing.assert_array_equal(acc, 0.0)
