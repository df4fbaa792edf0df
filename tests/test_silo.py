"""Silo geometry (docs/model.md): hopper lengths, exact tiling by sensor bins, traced in α."""
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silojax.dem import engine, materials, runner
from silojax.dem.model import Discs, Walls
from silojax.silo import geometry as silo


@pytest.mark.parametrize("alpha,D", [(15, 0.08), (30, 0.06), (45, 0.08), (60, 0.04)])
def test_hopper_wall_length(alpha, D):
    a, b = silo.silo_walls(0.4, 1.2, alpha, D)
    L = np.linalg.norm(np.asarray(b - a), axis=1)
    ref = (0.4 - D) / 2 / math.cos(math.radians(alpha))
    assert L[1] == pytest.approx(ref, rel=1e-12) and L[3] == pytest.approx(ref, rel=1e-12)
    assert L[2] == pytest.approx(D, rel=1e-12)
    assert float(silo.hopper_wall_length(0.4, alpha, D)) == pytest.approx(ref, rel=1e-12)


def test_appendix_lengths():
    """docs/model.md: 16.5644 cm at 15°/8 cm, 22.6274 cm at 45°/8 cm, 19.6299 cm at 30°/6 cm."""
    for alpha, D, cm in ((15, 0.08, 16.5644), (45, 0.08, 22.6274), (30, 0.06, 19.6299)):
        assert float(silo.hopper_wall_length(0.4, alpha, D)) * 100 == pytest.approx(cm, abs=1e-4)


def test_bins_tile_the_walls_exactly():
    bins = silo.wall_bins(8, 10, 10)
    a, b = silo.silo_walls(0.4, 1.2, 45.0, 0.08)
    law = materials.make_law(1e4)
    scene, params, _ = engine.make_run(Discs([[0.2, 0.5]], 0.003), (law, law), 1e-5, walls=Walls(a, b, bins),
                                       neighbor="all-pairs")
    st = runner.wall_static(scene, params)
    bs, be, bw = st["walls/bin_start"], st["walls/bin_end"], st["walls/bin_wall"]
    for w in range(5):
        sel = np.where(bw == w)[0]
        np.testing.assert_allclose(bs[sel[0]], np.asarray(a[w]), atol=1e-15)
        np.testing.assert_allclose(be[sel[-1]], np.asarray(b[w]), atol=1e-15)
        np.testing.assert_allclose(bs[sel[1:]], be[sel[:-1]], atol=1e-15)  # no gap, no overlap
        L = np.linalg.norm(np.asarray(b[w] - a[w]))
        np.testing.assert_allclose(st["walls/bin_length"][sel], L / len(sel), rtol=1e-12)
    # the path is continuous: each wall starts where the previous ends, C→D bins contiguous
    np.testing.assert_allclose(np.asarray(a[1:]), np.asarray(b[:-1]), atol=1e-15)
    cd = silo.cd_bins(bins)
    assert set(bw[cd]) == {1, 2, 3}


def test_traced_in_angle():
    f = lambda al: silo.silo_walls(0.4, 1.2, al, 0.08)[0][1, 1]  # noqa: E731 (hopper height h)
    al = 40.0
    g = float(jax.grad(f)(al))
    ref = 0.5 * 0.32 / math.cos(math.radians(al)) ** 2 * math.pi / 180
    assert g == pytest.approx(ref, rel=1e-10)
    hs = jax.vmap(f)(jnp.array([15.0, 45.0, 60.0]))
    np.testing.assert_allclose(np.asarray(hs), [0.16 * math.tan(math.radians(x)) for x in (15, 45, 60)], rtol=1e-12)


@pytest.mark.parametrize("args,needle", [
    ((0.4, 1.2, 0.0, 0.08), "silo.angle = 0.0"),
    ((0.4, 1.2, 90.0, 0.08), "silo.angle = 90.0"),
    ((0.4, 1.2, 45.0, 0.0), "silo.outlet = 0.0"),
    ((0.4, 1.2, 45.0, 0.4), "silo.outlet = 0.4"),
    ((0.4, 1.2, 89.0, 0.08), "the hopper alone is"),
])
def test_bad_geometry(args, needle):
    with pytest.raises(silo.GeometryError, match=needle.replace(".", r"\.")):
        silo.check_geometry(*args)


def test_narrow_outlet_warns():
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        silo.check_geometry(0.4, 1.2, 30.0, 0.005, max_diameter=0.0075)
    assert any("narrower than the largest particle" in str(x.message) for x in w)


SILO_SCENE = """
[scene]
t_end = 0.45
dt = "auto"

[contact]
kn = 2.8322e3
kt = 2.5740e3
friction = 0.33
restitution = 0.3

[wall_contact]
kn = 5.6645e3
kt = 4.5314e3
friction = 0.35
restitution = 0.3

[silo]
width = 0.1
height = 0.3
angle = 45.0
outlet = 0.02

[[particle_blocks]]
lower = [0.0, 0.045]
upper = [0.1, 0.3]
radius = [0.003, 0.00375]
fraction = [0.4667, 0.5333]
density = 1033.0
count = 120

[output]
every = 0.05
"""


def test_static_bed_in_silo_walls_carry_the_weight(tmp_path):
    """Filling issue groundwork: a bed at rest on a closed hopper — the vertical components
    of all wall forces (normal and friction) balance the particles' weight within 1 %."""
    from silojax.config.scenefile import load_scene

    p = tmp_path / "silo.toml"
    p.write_text(SILO_SCENE)
    s = load_scene(p)
    assert s.scene.n_walls == 5 and s.scene.wall_bins == (10, 10, 10, 10, 10)
    res = s.run(progress=False)
    weight = float(np.sum(np.asarray(res.state.particles.mass))) * 9.81
    fy = res.samples["walls/force"][-1][:, 1].sum()
    assert -fy == pytest.approx(weight, rel=1e-2)
    P = res.samples["walls/pressure"][-1]
    cd = silo.cd_bins(s.scene.wall_bins)
    assert np.all(P[cd] >= 0) and P[cd].sum() > 0   # the bed presses on hopper and gate
    assert np.all(np.asarray(res.state.position)[:, 1] > 0)  # nothing went through the gate


def test_silo_section_errors(tmp_path):
    from silojax.config.scenefile import SceneError, load_scene

    p = tmp_path / "bad.toml"
    p.write_text(SILO_SCENE.replace("angle = 45.0", "angle = 95.0"))
    with pytest.raises(SceneError, match=r"silo\.angle = 95\.0 is out of range"):
        load_scene(p)
    p.write_text(SILO_SCENE.replace("outlet = 0.02", "outlet = 0.2"))
    with pytest.raises(SceneError, match=r"silo\.outlet = 0\.2 m: allowed \(0, width = 0\.1\)"):
        load_scene(p)
