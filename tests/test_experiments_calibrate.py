"""The calibration experiment's quick mode: the numbers behind its findings (its own file so
that a parallel worker takes it alone)."""
import json

from conftest import load_experiment


def test_calibrate_stiffness_quick(tmp_path):
    mod = load_experiment("calibrate_stiffness")
    mod.main(["--quick", "--out", str(tmp_path), "--parts", "bin"])
    for f in ("summary.json", "summary.md", "honesty.png", "landscape.png", "twin.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    s = json.loads((tmp_path / "summary.json").read_text())
    hon = {(r["case"], r["seeds"], r["h"]): r for r in s["honesty"]}
    # autodiff is the local derivative: it equals a small-step central difference to 1e-6 on
    # the forming bed's first 30 ms, where a 1e-2 step already sees other contact events
    assert hon[("release 30 ms", 1, 1e-5)]["rel_error"] < 1e-6
    assert hon[("release 30 ms", 1, 1e-2)]["rel_error"] > 1e-2
    # on the settled bed the gradient holds at both steps over a short window, and the
    # 30 ms window drifts from it, less so for the mean of two packings at h = 1e-2
    assert hon[("settled 3 ms", 1, 1e-2)]["rel_error"] < 1e-3
    assert hon[("settled 30 ms", 1, 1e-2)]["rel_error"] > hon[("settled 3 ms", 1, 1e-2)]["rel_error"]
    assert hon[("settled 30 ms", 2, 1e-2)]["rel_error"] < hon[("settled 30 ms", 1, 1e-2)]["rel_error"]
    # on these windows the loss falls all the way to k* and rises all the way after it (one
    # basin over a factor of 3 each side), and is not flat there
    f = s["landscape"]["factors"]
    for name, L in s["landscape"]["loss"].items():
        i = f.index(1.0)
        assert all(a > b for a, b in zip(L[:i], L[1:i + 1])) and all(a < b for a, b in zip(L[i:], L[i + 1:])), (name, L)
        assert min(L[i - 1], L[i + 1]) > 1e-4, (name, L)
    # checkpointing per sample: memory nearly flat in steps, without it linear
    mem = {(r["steps"], r["checkpoint"]): r["temp_MiB"] for r in s["memory"]}
    (n1, _), (n2, _) = sorted(mem)[0], sorted(mem)[-1]
    assert mem[(n2, True)] < 2 * mem[(n1, True)]
    assert mem[(n2, False)] > 5 * mem[(n1, False)] and mem[(n2, False)] > 20 * mem[(n2, True)]
    # the twin fits (--parts twins) are not run here: test_calibrate recovers k_n from 3x
    # too stiff the same way (test_twin_recovers_tied_stiffness_from_three_times_too_stiff)
    assert "twins" not in s
