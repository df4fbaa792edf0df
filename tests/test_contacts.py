"""The contact list a run can write for force chains (``runner.run(contacts=True)``,
``[output] contacts``): each pair once, its forces those of the contact law, and lines
from disc to disc in the XDMF."""
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import build

from silojax import io
from silojax.dem import materials, runner
from silojax.dem.model import disc_mass

G, R, RHO, THICK = 9.81, 0.005, 1000.0, 7.5e-3
M = disc_mass(RHO, R, THICK)  # kg, each disc


def test_a_stack_at_rest_carries_the_weight_above_each_contact(tmp_path):
    """Four discs stacked on a floor, at rest: the contact between discs k and k+1 carries
    the weight of the discs above it, (3 − k) m g, the analytic force of a column; the
    list holds the three pairs once each, and the XDMF draws them as lines."""
    n = 4
    law = materials.make_law(2e4, model="frictionless", restitution=0.2)
    delta = np.array([(n - k) * M * G / 2e4 for k in range(n)])  # each contact's static overlap
    y = np.cumsum(2 * R - np.r_[delta[0] / 2, delta[1:]])  # near rest from the start
    y[0] = R - delta[0]
    pos = np.stack([np.zeros(n), y], 1)
    scene, params, st = build(pos, R, density=RHO, pp=law, pw=law, walls=[((-0.05, 0.0), (0.05, 0.0))],
                              gravity=(0.0, -G), dt=2e-5, allow_overlap=True, thickness=THICK)
    res = runner.run(scene, params, st, 0.3, sample_every=0.05, out=tmp_path / "stack.h5", progress=False,
                     log=None, contacts=True)
    d = io.read_results(tmp_path / "stack.h5")
    assert d["contacts/pair"].shape == (len(d["time"]), 3 * n, 2)
    last = {tuple(p): (fn, ft) for p, fn, ft, k in zip(d["contacts/pair"][-1], d["contacts/normal_force"][-1],
                                                       d["contacts/tangential_force"][-1], range(3 * n))
            if k < d["contacts/count"][-1]}
    assert sorted(last) == [(0, 1), (1, 2), (2, 3)]  # i < j, each pair once
    for (_i, j), (fn, ft) in last.items():
        assert fn == pytest.approx((n - j) * M * G, rel=1e-6) and ft == 0.0
    unused = np.arange(3 * n) >= d["contacts/count"][-1]
    assert np.all(d["contacts/pair"][-1][unused] == 0) and np.all(d["contacts/normal_force"][-1][unused] == 0)
    assert res.samples["contacts/count"][-1] == 3
    # the XDMF: per sample a grid of line cells over the particles' points, with both forces
    root = ET.parse(tmp_path / "stack.xdmf").getroot()
    grids = root.findall(".//Grid[@Name='contacts']")
    assert len(grids) == len(d["time"])
    g = grids[-1]
    top = g.find("Topology")
    assert top.get("TopologyType") == "Polyline" and top.get("NumberOfElements") == str(3 * n)
    slab = top.find("DataItem/DataItem").text.split()
    assert slab[0] == str(len(d["time"]) - 1) and top.find("DataItem/DataItem[2]").text.endswith("/contacts/pair")
    assert {a.get("Name") for a in g.findall("Attribute")} == {"contact normal force", "contact tangential force"}
    from silojax import plot

    assert tmp_path / "stack_force_chains.png" in plot.plot_results(tmp_path / "stack.h5")


