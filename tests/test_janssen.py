"""A vertical bin of 600 discs at rest against Janssen's law (docs/model.md groundwork).

Janssen (2D, bin width W, wall friction μ, stress ratio K):
    p_w(z) = (ρ_b g W / 2μ) (1 − exp(−2 μ K z / W)),  z = depth below the free surface.
After settling, the floor is lowered by 0.5 mm in small steps so the bed slides down the
walls and their friction points up, as Janssen assumes. Friction is still only partly
mobilised, so μ here is the ratio μ_m = ΣF_t/ΣF_n measured on the side walls (never above
μ_w = 0.35); K is fitted. The bed is about 11 bin widths deep, several Janssen lengths W/(2 μ_m K), so the
pressure reaches its plateau ρ_b g W / (2 μ_m). A static 2D bin is noisy contact by contact (force chains), so K is fitted to the
cumulative wall load ∫₀^z p_w dz, which the law predicts as A (z − λ(1 − e^{−z/λ})).
"""
import numpy as np
import pytest
from scipy.optimize import curve_fit

from silojax.dem import engine, materials, runner
from silojax.dem.model import Discs, Walls
from silojax.silo import scenes

W, N, G, MU_W, NB = 0.05, 600, 9.81, 0.35, 40
DT = 6.5e-6  # s: a collision lasts ~2e-4 s (k_w = 5.66e4 N/m, m = 2.2e-4 kg), 30 steps


@pytest.fixture(scope="module")
def settled_bin():
    pos, R, sp, layer = scenes.lattice_discs(N, (0, 0), (W, 2.0), fractions=scenes.TABLE_4_1_FRACTIONS, seed=0)
    pitch = 2 * max(scenes.TABLE_4_1_RADII) * 1.02
    pos[:, 1] *= 1.3                      # rained in from a little higher ...
    pos[:, 0] += (layer % 2) * 0.25 * pitch   # ... on staggered rows, to break the lattice
    H = pos[:, 1].max() + 0.02
    wa = np.array([[0, H], [-0.01, 0], [W, -0.02]])   # side walls reach below the floor,
    wb = np.array([[0, -0.02], [W + 0.01, 0], [W, H]])  # which can then be lowered
    pp = materials.make_law(2.8322e4, 2.5740e4, 0.33, restitution=0.5)
    pw = materials.make_law(5.6645e4, 4.5314e4, MU_W, restitution=0.5)
    scene, params, st = engine.make_run(Discs(pos, R, scenes.SOYBEAN_DENSITY, species=sp), (pp, pw), DT,
                                        walls=Walls(wa, wb, (NB, 1, NB)), gravity=(0, -G), neighbor="cell-list")
    res = runner.run(scene, params, st, 0.35, sample_every=0.05, progress=False, log=None)
    for _ in range(5):  # the wall end points are traced params: move the floor down 0.1 mm
        params = params.replace(wall_a=params.wall_a.at[1, 1].add(-1e-4),
                                wall_b=params.wall_b.at[1, 1].add(-1e-4))
        res = runner.run(scene, params, res.state, float(res.state.time) + 0.02, sample_every=0.02,
                         progress=False, log=None)
    res = runner.run(scene, params, res.state, float(res.state.time) + 0.15, sample_every=0.05,
                     progress=False, log=None)
    return scene, params, res, H


def test_bed_at_rest_and_walls_carry_its_weight(settled_bin):
    scene, params, res, H = settled_bin
    ke = res.samples["energy/kinetic_translational"]
    weight = float(np.sum(np.asarray(res.state.particles.mass))) * G
    # at rest: kinetic energy ≪ weight × bed height. After the floor is lowered the bed slides
    # down in slips; the last one can come late: measured 8.3e-7, 8.6e-6 (a slip, about
    # 1 cm/s rms) and 1.1e-8 J in the three samples of the final 0.15 s, 2.1e-8 of W h at the
    # end. (With 0.1 s, a packing from another rounding of the same arithmetic ended in that
    # slip.) 1e-6 holds with a margin of 50 and fails for a bed still moving at 2.4 mm/s rms.
    assert ke[-1] < 1e-6 * weight * 0.3
    fy = res.samples["walls/force"][-1][:, 1].sum()
    assert -fy == pytest.approx(weight, rel=1e-2)
    side = np.r_[0:NB, NB + 1:2 * NB + 1]
    wall_friction_share = -res.samples["walls/force"][-1][side, 1].sum() / weight
    assert wall_friction_share > 0.15  # the side walls carry part of the weight: Janssen


