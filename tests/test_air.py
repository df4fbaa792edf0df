"""Air–particle flow on a moving mesh: gmsh meshes, a published benchmark, a
drag law, the ALE step with remeshing, and gradients against finite differences."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silojax.fluid import ale, coupled, particles, sparse
from silojax.fluid import mesh as fm
from silojax.fluid import taylor_hood as th


def test_sparse_solve_derivatives_and_vmap_match_dense():
    """The SuperLU solve: reverse and forward derivatives in the matrix values and the
    right-hand side, and vmap, against jnp.linalg.solve on a random well-conditioned matrix."""
    rng = np.random.default_rng(0)
    n = 12
    A = rng.normal(size=(n, n)) * (rng.random((n, n)) < 0.3) + n * np.eye(n)
    r, c = np.nonzero(A)
    pat = sparse.Pattern.from_coo(r, c, n)
    slots = pat.slots(r, c)
    b = rng.normal(size=n)

    def f_sparse(s):
        return jnp.sum(sparse.solve(pat, sparse.gather(pat, slots, A[r, c] * s), b * s**2) ** 2)

    def f_dense(s):
        return jnp.sum(jnp.linalg.solve(A * s, b * s**2) ** 2)

    s = 1.3
    assert abs(f_sparse(s) - f_dense(s)) < 1e-12 * f_dense(s)
    assert abs(jax.grad(f_sparse)(s) - jax.grad(f_dense)(s)) < 1e-10 * abs(jax.grad(f_dense)(s))
    assert abs(jax.jacfwd(f_sparse)(s) - jax.grad(f_dense)(s)) < 1e-10 * abs(jax.grad(f_dense)(s))
    ss = jnp.array([0.7, 1.0, 2.5])
    assert np.allclose(jax.vmap(f_sparse)(ss), [f_dense(x) for x in ss], rtol=1e-12)


def test_poiseuille_on_an_unstructured_gmsh_mesh_is_exact():
    """Plane Poiseuille flow lies in the P2–P1 space, so on any mesh — here gmsh's
    unstructured one — profile and pressure drop Δp = 12 μ Ū L / H² are exact to round-off."""
    L, H, U, mu = 1.0, 0.2, 0.05, 1e-3
    dom = fm.channel(L, H, h=0.04)
    x = dom.mesh.nodes
    walls = dom.nodes_of("bottom", "top")
    inlet = np.setdiff1d(dom.parts["inlet"], walls)
    bd = np.concatenate([walls, inlet])
    exact = lambda y: 6 * U * y * (H - y) / H**2
    vals = np.zeros((len(bd), 2))
    vals[len(walls):, 0] = exact(x[inlet, 1])
    v, p = th.solve_stokes(dom.mesh, mu, bd, vals)
    assert np.max(np.abs(np.asarray(v[:, 0]) - exact(x[:, 1]))) < 1e-12
    assert np.max(np.abs(np.asarray(v[:, 1]))) < 1e-12
    pv = np.asarray(p)
    xv = x[: dom.mesh.n_vertices, 0]
    assert np.allclose(pv, 12 * mu * U * (L - xv) / H**2, atol=1e-12 * 12 * mu * U * L / H**2)
    assert dom.mesh.n_vertices < len(x) and ale.element_quality(dom.mesh).min() > 0.5


def test_schafer_turek_2d1_drag_and_lift():
    """Schäfer & Turek (1996), 'Benchmark computations of laminar flow around a cylinder',
    case 2D-1 (steady, Re = 20); reference values from John & Matthies (2001) / the FEATFLOW
    benchmark page: C_D = 5.57953523384, C_L = 0.010618948146, Δp = 0.11752016697 Pa.
    A coarse mesh (≈1,900 triangles, 16 segments on the cylinder's quarter) must land within
    0.5 % on C_D and Δp and 3 % on C_L; the forces come from the boundary reaction."""
    H, Um, mu, rho, D = 0.41, 0.3, 1e-3, 1.0, 0.1
    dom = fm.channel(2.2, H, [(0.2, 0.2, 0.05)], h=0.04, h_hole=0.008, grading=3)
    x = dom.mesh.nodes
    walls = dom.nodes_of("bottom", "top", "particle 0")
    inlet = np.setdiff1d(dom.parts["inlet"], walls)
    bd = np.concatenate([walls, inlet])
    vals = np.zeros((len(bd), 2))
    vals[len(walls):, 0] = 4 * Um * x[inlet, 1] * (H - x[inlet, 1]) / H**2
    v, p, it, change, R = th.steady_navier_stokes(dom.mesh, mu, rho, bd, vals, return_residual=True)
    assert change < 1e-10
    F = np.asarray(th.boundary_force(R, dom.parts["particle 0"]))
    Ubar = 2 * Um / 3
    cd, cl = 2 * F / (rho * Ubar**2 * D)
    pa, pb = coupled.sample(dom, p, np.array([[0.15, 0.2], [0.25, 0.2]]))
    assert abs(cd / 5.57953523384 - 1) < 5e-3, cd
    assert abs(cl / 0.010618948146 - 1) < 3e-2, cl
    assert abs((pa - pb) / 0.11752016697 - 1) < 5e-3, pa - pb
    assert abs(float(th.divergence_integral(dom.mesh, v))) < 1e-12


def _faxen(k):
    """Faxén (1946): drag per length on a cylinder of radius a moving at U midway between
    plane walls a distance 2h apart in Stokes flow, F = 4πμU / λ(k), k = a/h < 0.5."""
    return math.log(1 / k) - 0.9157 + 1.7244 * k**2 - 1.7302 * k**4 + 2.4056 * k**6 - 4.5913 * k**8


def test_settling_cylinder_reaches_faxen_terminal_velocity_with_remeshing():
    """A cylinder (a = 5 cm, ρ_p = 1000) released in a closed 1 × 4 m box of a viscous fluid
    (μ = 10 Pa·s, ρ_f = 1, Re ≈ 0.009) by the full ALE step: its terminal velocity must be
    Faxén's, U = ρ_p π a² g λ / (4πμ), within 1 %. It falls 6 radii, so the mesh is remeshed;
    no element may go below the remesh quality (none is ever inverted), and ∫div v = 0."""
    a, L, H = 0.05, 1.0, 4.0
    tags = ("bottom", "right", "top", "left")
    mesher = lambda holes: fm.channel(L, H, holes, h=0.12, h_hole=0.02, grading=4, tags=tags)
    pts = np.array([(0, 0), (L, 0), (L, H), (0, H)], float)
    prob = coupled.Problem(mesher([(0.5, 3.0, a)]), np.array([a]), dt=0.004, walls=tags, inlet=None,
                           wall_segments=(pts, np.roll(pts, -1, 0)), pin_pressure=True, substeps=1)
    prm = coupled.AirParams(density=1.0, viscosity=10.0, particle_density=1000.0, inflow=0.0)
    s = coupled.initial_state(prob, prm)
    prob, s, log = coupled.run(prob, prm, s, 0.44, mesher, chunk=10, save_every=0.11)
    U = 1000 * math.pi * a**2 * 9.81 * _faxen(a / (L / 2)) / (4 * math.pi * 10.0)
    assert abs(-float(s.V[0, 1]) / U - 1) < 1e-2, (float(s.V[0, 1]), U)
    assert abs(float(s.V[0, 0])) < 1e-3 * U                     # falls straight: symmetric
    assert len(log.remeshes) >= 1 and log.min_quality >= prob.q_stop > 0
    assert all(abs(d[1]) < 1e-10 for d in log.divergence)
    # div v is only orthogonal to the pressures; on this resolved Stokes flow it is a few %
    assert all(d[2] < 0.06 for d in log.divergence[1:])
    # the force balance at terminal velocity: drag = weight
    assert abs(float(s.F[0, 1]) / (1000 * math.pi * a**2 * 9.81) - 1) < 1e-2


def test_repulsion_is_the_thesis_law():
    """5.13–5.14: zero beyond the range, (1/ε)(X_q − X_p)(R_q + R_p + α − d)² inside, and the
    wall force from the mirror image; equal and opposite between particles."""
    r = jnp.array([0.005, 0.005])
    alpha, k = 0.004, 1e11
    wa, wb = jnp.array([[-1.0, 0.0]]), jnp.array([[1.0, 0.0]])   # the floor y = 0
    X = jnp.array([[0.0, 0.5], [0.012, 0.5]])                   # d = 12 mm < 14 mm
    F = particles.repulsion(X, r, wa, wb, k, 2 * k, alpha)
    f = k * 0.012 * (0.014 - 0.012) ** 2
    assert np.allclose(F, [[-f, 0.0], [f, 0.0]], rtol=1e-12)
    X = jnp.array([[0.0, 0.006], [0.5, 0.5]])                   # 6 mm above the floor
    F = particles.repulsion(X, r, wa, wb, k, 2 * k, alpha)
    d = 0.012
    assert np.allclose(F[0], [0.0, 2 * k * d * (0.014 - d) ** 2], rtol=1e-12)
    assert np.allclose(F[1], 0.0)
    assert float(jnp.linalg.norm(particles.repulsion(jnp.array([[0.0, 0.5], [0.02, 0.5]]), r, wa, wb, k, k,
                                                     alpha))) == 0.0


def test_field_transfer_is_exact_for_quadratics():
    """Remeshing carries v to the new nodes by P2 interpolation: exact for quadratic fields."""
    a = fm.channel(1.0, 0.5, [(0.5, 0.25, 0.05)], h=0.08)
    b = fm.channel(1.0, 0.5, [(0.5, 0.25, 0.05)], h=0.05)
    f = lambda x: np.stack([x[:, 0] ** 2 - 3 * x[:, 0] * x[:, 1], 1 + x[:, 1] ** 2], 1)
    got = ale.transfer(a.mesh, f(a.mesh.nodes), b.mesh.nodes)
    inside = ~np.isin(np.arange(len(b.mesh.nodes)), b.nodes_of("particle 0"))
    assert np.max(np.abs(got[inside] - f(b.mesh.nodes)[inside])) < 1e-12


def test_bad_input_is_refused_with_the_field_named():
    pts, tags = fm.silo_outline()
    with pytest.raises(ValueError, match="crosses the boundary"):
        fm.silo(holes=[(0.003, 0.6, 0.005)])
    with pytest.raises(ValueError, match="overlap"):
        fm.silo(holes=[(0.2, 0.6, 0.005), (0.208, 0.6, 0.005)])
    with pytest.raises(ValueError, match="outside the domain"):
        fm.silo(holes=[(0.2, 1.5, 0.005)])
    dom = fm.silo(h=0.08)
    with pytest.raises(ValueError, match=r"air.dt = -0.001 s: allowed \(0, inf\)"):
        coupled.Problem(dom, np.zeros(0), dt=-1e-3, walls=fm.WALLS)
    with pytest.raises(ValueError, match="air.profile"):
        coupled.Problem(dom, np.zeros(0), dt=1e-3, walls=fm.WALLS, profile="jet")
    from silojax.fluid import scene as fscene
    with pytest.raises(ValueError, match=r"particles.centres .*outside the domain"):
        fscene.AirScene(centres=[[0.2, 1.3]])
    with pytest.raises(ValueError, match=r"dt = 0: allowed \(0, inf\)"):
        fscene.AirScene(dt=0)
    with pytest.raises(ValueError, match=r"unknown key \[run\] steps"):
        fscene.from_dict({"run": {"steps": 3}})


@pytest.fixture(scope="module")
def near_wall():
    """A coarse silo with one particle just inside the repulsion range of the left hopper wall
    (its push, half the weight, acts from the first step), so every parameter acts."""
    from silojax.fluid.scene import near_wall as make

    return make()


def test_gradients_through_a_step_and_a_rollout_match_central_differences(near_wall):
    """jax.grad of the mean hopper-wall air pressure over a window and of a particle's fall
    time, with respect to inflow speed, viscosity and the wall-repulsion stiffness, through one
    ALE step (there the air's force on the particle after the step stands in for the fall
    time: the step moves the particle with the force from before it) and through a 4-step
    rollout, against central differences. The relative step is 1e-2: the outputs carry the
    LU solves' round-off (≈1e-13 relative, the saddle system's conditioning), which smaller
    steps amplify into the 1e-4 level; at 1e-2 the truncation error is ≈1e-6."""
    prob, prm0, s0 = near_wall
    y_target = float(s0.X[0, 1]) - 1e-5

    def outputs(theta, n):
        prm = prm0.replace(inflow=theta[0], viscosity=theta[1], stiffness_pw=theta[2])
        s = s0.replace(v=s0.v * theta[0] / prm0.inflow)      # the start flow scales with the inflow

        def body(s, _):
            s1, ok, q = coupled.step(prob, prm, s)
            return s1, (coupled.mean_wall_pressure(prob.domain, s1.nodes, s1.p), s1.X[0, 1], s1.t)

        s1, (pm, y, t) = jax.lax.scan(body, s, None, length=n)
        fall = coupled.crossing_time(jnp.concatenate([jnp.zeros(1), t]), jnp.concatenate([s0.X[0, 1:2], y]),
                                     y_target)
        return jnp.stack([jnp.mean(pm), fall if n > 1 else s1.F[0, 1]])

    theta = jnp.array([prm0.inflow, prm0.viscosity, prm0.stiffness_pw])
    for n in (1, 4):
        # jit: the whole output is one computation (no eager work queued behind host solves)
        J = jax.jit(jax.jacrev(lambda th_: outputs(th_, n)))(theta)
        f = jax.jit(lambda th_: outputs(th_, n))
        for i in range(3):
            h = 1e-2 * theta[i]
            e = jnp.zeros(3).at[i].set(h)
            fd = (f(theta + e) - f(theta - e)) / (2 * h)
            err = np.abs(np.asarray(J[:, i]) - np.asarray(fd)) / np.maximum(np.abs(np.asarray(fd)), 1e-300)
            assert np.all(err < 1e-4), (n, i, np.asarray(J[:, i]), np.asarray(fd))
            assert np.all(np.asarray(fd) != 0.0)


def test_air_drag_law_and_its_inflow_derivative():
    """The background drag is ½ ρ C_D (2 r t) |w| w with White's C_D = 1 + 10 Re^(−2/3); a
    Stokes field is linear in the inflow, so d(drag)/d(inflow) is exact through ``scale``."""
    from silojax.core import drag as bg

    u = jnp.broadcast_to(jnp.array([0.0, -1.0]), (3, 3, 2))
    f = bg.AirField(jnp.zeros(2), jnp.ones(2), u, jnp.asarray(0.2), jnp.asarray(1.2), jnp.asarray(1.8e-5))
    x, v, r, t = jnp.array([[0.5, 0.5]]), jnp.zeros((1, 2)), jnp.array([0.003]), 0.0075
    F = bg.drag(f, x, v, r, t)
    w = 0.2
    re = 1.2 * w * 0.006 / 1.8e-5
    expect = 0.5 * 1.2 * (1 + 10 * re ** (-2 / 3)) * 0.006 * t * w * w
    assert np.allclose(F, [[0.0, -expect]], rtol=1e-9)
    g = jax.grad(lambda s: bg.drag(f.replace(scale=s), x, v, r, t)[0, 1])(0.2)
    h = 1e-6
    fd = (bg.drag(f.replace(scale=0.2 + h), x, v, r, t)[0, 1] - bg.drag(f.replace(scale=0.2 - h), x, v, r, t)[0, 1]) / (2 * h)
    assert abs(g / fd - 1) < 1e-6
    assert np.all(np.isfinite(jax.grad(lambda s: bg.drag(f.replace(scale=s), x, v, r, t)[0, 1])(0.0)))


AIR_DEM = """
[scene]
t_end = {t_end}
dt = 1e-4
gravity = [0.0, 0.0]
[contact]
kn = 1.0
restitution = 0.5
[silo]
width = 0.4
height = 1.2
angle = 45.0
outlet = 0.06
[[particles]]
position = [0.2, 0.8]
radius = 0.003
density = 2.0
[output]
every = 0.05
{air}
"""


def test_dem_scene_with_air_drags_particles_along_and_without_it_compiles_none(tmp_path):
    """``[air]`` in a DEM scene: a light disc (2 kg/m³) in zero gravity is carried down by the
    silo's Stokes air field; its path matches an RK4 solution of m dv/dt = F_drag(x, v),
    dx/dt = v on the same field. The same scene without ``[air]`` has no air field, and its
    disc stays at rest."""
    from silojax.config.scenefile import SceneError, load_scene
    from silojax.core import drag as bg

    p = tmp_path / "air.toml"
    p.write_text(AIR_DEM.format(t_end=0.3, air='[air]\ninflow = 0.1092\nh = 0.04\ngrid = 0.01'))
    s = load_scene(p)
    assert s.params.air is not None
    res = s.run(progress=False)
    x = np.asarray(res.state.particles.integ.q[:, :2])
    v = np.asarray(res.state.particles.integ.u[:, :2])
    assert v[0, 1] < -0.1                                    # carried down with the air
    m = 2.0 * math.pi * 0.003**2 * s.scene.thickness

    def rhs(y):
        F = bg.drag(s.params.air, y[None, :2], y[None, 2:], jnp.array([0.003]), s.scene.thickness)[0]
        return jnp.concatenate([y[2:], F / m])

    def rk4(y, _):
        h = 1e-4
        k1 = rhs(y); k2 = rhs(y + h / 2 * k1); k3 = rhs(y + h / 2 * k2); k4 = rhs(y + h * k3)  # noqa: E702
        return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

    ref, _ = jax.lax.scan(rk4, jnp.array([0.2, 0.8, 0.0, 0.0]), None, length=3000)
    assert np.linalg.norm(x[0] - ref[:2]) < 1e-3 * 0.03      # it moved ≈ 3 cm
    assert np.linalg.norm(v[0] - ref[2:]) < 1e-3 * np.linalg.norm(ref[2:])
    p.write_text(AIR_DEM.format(t_end=0.05, air=""))
    s0 = load_scene(p)
    assert s0.params.air is None
    assert float(np.abs(np.asarray(s0.run(progress=False).state.particles.integ.u)).max()) == 0.0
    p.write_text(AIR_DEM.format(t_end=0.05, air='[air]\nfield = "potential"'))
    with pytest.raises(SceneError, match="air.field"):
        load_scene(p)


def test_cli_air_runs_a_scene_and_refuses_a_bad_one(tmp_path):
    """``silojax air SCENE -o OUT.h5`` writes snapshots, the trace and the log."""
    import h5py

    from silojax import cli

    out = tmp_path / "air.h5"
    assert cli.main(["air", "air-quick", "-o", str(out), "--t-end", "0.004", "--no-progress"]) == 0
    with h5py.File(out) as f:
        assert f.attrs["complete"] and len(f["snapshots"]) >= 1 and f["trace/X"].shape[1:] == (3, 2)
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\ndt = -1\n")
    assert cli.main(["air", str(bad), "-o", str(tmp_path / "x.h5")]) == 2


def test_cli_air_run_that_cannot_go_on_is_exit_3(tmp_path, monkeypatch, capsys):
    """The coupled run's RuntimeError (a fresh mesh that cannot take a step) reaches the user
    as its sentence and exit code 3, not a traceback."""
    from silojax import cli
    from silojax.fluid import scene as fscene

    msg = "air: t = 0.0125 s: a fresh mesh cannot take one step of Δt = 1e-07 s"

    def stuck(*a, **k):
        raise RuntimeError(msg)

    monkeypatch.setattr(fscene, "run_scene", stuck)
    assert cli.main(["air", "air-quick", "-o", str(tmp_path / "a.h5"), "--no-progress"]) == 3
    assert capsys.readouterr().err.strip() == f"error: {msg}"


def test_air_particle_experiment_quick(tmp_path):
    """``experiments/air_particle.py --quick``: the chapter V figures and numbers are written;
    mass is conserved (∫div v = 0), no element went below the remesh limit, and the particles
    fall with gravity (the air's drag is small: they stay within 1 % of free fall)."""
    import json

    from conftest import load_experiment

    out = load_experiment("air_particle").main(["--quick", "--out", str(tmp_path), "--no-progress"])
    for f in ("air.h5", "fig5_1_mesh.png", "fig5_2_velocity.png", "fig5_3_hopper_pressure.png",
              "fig5_4_flow_path.png", "particles.png", "summary.json"):
        assert (out / f).stat().st_size > 0, f
    s = json.loads((out / "summary.json").read_text())
    assert s["max |int div v| m^2/s"] < 1e-12
    assert s["min element quality"] > 0
    assert 2000 < s["Reynolds"]["silo Re = U W / nu"] < 3000
    import h5py
    with h5py.File(out / "air.h5") as f:
        t, V = f["trace/t"][()], f["trace/V"][()]
    assert np.allclose(-V[-1, :, 1], 9.81 * t[-1], rtol=1e-2)


def test_vmap_over_inflow_speeds_equals_single_runs(near_wall):
    """A batch of ALE rollouts over three inflow speeds (jax.vmap through the sparse solves)
    gives what three single runs give."""
    prob, prm0, s0 = near_wall

    def final(u):
        prm = prm0.replace(inflow=u)
        s, rec = coupled.rollout(prob, prm, s0.replace(v=s0.v * u / prm0.inflow), 2)
        return jnp.concatenate([s.X[0], s.F[0], s.p[:5]])

    us = jnp.array([0.05, 0.1092, 0.2])
    batched = jax.jit(jax.vmap(final))(us)
    single = jnp.stack([jax.jit(final)(u) for u in us])
    assert np.allclose(batched, single, rtol=1e-10, atol=1e-14)
    assert not np.allclose(batched[0], batched[2])


def test_a_run_that_cannot_go_on_says_why_and_keeps_its_last_state():
    """A particle shot at a wall at 1 km/s: every step is refused, a fresh mesh refuses too,
    Δt is halved down to its limit, and the run stops with the time and the reason, the log
    and the last good state attached (nothing inverted, nothing lost)."""
    mesher = lambda holes: fm.silo(holes=holes, h=0.08, h_hole=0.004)  # noqa: E731
    prob = coupled.Problem(mesher([(0.2, 0.6, 0.005)]), np.array([0.005]), dt=1e-3, walls=fm.WALLS, substeps=1)
    prm = coupled.AirParams()
    s = coupled.initial_state(prob, prm, V=np.array([[-1000.0, 0.0]]))
    with pytest.raises(RuntimeError, match=r"t = 0 s: a fresh mesh cannot take one step") as e:
        coupled.run(prob, prm, s, 0.01, mesher, chunk=2, min_dt_fraction=1 / 4)
    log, last = e.value.log, e.value.state
    assert float(last.t) == 0.0 and log.steps == 0
    assert [round(d[1], 12) for d in log.dt_changes] == [5e-4, 2.5e-4]
    assert log.remeshes and np.allclose(np.asarray(last.X), [[0.2, 0.6]])
