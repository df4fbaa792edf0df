"""experiments/bench_lammps.py: LAMMPS gets the same bed and the same contact law as silojax
(the LAMMPS run is skipped where `lmp` is not installed)."""
import re
import shutil

import numpy as np
import pytest
from conftest import load_experiment

from silojax.dem import materials


def test_tsuji_restitution_gives_silojax_damping():
    bl = load_experiment("bench_lammps")
    for e in (0.3, 0.5, 0.9):
        zeta = materials.zeta_from_restitution(e)
        e_l = bl.tsuji_restitution(zeta)
        assert bl.tsuji_alpha(e_l) == pytest.approx(2 * zeta, rel=1e-10)
    assert bl.tsuji_restitution(materials.zeta_from_restitution(0.5)) == pytest.approx(0.4113954, abs=1e-6)


def test_data_file_carries_silojax_masses(tmp_path):
    bl = load_experiment("bench_lammps")
    r = np.array([3e-3, 3.5e-3])
    m = 1150.0 * np.pi * r**2 * 7.5e-3
    law = ('{"kn": 2.8e4, "kt": 2.5e4, "damping": 0.2155, "damping_t": 0.0, "mu": 0.33, "damping_is_ratio": true, '
           '"model": "cundall-strack"}')
    bed = dict(position=np.array([[0.01, 0.003], [0.02, 0.0035]]), velocity=np.zeros((2, 2)), omega=np.zeros(2),
               radius=r, mass=m, wall_a=np.array([[0, 0.1], [0, 0], [0.05, 0]]),
               wall_b=np.array([[0, 0], [0.05, 0], [0.05, 0.1]]), gravity=np.array([0, -9.81]), dt=1e-5, skin=1e-3,
               pp=law, pw=law)
    script = bl.lammps_files(bed, tmp_path, "granular")
    rows = [ln.split() for ln in (tmp_path / "bed.data").read_text().split("Atoms # sphere")[1]
            .split("Velocities")[0].strip().splitlines()]
    d, rho = np.array([float(x[2]) for x in rows]), np.array([float(x[3]) for x in rows])
    np.testing.assert_allclose(rho * 4 / 3 * np.pi * (d / 2) ** 3, m, rtol=1e-14)
    text = script.read_text()
    xplane = re.search(r"xplane (\S+) (\S+)", text)
    assert (float(xplane[1]), float(xplane[2])) == (0.0, pytest.approx(0.05, abs=1e-15))
    assert float(re.search(r"yplane (\S+) NULL", text)[1]) == 0.0 and "damping tsuji" in text
    assert "nve/sphere disc" in text  # a disc's moment of inertia, as in silojax
    for wrong in (dict(wall_b=bed["wall_b"] + 0.01),   # slanted walls
                  dict(wall_a=bed["wall_a"][:2], wall_b=bed["wall_b"][:2])):  # no right wall
        with pytest.raises(ValueError, match="benchmark bin"):
            bl.lammps_files(dict(bed, **wrong), tmp_path, "granular")
    with pytest.raises(ValueError, match="damping as a ratio"):
        bl.lammps_files(dict(bed, pw=law.replace("true", "false")), tmp_path, "granular")
    with pytest.raises(ValueError, match="tsuji damping represents"):
        bl.tsuji_restitution(0.0)


@pytest.mark.skipif(shutil.which("lmp") is None, reason="LAMMPS (lmp) not installed: apt-get install -y lammps")
def test_lammps_runs_the_same_bed(tmp_path):
    """A small bin, still compacting after landing: over the same 400 steps its centre of
    mass sinks as far in LAMMPS (pair granular, tsuji damping) as in silojax."""
    bs, bl = load_experiment("bench_step"), load_experiment("bench_lammps")
    s = bs.one(60, "float64", True, 200, 2, str(tmp_path / "bed.npz"))
    bed = dict(np.load(tmp_path / "bed.npz"))
    y0 = float((bed["mass"] * bed["position"][:, 1]).sum() / bed["mass"].sum())
    assert s["steps_advanced"] == 400
    r = bl.lammps_rate(bl.lammps_files(bed, tmp_path, "granular"), 1, 400)
    assert r["atoms"] == 60 and r["steps"] == 400
    assert r["mass"] == pytest.approx(bed["mass"].sum(), rel=1e-12)
    sink_s, sink_l = y0 - s["y_centre_of_mass"], y0 - r["y_centre_of_mass"]
    assert sink_s > 1e-5  # the bed is still moving, so the comparison means something
    assert sink_l == pytest.approx(sink_s, rel=0.05)