def test_janssen_profile(settled_bin):
    scene, params, res, H = settled_bin
    st = res.state
    top = np.sort(np.asarray(st.position)[:, 1] + np.asarray(st.particles.radius))[-5:].mean()
    rho_b = float(np.sum(np.asarray(st.particles.mass))) / (W * (top - float(params.wall_a[1, 1])) * scene.thickness)
    fn, ft = res.samples["walls/normal_force"][-1], res.samples["walls/tangential_force"][-1]
    left, right = slice(0, NB), slice(NB + 1, 2 * NB + 1)
    mu_m = (abs(ft[left].sum()) + abs(ft[right].sum())) / (fn[left].sum() + fn[right].sum())
    assert 0.05 < mu_m <= MU_W * (1 + 1e-6)   # Coulomb: never more than μ_w
    # pressure against depth, both walls averaged (left runs top→bottom, right bottom→top)
    p = 0.5 * (res.samples["walls/pressure"][-1][left][::-1] + res.samples["walls/pressure"][-1][right])
    zc = -0.02 + (np.arange(NB) + 0.5) / NB * (H + 0.02)
    floor = float(params.wall_a[1, 1])
    depth = top - zc
    m = (depth > 0) & (zc > floor)
    z, pz = depth[m][::-1], p[m][::-1]
    dz = (H + 0.02) / NB
    cum = np.cumsum(pz) * dz
    A = rho_b * G * W / (2 * mu_m)  # saturation pressure with the mobilised friction

    def cum_model(z, K):
        lam = W / (2 * mu_m * K)
        return A * (z - lam * (1 - np.exp(-z / lam)))

    (K,), _ = curve_fit(cum_model, z, cum, p0=[0.5])
    r2 = 1 - np.sum((cum - cum_model(z, K)) ** 2) / np.sum((cum - cum.mean()) ** 2)
    print(f"mu_m={mu_m:.3f} K={K:.3f} r2={r2:.4f} A={A:.0f} Pa, rho_b g W/(2 mu_w)={rho_b * G * W / (2 * MU_W):.0f} Pa")
    assert r2 > 0.98, (K, r2)
    assert 0.2 < K < 2.0
    # Janssen explains the profile better than a hydrostatic (linear) pressure would
    (k_h,), _ = curve_fit(lambda z, k: 0.5 * k * rho_b * G * z**2, z, cum, p0=[0.5])
    r2_h = 1 - np.sum((cum - 0.5 * k_h * rho_b * G * z**2) ** 2) / np.sum((cum - cum.mean()) ** 2)
    assert r2 > r2_h
    # Deep in the bed, z > 2 λ, the pressure approaches its plateau (86-97 % of it over the
    # bed's last 1.5 λ). There wall friction carries the share 1 − e^{−z/λ} of a slice's
    # weight (all of it on the plateau): 2 μ p = ρ_b g W (1 − e^{−z/λ}), with μ the friction
    # mobilised on those bins and λ = W / (2 μ K) with that μ. One bin's pressure scatters by
    # ±50 % (force chains), so the check is on the mean of at least 6 bins: 9 and 8 bins,
    # 2.6 % and 3.4 % off, in the packings that XLA's fusion and classic CPU emitters give
    # (the same scene, other last bits; beyond 2.5 λ one of them leaves only 4 bins).
    lam = W / (2 * mu_m * K)
    deep = z > 2.0 * lam
    assert deep.sum() >= 6
    ftz = 0.5 * (np.abs(ft[left][::-1]) + np.abs(ft[right]))[m][::-1]
    fnz = 0.5 * (fn[left][::-1] + fn[right])[m][::-1]
    mu_deep = ftz[deep].sum() / fnz[deep].sum()
    lam_deep = W / (2 * mu_deep * K)
    law = np.mean(rho_b * G * W * (1 - np.exp(-z[deep] / lam_deep))) / (2 * mu_deep)
    print(f"mu_deep={mu_deep:.3f} deep p={np.mean(pz[deep]):.0f} Pa vs rho_b g W (1 - e^-z/lam)/(2 mu_deep)={law:.0f} Pa")
    assert mu_deep <= MU_W * (1 + 1e-6)
    assert np.mean(pz[deep]) == pytest.approx(law, rel=0.2)
    assert np.mean(pz[deep]) < 0.5 * K * rho_b * G * np.mean(z[deep])  # far below hydrostatic
    # with μ_m ≤ μ_w the plateau lies at or above ρ_b g W / (2 μ_w), the fully mobilised value
    assert A >= rho_b * G * W / (2 * MU_W)
