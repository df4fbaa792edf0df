"""Extreme cases: each gives either a clear error naming the field, its value and the
allowed range, or a stable run with the right physics.

Tiny scenes only (a few discs, all pairs, at most 40,000 cheap steps), few distinct particle
counts (JAX compiles per shape): the whole file runs in under a minute on one core, a fifth of
it jax-md's import when run alone. Already covered elsewhere, so not repeated here: α = 0°/90°/89° in
``silo.check_geometry`` and its narrow-outlet warning (test_silo.py); the inlet's "stop" mode,
its band-too-small error and insertion without overlap (test_inlet.py); momentum of an
isolated cluster in zero gravity (test_integrators.py, conftest's default gravity is 0); a
single disc's restitution on a wall in zero gravity (test_collisions.py).
"""
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax import io
from silojax.core import geometry
from silojax.dem import engine, inlet, materials, rollouts, runner, sensors, stability
from silojax.dem.model import Discs, Walls, real_dtype
from silojax.silo import bed, flow, presets
from silojax.silo import geometry as silo

R, RHO, T = 0.003, 1033.0, 7.5e-3
M = RHO * math.pi * R**2 * T  # one 6 mm soybean, kg
G = 9.81
FAST_PP, FAST_PW = presets.contact_laws("fast")


def trajectory(scene, params, st, n_steps, record):
    """``n_steps`` steps in one jitted scan; ``record(state)`` after every step."""
    step = engine.make_step(scene)[3]

    def body(s, _):
        s = step(params, s)
        return s, record(s)

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=n_steps))(st)


# --------------------------------------------------------------------------- 1. hopper angle
@pytest.mark.parametrize("build_preset", [presets.silo_fill, presets.silo_discharge])
def test_89_degree_hopper_in_the_default_silo_is_refused(build_preset, tmp_path):
    """At 89° the hopper of the 0.4 m silo is 0.16 m × tan 89° = 9.17 m high, far above its
    1.2 m: the presets refuse it naming silo.height, its value and the allowed range."""
    h = 0.5 * (0.4 - 0.08) * math.tan(math.radians(89.0))
    kw = dict(outlet=0.08, n=10, variant="fast")
    if build_preset is presets.silo_discharge:
        kw["bed_cache"] = tmp_path
    with pytest.raises(ValueError) as e:
        build_preset(89.0, **kw)
    msg = str(e.value)
    assert f"silo.height = 1.2 m: the hopper alone is {h:.4g} m high at angle 89.0 degrees" in msg
    assert f"allowed ({h:.4g}, inf)" in msg


def _silo_bed(alpha, width, height, outlet, n=12):
    """``n`` 6 mm discs on the starting lattice of a closed silo (fast contacts, friction).
    Both silos below share one domain, so they share one Scene and one compile."""
    a, b = (np.asarray(v) for v in silo.silo_walls(width, height, alpha, outlet))
    pos = bed.lattice_in_silo(np.full(n, R), width, height, alpha, outlet, a, b, top=height)
    dt = stability.stability_report("velocity-verlet", "auto", FAST_PP, FAST_PW, [M])["dt"]
    scene, params, st = build(pos, R, density=RHO, pp=FAST_PP, pw=FAST_PW,
                              walls=list(zip(a.tolist(), b.tolist())), gravity=(0, -G), dt=dt,
                              domain=((0.0, 0.0), (0.1, 0.6)))
    return scene, params, st, a, b


