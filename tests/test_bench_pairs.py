"""experiments/bench_pairs.py: each layout of the pair terms it times (each pair once, the pair
list, the fitted and the shuffled table) gives jax-md's full table's forces, torques and δ/R."""
import numpy as np
from conftest import load_experiment


def test_every_layout_gives_the_full_tables_forces(tmp_path):
    rows = load_experiment("bench_pairs").main(["--quick", "--out", str(tmp_path)])
    by = {r["layout"].split(",")[0]: r for r in rows}
    assert set(by) == {"full", "half", "pairs"}
    for r in rows:
        assert r["max_relative_difference"] < 1e-12, r
        assert r["ms_per_call"] > 0
    full = [r for r in rows if r["layout"].endswith("(as carried)")][0]
    halves = [r for r in rows if r["layout"].startswith("half")]
    assert all(h["slots_per_disc"] < full["slots_per_disc"] for h in halves)
    assert (tmp_path / "bench_pairs.md").exists() and (tmp_path / "bench_pairs.json").exists()


def test_the_half_table_holds_each_contact_once_in_the_row_that_sees_its_partner_above():
    bp = load_experiment("bench_pairs")
    # three discs in a column and one beside the middle one: 0 below 1 below 2, 3 right of 1
    pos = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [1.0, 1.0]])
    n = len(pos)
    idx = np.array([[1, n, n], [0, 2, 3], [1, n, n], [1, n, n]])  # jax-md's full table, N = empty
    hist = np.where(idx < n, 0.1 * (np.arange(n)[:, None] + 1) + 0.01 * idx, 0.0)
    lay = bp.layouts(idx, hist, pos)
    t, h = lay["half"](lay["half_fullest"])
    owned = {(i, int(j)) for i in range(n) for j in t[i] if j < n}
    assert owned == {(0, 1), (1, 2), (1, 3)}  # 1 sees 3 at dy = 0, dx > 0
    assert lay["half_fullest"] == 2 and lay["fullest"] == 3
    np.testing.assert_array_equal(h[1][t[1] < n], [hist[1, 1], hist[1, 2]])  # the springs go with their slots
    pi, pj, _ = lay["pairs"]
    assert sorted(zip(pi.tolist(), pj.tolist())) == [(0, 1), (1, 2), (1, 3)]
    t, _ = lay["fitted"](5)
    assert t.shape == (n, 5) and (t[:, 3:] == n).all() and (t[0, 0], t[0, 1]) == (1, n)


def test_the_rows_split_over_two_cpu_devices_give_the_same_forces(tmp_path):
    """--devices 2 (a subprocess: the device count is fixed when JAX starts): the table's rows
    over 2 CPU devices give one device's forces."""
    import json
    import subprocess
    import sys

    from conftest import EXPERIMENTS

    done = subprocess.run([sys.executable, str(EXPERIMENTS / "bench_pairs.py"), "--quick", "--devices", "2", "--out",
                           str(tmp_path)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads((tmp_path / "bench_pairs.json").read_text())
    assert out["meta"]["cpu_devices"] == 2
    split = [r for r in out["rows"] if "2 devices" in r["layout"]]
    assert len(split) == 1 and split[0]["max_relative_difference"] < 1e-12, out["rows"]