def test_friction_and_a_bed_list_every_touching_pair_once(tmp_path):
    """A frictional bed of 40 discs settling: the list holds every touching pair once
    (against the overlap computed from the positions), its tangential forces within the
    Coulomb cap, and a run without ``contacts`` writes none."""
    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.arange(8) * 2.1 * R + 1.5 * R, np.arange(5) * 2.1 * R + 1.2 * R)
    pos = np.stack([xs.ravel() + rng.uniform(-1e-4, 1e-4, 40), ys.ravel()], 1)
    law = materials.make_law(2e4, 1.6e4, 0.4, restitution=0.3)
    walls = [((0.0, 0.2), (0.0, 0.0)), ((0.0, 0.0), (0.1, 0.0)), ((0.1, 0.0), (0.1, 0.2))]
    scene, params, st = build(pos, R, density=RHO, pp=law, pw=law, walls=walls, gravity=(0.0, -G), dt=2e-5,
                              thickness=THICK)
    res = runner.run(scene, params, st, 0.1, sample_every=0.05, progress=False, log=None, contacts=True)
    s = res.samples
    for k in range(len(s["time"])):
        x = s["particles/position"][k]
        dist = np.linalg.norm(x[:, None] - x[None], axis=-1)
        i, j = np.nonzero(np.triu(dist < 2 * R, 1))
        c = int(s["contacts/count"][k])
        assert c == len(i) > 0
        assert sorted(map(tuple, s["contacts/pair"][k][:c])) == sorted(zip(i, j))
        fn, ft = s["contacts/normal_force"][k][:c], s["contacts/tangential_force"][k][:c]
        assert np.all(np.abs(ft) <= 0.4 * np.abs(fn) * (1 + 1e-12))
    assert np.any(s["contacts/tangential_force"] != 0)
    plain = runner.run(scene, params, st, 0.05, sample_every=0.05, progress=False, log=None)
    assert not any(k.startswith("contacts/") for k in plain.samples)


def test_a_scene_file_asks_for_contacts_in_its_output_table(tmp_path):
    """``[output] contacts = true`` reaches the run through ``silojax run``; the falling disc
    of the tiny scene lands on the resting one within its 0.01 s."""
    from test_scenefile import BASE

    from silojax import cli

    (tmp_path / "s.toml").write_text(BASE.replace("every = 0.002", "every = 0.002\ncontacts = true"))
    assert cli.main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "s.h5"), "--quiet"]) == 0
    d = io.read_results(tmp_path / "s.h5")
    assert d["contacts/pair"].shape[1:] == (6, 2)
    hit = d["contacts/count"] > 0
    assert hit.any() and not hit[0]
    assert np.all(d["contacts/pair"][hit][:, 0] == [0, 1]) and np.all(d["contacts/normal_force"][hit][:, 0] > 0)


def test_a_resumed_run_keeps_its_contacts_and_refuses_other_outputs(tmp_path):
    """A run with contacts, finished and then continued with ``resume`` (what ``--resume``
    does after Ctrl-C), has a contact list for every sample; continuing it without contacts
    is refused with a sentence (exit 2 at the CLI), not a half-written file."""
    law = materials.make_law(2e4, model="frictionless", restitution=0.2)
    pos = np.array([[0.0, R], [0.0, 3 * R + 1e-4]])
    scene, params, st = build(pos, R, density=RHO, pp=law, pw=law, walls=[((-0.05, 0.0), (0.05, 0.0))],
                              gravity=(0.0, -G), dt=2e-5, thickness=THICK)
    out, ck = tmp_path / "r.h5", tmp_path / "r.checkpoint.npz"
    kw = dict(sample_every=0.02, out=out, checkpoint=ck, progress=False, log=None)
    runner.run(scene, params, st, 0.06, contacts=True, **kw)
    runner.run(scene, params, st, 0.12, contacts=True, resume=True, **kw)
    d = io.read_results(out)
    assert len(d["time"]) == 6 and d["contacts/pair"].shape == (6, 6, 2) and d["contacts/count"].shape == (6,)
    assert d["contacts/count"][-1] == 1 and d["contacts/normal_force"][-1][0] == pytest.approx(M * G, rel=1e-3)
    with pytest.raises(io.ResultsError, match="contacts/pair"):
        runner.run(scene, params, st, 0.18, contacts=False, resume=True, **kw)



def test_contacts_without_particles_are_refused(tmp_path):
    from test_scenefile import BASE

    from silojax.config.scenefile import SceneError, load_scene

    (tmp_path / "s.toml").write_text(BASE.replace("every = 0.002", "every = 0.002\ncontacts = true\nparticles = false"))
    with pytest.raises(SceneError, match="output.contacts = true with output.particles = false"):
        load_scene(tmp_path / "s.toml")