@pytest.mark.parametrize("alpha,width,height,outlet", [(1.0, 0.1, 0.1, 0.02), (89.0, 0.024, 0.6, 0.008)])
def test_extreme_hopper_angles_hold_a_bed(alpha, width, height, outlet):
    """α = 1° (a nearly flat bottom, 0.7 mm high) and α = 89° (a 2.4 cm wide silo whose
    hopper is 0.46 m high): 12 discs dropped in settle stably, stay inside, and the walls carry
    their weight. At 1° every disc ends on the bottom (one layer); at 89° the column stands on
    the gate."""
    scene, params, st, a, b = _silo_bed(alpha, width, height, outlet)
    assert scene.neighbor == "all-pairs"
    n = 20000  # about 0.25 s at the guard's Δt
    mid = rollouts.rollout(scene, params, st, n)
    end = rollouts.rollout(scene, params, sensors.cleared(mid), n)
    # impacts at up to 1.4 m/s on the soft "fast" contacts: δ = v √(m_eff/k_n) ≈ 0.1 R
    assert int(end.checks.fail_code) == 0 and float(end.checks.max_overlap_seen) < 0.15
    x, v = np.asarray(end.position), np.asarray(end.velocity)
    poly = np.concatenate([a, b[-1:]])
    assert geometry.inside_polygon(x, poly).all()
    dist = flow.wall_distance(x, a, b)  # [N, 5]
    assert dist.min() > 0.95 * R  # nobody pushed into (or through) a wall
    weight = 12 * M * G
    carried = -float(end.sensors.acc[:, 3].sum()) / int(end.sensors.steps)
    # at rest the walls carry the weight, less what the discs still accelerate: measured
    # 4e-10 of it at 1° and 6e-6 at 89° (2 % would miss a quarter of a disc)
    assert carried == pytest.approx(weight, rel=1e-4)
    if alpha == 1.0:
        assert np.all(dist[:, 1:4].min(1) < 1.01 * R)  # each disc on the bottom (hopper or gate)
        assert x[:, 1].max() < R + 0.5 * (width - outlet) * math.tan(math.radians(alpha)) + 0.1 * R
    else:
        assert x[:, 1].min() > 0 and dist[:, 2].min() < 1.01 * R  # the lowest disc on the gate
        assert np.sqrt(np.mean(np.sum(v**2, 1))) < 5e-3  # at rest


# --------------------------------------------------------------------------- 2. narrow outlet
def test_outlet_narrower_than_a_particle(tmp_path):
    """A discharge through an outlet no wider than the largest particle (7.5 mm) cannot
    discharge: an error naming silo.outlet, its value and (d_max, width). A fill (gate closed)
    may have one: a warning only."""
    kw = dict(n=10, width=0.1, height=0.3, variant="fast", bed_cache=tmp_path)
    for D in (0.005, 0.0075):
        with pytest.raises(ValueError, match=rf"silo\.outlet = {D} m: a discharge needs an outlet wider "
                                             r"than the largest particle \(diameter 0\.0075 m\); "
                                             r"allowed \(0\.0075, width = 0\.1\)"):
            presets.silo_discharge(45.0, outlet=D, **kw)
    assert presets.silo_discharge(45.0, outlet=0.008, **kw).scene.n == 10
    with pytest.warns(UserWarning, match="narrower than the largest particle"):
        presets.silo_fill(45.0, 10.0, outlet=0.005, n=10, width=0.1, height=0.2, variant="fast",
                          band_height=0.04)


# --------------------------------------------------------------------------- 3. inlet rate
def test_impossible_inlet_rate_throttles_without_overlaps():
    """Q = 5,000 ml/s (18,000 discs/s) into a band 2 cm wide and two discs high: warned before
    the run; in the run the inlet delivers far less than asked while it has discs to give,
    says so after the chunk, counts the shortfall as refused, and no contact ever gets deep
    (discs are never placed overlapping)."""
    with pytest.warns(UserWarning, match="will throttle"):
        s = presets.silo_fill(45.0, 5000.0, n=10, t_end=0.08, sample_every=0.02, band_height=0.008,
                              band_width=0.02, outlet=0.02, width=0.1, height=0.2, variant="fast",
                              inlet_tries=40)
    logs = []
    res = s.run(progress=False, log=logs.append)
    d = res.samples
    assert int(res.state.checks.fail_code) == 0 and float(res.state.checks.max_overlap_seen) < 0.05
    busy = d["inlet/inserted"] < 10  # samples while the queue still held discs
    assert busy.sum() >= 2 and d["inlet/inserted"][-1] > d["inlet/inserted"][0] > 0
    target, got, refused = (d[k][busy] for k in ("inlet/target_volume", "inlet/inserted_volume",
                                                  "inlet/refused_volume"))
    assert np.all(got < 0.05 * target)  # delivered rate under 5 % of the asked one
    # the rest was refused, but for what is owed (≤ 2 discs) and one attempt block's Q Δt_b
    slack = 2 * math.pi * 0.00375**2 * T + 5000e-6 * s.scene.inlet_blocks.every * s.scene.dt
    assert np.all(np.abs(got + refused - target) <= slack)
    said = [m for m in logs if "inlet throttled" in m]
    assert said and "no particle was placed overlapping" in said[0]
    total = float(said[-1].split("(")[1].split(" ml in all")[0])
    assert total == pytest.approx(d["inlet/refused_volume"][-1] * 1e6, rel=1e-3)


