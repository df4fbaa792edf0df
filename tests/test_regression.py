"""A fixed-seed fill and discharge write the same HDF5 datasets as the reference file
``tests/data/regression.h5`` to 1e-12: refactoring must not change a number.

The runs are short (a few hundred steps with tens of contacts), so that the last-bit
differences two builds of the same arithmetic may have stay far below 1e-12. A change to
the physics changes the reference on purpose: write it again with

    python tests/test_regression.py

and say why in the commit.
"""
import json
import sys
from pathlib import Path

import h5py
import numpy as np

REF = Path(__file__).resolve().parent / "data" / "regression.h5"
CASES = ("fill", "discharge")


def run_case(case: str, out: Path) -> Path:
    from silojax.silo import presets

    if case == "fill":
        s = presets.silo_fill(45.0, 100.0, outlet=0.03, width=0.1, height=0.12, n=40, t_end=0.2,
                              sample_every=0.05, variant="fast", seed=3)
        s.run(out=out, progress=False, log=None)
    else:
        s = presets.silo_discharge(30.0, "varied", outlet=0.03, width=0.1, height=0.3, n=60, t_end=0.06,
                                   sample_every=0.02, variant="fast", settle_time=0.05, seed=3,
                                   bed_cache=out.parent / "beds")
        s.run(out=out, progress=False, log=None)
    return out


def datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def test_fill_and_discharge_match_the_reference(tmp_path):
    with h5py.File(REF, "r") as ref:
        for case in CASES:
            got = datasets(run_case(case, tmp_path / f"{case}.h5"))
            want = {}
            ref[case].visititems(lambda k, v: want.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
            assert sorted(got) == sorted(want), case
            for k in want:
                a, b = np.asarray(got[k]), np.asarray(want[k])
                if a.dtype.kind == "S":  # a JSON record: the same, less where and how long
                    assert _stable(json.loads(a.item())) == _stable(json.loads(b.item())), f"{case}: {k}"
                elif a.dtype.kind in "fc":
                    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=f"{case}: {k}")
                else:
                    np.testing.assert_array_equal(a, b, err_msg=f"{case}: {k}")
    assert len(want) > 20  # the comparison saw the particles, walls, inlet/outlet and energies


def _stable(d):
    """A JSON record without the keys that change from run to run (paths, wall times)."""
    if isinstance(d, dict):
        return {k: _stable(v) for k, v in d.items() if k != "path" and not k.startswith("wall_time")}
    if isinstance(d, list):
        return [_stable(v) for v in d]
    return d


def write_reference(path: Path = REF) -> None:
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, h5py.File(path, "w") as ref:
        for case in CASES:
            d = datasets(run_case(case, Path(tmp) / f"{case}.h5"))
            g = ref.create_group(case)
            for k, v in d.items():
                g.create_dataset(k, data=v, **({"compression": "gzip"} if np.ndim(v) else {}))
    print(f"wrote {path}")


if __name__ == "__main__":
    import silojax

    silojax.configure()
    sys.exit(write_reference())