# --------------------------------------------------------------------------- 4. initial overlap
def test_overlapping_start_is_refused_with_the_numbers():
    """Two discs overlapping by half a radius: init_state names both, the overlap in m and as
    a fraction of the radius, the allowed 0.05, and the launch speed δ √(k_n/m_eff)."""
    law = materials.make_law(1e4, model="frictionless", restitution=0.5)
    pos = [[0.0, 0.0], [2 * R - 0.5 * R, 0.0], [0.05, 0.0]]
    with pytest.raises(engine.InitialOverlapError) as e:
        build(pos, R, density=RHO, pp=law)
    msg = str(e.value)
    v = 0.5 * R * math.sqrt(1e4 / (M / 2))
    assert "particles 0 and 1 overlap by 0.0015 m = 0.5 of the smaller radius" in msg
    assert "allowed at most 0.05" in msg and f"v = δ √(k_n/m_eff) = {v:.3g} m/s" in msg
    assert "allow_overlap=True" in msg and "move them apart" in msg
    # a disc pressed into a wall by 2 mm
    with pytest.raises(engine.InitialOverlapError, match=r"particle 0 overlaps wall 0 by 0\.002 m = 0\.667 of its radius"):
        build([[0.0, 0.001]], R, density=RHO, walls=[((-1, 0), (1, 0))])


def test_overlap_check_ignores_parked_particles_and_open_walls():
    """Only active particles and the walls that take part count: a parked disc sitting on an
    active one, or an open gate through a disc, is no overlap."""
    law = materials.make_law(1e4, model="frictionless")
    pos = np.array([[0.0, 0.003], [0.0, 0.003]])  # slot 1 (parked) on top of slot 0
    discs = Discs(pos, R, active=[True, False])
    *_, st = engine.make_run(discs, (law, law), 1e-6, gravity=(0.0, 0.0))
    assert not bool(st.particles.active[1])
    wa, wb = np.array([[-1.0, 0.001]]), np.array([[1.0, 0.001]])  # a gate through slot 0
    _, gate, _ = engine.make_run(discs, (law, law), 1e-6, walls=Walls(wa, wb, on=[False]), gravity=(0.0, 0.0))
    for p, hit in ((gate, None), (gate.replace(wall_on=jnp.asarray([True])), "wall")):
        rep = engine.initial_overlaps(p, pos, np.full(2, R), np.full(2, M), [True, False])
        assert rep["kind"] == hit
    assert rep["ratio"] == pytest.approx(1.0 / 3.0) and rep["n_beyond"] == 1


def test_overlap_check_is_neighbour_based_at_10000_discs():
    """10,000 discs on a lattice with one planted overlap: found (indices, δ) without an N × N
    matrix. NumPy reports its buffers to ``tracemalloc``; one N × N float64 array would be 800 MB,
    the k-d tree's pairs are a few hundred kB."""
    import tracemalloc

    k = np.arange(10000)
    pos = np.stack([(k % 100) * 2.2 * R, (k // 100) * 2.2 * R], 1)
    pos[4321] = pos[4320] + [1.6 * R, 0.0]  # overlaps slot 4320 by 0.4 R (and no other)
    _, params, _ = engine.make_run(Discs(pos[:1], R), (FAST_PP, FAST_PW), 1e-6, gravity=(0.0, -G), neighbor="all-pairs")
    tracemalloc.start()
    try:
        rep = engine.initial_overlaps(params, pos, np.full(10000, R), np.full(10000, M), np.ones(10000, bool))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, f"{peak / 1e6:.0f} MB"  # an N × N matrix of any dtype is ≥ 100 MB
    assert (rep["i"], rep["j"], rep["n_beyond"]) == (4320, 4321, 1)
    assert rep["delta"] == pytest.approx(0.4 * R, rel=1e-9)
    assert rep["elastic"] == pytest.approx(0.5 * float(FAST_PP.kn) * (0.4 * R) ** 2, rel=1e-9)


def test_allowed_overlap_releases_the_predicted_speed_in_zero_gravity():
    """allow_overlap=True, e = 1, no gravity, at rest: the pair flies apart at exactly the
    launch speed the refusal quotes, δ √(k_n/m_eff) (energy ½ k δ² = ½ m_eff v²), and the
    blow-up check is not fooled (its limit counts the initial elastic energy)."""
    law = materials.make_law(1e4, model="frictionless", damping=0.0)
    d0 = 0.1 * R
    scene, params, st = build([[0.0, 0.0], [2 * R - d0, 0.0]], R, density=RHO, pp=law, dt=1e-6,
                              allow_overlap=True)
    assert float(st.checks.ke_limit) > 0.5 * 1e4 * d0**2
    end = rollouts.rollout(scene, params, st, 2000)
    assert int(end.checks.fail_code) == 0
    v_rel = float(end.velocity[1, 0] - end.velocity[0, 0])
    assert v_rel == pytest.approx(d0 * math.sqrt(1e4 / (M / 2)), rel=1e-4)
    assert float(jnp.sum(end.particles.mass[:, None] * end.velocity)) == pytest.approx(0.0, abs=1e-15)


# --------------------------------------------------------------------------- 5. k_n = 1e9
@pytest.mark.parametrize("where", ["pair", "wall"])
def test_very_stiff_contact_with_auto_dt(where):
    """k_n = 1e9 N/m, e = 0.5: the guard's automatic Δt (50 steps per π/ω₀, 2–3e-8 s) runs the
    collision stably and gives the analytic restitution within 1 % and contact time within 2 %."""
    kn, e = 1e9, 0.5
    law = materials.make_law(kn, model="frictionless", restitution=e)
    m_eff = M / 2 if where == "pair" else M
    rep = stability.stability_report("velocity-verlet", "auto", law, law, [M],
                                     has_walls=where == "wall", has_pairs=where == "pair")
    dt = rep["dt"]
    zeta = materials.zeta_from_restitution(e)
    w0 = math.sqrt(kn / m_eff)
    wd = w0 * math.sqrt(1 - zeta**2)
    assert rep["stable"] and dt == pytest.approx(math.pi / w0 / 50, rel=1e-6)  # (π/ω₀)/50, ≈ t_c/50
    v0 = 0.2
    gap = 0.5 * v0 * dt
    if where == "pair":
        scene, params, st = build([[0.0, 0.0], [2 * R + gap, 0.0]], R, density=RHO, pp=law, dt=dt,
                                  velocity=[[v0 / 2, 0.0], [-v0 / 2, 0.0]])
        rec = lambda s: (s.velocity[1, 0] - s.velocity[0, 0], 2 * R - (s.position[1, 0] - s.position[0, 0]))  # noqa: E731
    else:
        scene, params, st = build([[0.0, R + gap]], R, density=RHO, pw=law, dt=dt, velocity=[[0.0, -v0]],
                                  walls=[((-1, 0), (1, 0))])
        rec = lambda s: (s.velocity[0, 1], R - s.position[0, 1])  # noqa: E731
    end, (v, delta) = trajectory(scene, params, st, 80, rec)
    assert int(end.checks.fail_code) == 0
    assert float(v[-1]) / v0 == pytest.approx(e, rel=0.01)
    t_contact = int(np.sum(np.asarray(delta) > 0)) * dt
    assert t_contact == pytest.approx(math.pi / wd, rel=0.02)


# --------------------------------------------------------------------------- 6. zero gravity
def test_zero_gravity_box_conserves_energy():
    """Twelve discs bouncing in a closed box without gravity, e = 1: kinetic + elastic energy
    constant (and the blow-up limit, built from the energy gravity could supply, is then the
    initial kinetic energy's alone and is not tripped)."""
    rng = np.random.default_rng(5)
    pos = np.array([[0.015 + 0.025 * (i % 4), 0.015 + 0.025 * (i // 4)] for i in range(12)])
    walls = [((0, 0), (0.05, 0)), ((0.05, 0), (0.1, 0)), ((0.1, 0), (0.1, 0.1)), ((0.1, 0.1), (0, 0.1)),
             ((0, 0.1), (0, 0))]
    law = materials.make_law(1e4, model="frictionless", damping=0.0)
    scene, params, st = build(pos, R, density=RHO, velocity=rng.normal(0, 0.3, (12, 2)), pp=law,
                              walls=walls, gravity=(0.0, 0.0), dt=2e-6)
    energies = jax.jit(engine.energies, static_argnums=0)
    e0 = sum(float(v) for v in energies(scene, params, st).values())
    end = rollouts.rollout(scene, params, st, 20000)  # 0.04 s: tens of wall and pair impacts
    e1 = energies(scene, params, end)
    assert int(end.checks.fail_code) == 0 and float(e1["potential_gravity"]) == 0.0
    assert sum(float(v) for v in e1.values()) == pytest.approx(e0, rel=2e-4)
    assert float(jnp.max(jnp.abs(end.velocity - st.velocity))) > 0.1  # they did collide


def test_inlet_without_gravity_needs_a_downward_velocity(tmp_path):
    """Zero gravity and an inlet whose discs start at rest: they would never leave the band,
    a clear error in both modes (and from a scene file, naming the keys); with a downward
    inlet velocity the band check works, the fall time being h / v."""
    args = (30.0, (0.0, 0.15), (0.1, 0.2))
    for mode in ("throttle", "stop"):
        with pytest.raises(inlet.InletError, match=r"gravity = \[0\.0, 0\.0\] m/s² does not pull down .* "
                                                   r"inlet\.velocity = \[0\.0, 0\.0\] m/s does not point down"):
            inlet.check_band(*args, (0.0, 0.0), (0.0, 0.0), [R], T, mode=mode)
    rep = inlet.check_band(*args, (0.0, -0.5), (0.0, 0.0), [R], T)
    assert rep["fall_time"] == pytest.approx(0.05 / 0.5, rel=1e-12) and rep["fill_fraction"] < 0.3
    from silojax.config.scenefile import SceneError, load_scene

    p = tmp_path / "zero_g.toml"
    p.write_text("[scene]\nt_end = 0.1\ngravity = [0.0, 0.0]\n[contact]\nkn = 1e4\nrestitution = 0.5\n"
                 "[[walls]]\nstart = [0.0, 0.0]\nend = [0.1, 0.0]\n"
                 "[inlet]\nrate = 30.0\nlower = [0.0, 0.15]\nupper = [0.1, 0.2]\ncount = 5\n"
                 "radius = 0.003\ndensity = 1033.0\n[output]\nevery = 0.01\n")
    with pytest.raises(SceneError, match="never leave the band"):
        load_scene(p)


# --------------------------------------------------------------------------- 7. silo emptied
def test_discharge_to_empty_stops_cleanly(tmp_path):
    """Ten discs through a wide outlet until none is left: the run ends by itself ("the silo
    is empty"), nothing in the records is NaN or infinite (pressures, energies, bed height,
    means over zero discs), and the accounts close: 0 active, 10 removed, 0 kg inside."""
    s = presets.silo_discharge(45.0, "varied", outlet=0.04, width=0.1, height=0.3, n=10, t_end=3.0,
                               variant="fast", radii=(R,), fractions=(1.0,), sample_every=0.05,
                               settle_time=1.0, arch_window=0.3, bed_cache=tmp_path / "beds")
    res = s.run(out=tmp_path / "empty.h5", progress=False, log=None)
    assert res.stopped == "the silo is empty" and float(res.state.time) < 3.0
    d = io.read_results(tmp_path / "empty.h5")
    for k, v in d.items():
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            assert np.all(np.isfinite(v)), k
    assert d["counts/active"][0] == 10 and d["counts/active"][-1] == 0
    assert d["outlet/removed"][-1] == 10 and d["outlet/mass_in_silo"][-1] == 0.0
    assert d["outlet/removed_mass"][-1] == pytest.approx(10 * M, rel=1e-12)
    assert np.all(d["walls/pressure"][-1] == 0.0) and d["bed/height"][-1] == 0.0
    assert d["energy/kinetic_translational"][-1] == 0.0 and d["energy/elastic"][-1] == 0.0
    ser = flow.discharge_series(d)
    assert all(np.all(np.isfinite(ser[k])) for k in ("rate_kg_s", "removed_mass", "mass_in_silo"))
    assert not flow.arch_report(d)["arched"]


# --------------------------------------------------------------------------- 8. one particle
@pytest.mark.parametrize("neighbor", ["all-pairs", "cell-list"])
def test_single_particle_falls_exactly_and_bounces(neighbor):
    """n = 1: velocity Verlet is exact for a constant force, so the free fall is
    y0 + v0 t − ½ g t² to round-off; on the floor it rebounds with the restitution e = 0.5
    (within 1 %: gravity acts during the 0.15 ms contact). The neighbour code copes with one
    particle and no pairs, as all pairs and as a cell list."""
    law = materials.make_law(1e5, model="frictionless", restitution=0.5)
    y0, v0, dt = R + 1e-3, -0.5, 1e-6
    scene, params, st = build([[0.0, y0]], R, density=RHO, pw=law, velocity=[[0.0, v0]],
                              walls=[((-0.05, 0), (0.05, 0))], gravity=(0, -G), dt=dt, neighbor=neighbor)
    assert scene.neighbor == neighbor and st.contacts.idx.shape[0] == 1
    end, (y, v) = trajectory(scene, params, st, 2600, lambda s: (s.position[0, 1], s.velocity[0, 1]))
    y, v = np.asarray(y), np.asarray(v)
    assert int(end.checks.fail_code) == 0
    t = dt * np.arange(1, len(y) + 1)
    touch = y < R
    first = int(np.argmax(touch))
    free = slice(0, first)
    np.testing.assert_allclose(y[free], y0 + v0 * t[free] - 0.5 * G * t[free] ** 2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(v[free], v0 - G * t[free], rtol=0, atol=1e-12)
    last = first + int(np.argmin(touch[first:]))
    assert last > first and not touch[last:].any()  # one contact, then in flight
    v_in = math.sqrt(v0**2 + 2 * G * (y0 - R))
    assert v[last] / v_in == pytest.approx(0.5, rel=0.01)


# --------------------------------------------------------------------------- 9. float32
CENTRES = (0.011, 0.1, 1.01)  # m: pairs near 0.01, 0.1 and 1 m, within one float32 binade each
DELTAS = np.array([1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3])  # m


def pair_forces(dtype, pairs, kn=1e5):
    """|F| on the first disc of each pair [P, 2, 2] (m), by the engine's own force code
    (``engine.DEMDynamics.force``) with positions stored in ``dtype``."""
    p0 = [[0.0, 0.0], [0.1, 0.0]]
    law = materials.make_law(kn, model="frictionless", damping=0.0)
    scene, params, st = engine.make_run(Discs(p0, R, RHO), (law, law), 1e-6, gravity=(0.0, 0.0), neighbor="all-pairs",
                                        dtype=dtype)

    def force(p):
        q = jnp.concatenate([p, jnp.zeros((2, 1), p.dtype)], 1)
        f = engine.DEMDynamics(scene, params, st).force(q, jnp.zeros_like(q), (st.contacts.hist_pp, st.contacts.hist_pw))[0]
        return f[0, :2]

    f = jax.jit(jax.vmap(force))(jnp.asarray(pairs, real_dtype(scene)))
    return np.linalg.norm(np.asarray(f, np.float64), axis=-1)


def test_float32_force_error_is_ulp_over_overlap():
    """Discs of r = 3 mm touching with δ = 1e-9 … 1e-3 m near x ≈ 0.01, 0.1, 1 m, at random
    orientations (16 pairs per cell): the normal force from float32 positions differs from the
    float64 one by ulp(|x|)/δ within a factor 3 (largest of the 16), as ``precision_report``
    estimates — at 1 m and δ = 1e-7 m, the force is wrong by about 100 %."""
    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, (len(CENTRES), len(DELTAS), 16))
    e = np.stack([np.cos(th), np.sin(th)], -1)
    c = np.asarray(CENTRES)[:, None, None, None] * (1 + 1e-3 * rng.uniform(size=th.shape + (2,)))
    half = 0.5 * (2 * R - DELTAS)[None, :, None, None] * e
    pairs = np.stack([c + half, c - half], -2).reshape(-1, 2, 2)
    f64, f32 = pair_forces("float64", pairs), pair_forces("float32", pairs)
    np.testing.assert_allclose(f64.reshape(th.shape) / 1e5, np.broadcast_to(DELTAS[None, :, None], th.shape),
                               rtol=1e-6)
    err = (np.abs(f32 - f64) / f64).reshape(th.shape).max(-1)
    for a, x in enumerate(CENTRES):
        est = np.array([stability.precision_report("float32", x, d)["force_error"] for d in DELTAS])
        assert est[0] == pytest.approx(stability.position_ulp("float32", x) / 1e-9)
        ratio = err[a] / est
        assert np.all((ratio > 1 / 3) & (ratio < 3)), (x, ratio)


def _resting_pair(dtype, height, kn):
    """Two discs side by side at y = ``height`` under gravity (a contact of the stiffness
    whose static overlap, m g / k_n, the precision rule takes)."""
    law = materials.make_law(kn, model="frictionless", restitution=0.5)
    return build([[height, height], [height + 2 * R, height]], R, density=RHO, pp=law, gravity=(0, -G),
                 dt=1e-6, dtype=dtype)


def test_precision_warning_rule():
    """float32 near 1 m with stiff contacts (δ = m g/k_n = 2.1e-8 m < 1 ulp = 1.2e-7 m)
    warns, naming the numbers; float64 there, and float32 with soft contacts near the origin
    (δ = 2.1e-6 m against ulp(0.01 m) = 9.3e-10 m: 0.04 %), do not. Every run checks it first."""
    scene, params, st = _resting_pair("float32", 1.0, 1e5)
    with pytest.warns(stability.PrecisionWarning, match=r"dtype float32: positions near \|x\| = 1\.01 m are "
                                                        r"rounded to 1\.19e-07 m .* off by about [0-9.]+ %") as w:
        res = runner.run(scene, params, st, 0.0, progress=False, log=None)  # t_end = 0: the checks only
    assert len(w) == 1 and not res.report["precision"]["safe"]
    assert res.report["precision"]["typical_overlap_m"] == pytest.approx(M * G / 1e5, rel=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error", stability.PrecisionWarning)
        for dtype, height, kn in (("float64", 1.0, 1e5), ("float32", 0.01, 1e3)):
            scene, params, st = _resting_pair(dtype, height, kn)
            rep = runner.run(scene, params, st, 0.0, progress=False, log=None).report["precision"]
            assert rep["safe"] and rep["force_error"] < 0.01
    # without gravity the typical overlap is a collision's, v √(m_eff/k_n)
    assert stability.typical_overlap([M], (0.0, 0.0), [1e5], speed=0.2) == pytest.approx(
        0.2 * math.sqrt(M / 2 / 1e5))
    assert stability.typical_overlap([M], (0.0, 0.0), [1e5]) == 0.0


def test_public_names_resolve():
    """Every lazily exported name of the package exists (silojax.init_state once did not)."""
    import silojax

    for name in silojax._LAZY:
        assert getattr(silojax, name) is not None, name
